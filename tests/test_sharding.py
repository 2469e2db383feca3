"""Seeds spread over several devices (boxd_mjx.training.sharding), on simulated CPU devices.

`--xla_force_host_platform_device_count=N` must be set before JAX starts its CPU backend, which this
pytest process (or xdist worker) has long done with one device; so the several-device runs happen in
a subprocess (tests/sharding_worker.py) and the one-device runs here, on this process's own device.
Checkpoints go both ways between the two. The main test spreads the trainer tests' usual 3 seeds
over 2 devices (2 per device, 1 padding copy), so its one-device runs use the program those tests
compile.

What is equal, and how exactly:
- Before learning starts (step 40) the sharded and 1-device runs are bitwise equal.
- After learning they agree to float tolerance (rtol 1e-5), not bitwise. The sharded program is
  the one-device program on each device's block of seeds, but XLA compiles it through its SPMD
  pipeline, which keeps a few divisions in Adam's update (optax `scale_by_adam`) that the one-device
  program turns into multiplications by a reciprocal (seen in the compiled HLO), so some parameters
  differ in the last bit (measured: at most ~1e-8 absolute after 80 updates). Runs on the same device count
  are bitwise reproducible (tests/test_trainer.py), and a checkpoint's arrays move between device
  counts bitwise (checked below).
"""
import csv
import json
import os
import re
import subprocess
import sys

import jax
import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.training import checkpoint, sharding, trainer
from boxd_mjx.training import build

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "sharding_worker.py")
DEVICES = 2  # the main test's device count
SEEDS = "0-2"  # trainer_fakes.small_config's: on 2 devices, 2 per device and 1 padding copy of seed 2
RTOL, ATOL = 1e-5, 1e-6

pytestmark = pytest.mark.skipif(jax.default_backend() != "cpu", reason="compares against simulated CPU devices")


def python_on_devices(args, devices, timeout=600) -> subprocess.CompletedProcess:
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    return out


def run_on_devices(tmp_path, jobs, devices) -> str:
    path = tmp_path / "jobs.json"
    path.write_text(json.dumps(jobs))
    out = python_on_devices([WORKER, str(path)], devices)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-5000:]
    assert f"devices: {devices}" in out.stdout, out.stdout
    return out.stdout


def leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def load(path):
    with np.load(path) as data:
        return [data[f"arr_{i}"] for i in range(len(data.files))]


def assert_close(actual, expected, what):
    assert len(actual) == len(expected), what
    for i, (a, e) in enumerate(zip(actual, expected)):
        assert a.shape == e.shape and a.dtype == e.dtype, (what, i, a.shape, e.shape)
        if np.issubdtype(a.dtype, np.inexact):
            np.testing.assert_allclose(a, e, rtol=RTOL, atol=ATOL, err_msg=f"{what}: leaf {i}")
        else:
            np.testing.assert_array_equal(a, e, err_msg=f"{what}: leaf {i}")


def eval_rows(run_dir):
    return [(int(r["step"]), int(r["seed"]), float(r["return"])) for r in csv.DictReader(open(os.path.join(run_dir, "eval.csv")))]


def test_several_devices_agree_with_one_and_checkpoints_move_between_them(tmp_path):
    config = fakes.small_config(tmp_path, seeds=SEEDS)  # 120 steps, warm-up 40, a checkpoint every 40
    job = lambda name, **kw: {"config": {"out": str(tmp_path), "seeds": SEEDS, "name": name, **kw}}

    # Written on 1 device, stopped after step 80: resumed on 2 below.
    fakes.run(config.replace(name="one_part"), stop_at_step=80)

    log = run_on_devices(tmp_path, [
        dict(job("sharded"), state=str(tmp_path / "sharded.npz"), hlo=str(tmp_path / "sharded.hlo")),
        dict(job("sharded_part"), stop_at_step=80, state=str(tmp_path / "sharded_at_80.npz")),
        dict(job("one_part", resume=str(tmp_path / "one_part")), state=str(tmp_path / "one_then_sharded.npz")),
    ], DEVICES)
    assert "3 seeds on 2 cpu devices, 2 per device (1 padding copy of seed 2" in log, log

    one = fakes.run(config.replace(name="one"))
    sharded_then_one = fakes.run(config.replace(name="sharded_part", resume=str(tmp_path / "sharded_part")))
    reference = leaves(one.host_state())

    # (a) The same seeds give the same results on 2 devices as on 1 (see the docstring for how exactly).
    assert_close(load(tmp_path / "sharded.npz"), reference, "2 devices vs 1")
    sharded_evals, one_evals = eval_rows(tmp_path / "sharded"), eval_rows(tmp_path / "one")
    assert [r[:2] for r in sharded_evals] == [r[:2] for r in one_evals]
    np.testing.assert_allclose([r[2] for r in sharded_evals], [r[2] for r in one_evals], rtol=RTOL)
    assert [r for r in sharded_evals if r[0] == 40] == [r for r in one_evals if r[0] == 40], "not bitwise before learning"

    # (b) A checkpoint written on 2 devices resumes on 1, and one written on 1 resumes on 2; both end
    # as the uninterrupted runs do. Its arrays move bitwise: restored here, the 2-device checkpoint
    # of step 80 is exactly the 2-device state at step 80.
    assert_close(leaves(sharded_then_one.host_state()), reference, "written on 2, resumed on 1")
    assert_close(load(tmp_path / "one_then_sharded.npz"), reference, "written on 1, resumed on 2")
    program = fakes.shared_program(config)
    identity = build.settle(config).identity()  # the config the run wrote: "auto" resolved
    restored, step, _ = checkpoint.Checkpointer(str(tmp_path / "sharded_part"), identity, create=False).restore(
        program.saved_abstract_state(), step=80)
    assert step == 80
    at_80 = load(tmp_path / "sharded_at_80.npz")
    assert all(np.array_equal(a, b) for a, b in zip(leaves(restored), at_80)) and len(leaves(restored)) == len(at_80)
    assert all(np.array_equal(a, b) for a, b in zip(leaves(program.host_state(program.place_state(restored))), at_80))

    # (d) 3 seeds on 2 devices run as 4; the padding copy appears nowhere.
    summary = json.load(open(tmp_path / "sharded" / "summary.json"))
    assert summary["seeds"] == [0, 1, 2] and summary["padding_seeds"] == 1
    assert summary["seeds_per_device"] == 2 and len(summary["devices"]) == 2
    assert sorted({r[1] for r in sharded_evals}) == [0, 1, 2] and len(sharded_evals) == 3 * 3
    train_rows = list(csv.DictReader(open(tmp_path / "sharded" / "train.csv")))
    assert len(train_rows) == 3 * 3 and sorted({int(r["seed"]) for r in train_rows}) == [0, 1, 2]
    assert set(summary["final"]["returns"]) == {"0", "1", "2"}
    meta = checkpoint.Checkpointer(str(tmp_path / "sharded"), {}, create=False).read_meta(120)
    seed_leaves = [shape for path, shape, _ in meta["leaves"] if path.startswith(".seeds")]
    assert seed_leaves and all(shape[0] == 3 for shape in seed_leaves)

    # No array crosses devices inside a chunk: the sharded program has no collectives.
    hlo = (tmp_path / "sharded.hlo").read_text()
    assert not re.search(r"\b(all-reduce|all-gather|all-to-all|collective-permute|reduce-scatter)\b", hlo)


@pytest.mark.slow
def test_host_physics_on_four_devices_steps_each_devices_own_envs(tmp_path):
    """With --backend mujoco each device's callback runs on its own thread, at the same time as the
    others'. Before the fix they shared one set of MjData, so devices stepped each other's envs
    (warm-up observations off by up to 6.4). Warm-up transitions (random actions) must be bitwise
    those of one device, with the one-call step and with the two-phase step (--overlap)."""
    warmup = 150
    settings = dict(task="cartpole-balance", backend="mujoco", seeds="0-7", steps=warmup + 2, warmup=warmup,
                    buffer_size=200, eval_every=warmup + 2, checkpoint_every=warmup + 2, episode_length=1000,
                    eval_episodes=1, eval_horizon=3)
    jobs = [{"config": {"out": str(tmp_path), "name": f"four_{overlap}", "overlap": overlap, **settings},
             "state": str(tmp_path / f"four_{overlap}.npz"), "real_env": True} for overlap in (False, True)]
    run_on_devices(tmp_path, jobs, 4)
    one = trainer.run(fakes.small_config(tmp_path, name="one", **settings), log=lambda _: None)
    program = one.program
    obs_index = [i for i, (path, _) in enumerate(jax.tree_util.tree_flatten_with_path(one.host_state())[0])
                 if jax.tree_util.keystr(path).endswith(".buffer.obs")]
    assert len(obs_index) == 1
    reference = leaves(one.host_state())[obs_index[0]][:, :warmup]
    assert reference.shape == (8, warmup, program.obs_size) and np.ptp(reference) > 0
    for overlap in (False, True):
        four = load(tmp_path / f"four_{overlap}.npz")[obs_index[0]][:, :warmup]
        np.testing.assert_array_equal(four, reference, err_msg=f"overlap={overlap}")


def test_bad_device_counts_fail_before_compiling(tmp_path):
    code = f"""
import sys
from boxd_mjx.tools import train
from boxd_mjx.training import sharding, trainer
trainer.make_train = lambda *a, **k: sys.exit("built a program despite a bad --devices")
for flag in ("5", "0", "-1"):
    print("rc", train.main(["--devices", flag, "--task", "point_mass-easy", "--out", {str(tmp_path)!r}, "--no-progress"]))
print(sharding.make_layout(range(10), 4).describe())
print(sharding.make_layout(range(4), 2).describe())
"""
    out = python_on_devices(["-c", code], 4, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.count("rc 2") == 3, out.stdout
    for flag in ("5", "0", "-1"):
        assert f"error: --devices {flag}: this machine has 4 cpu devices; use a number from 1 to 4" in out.stderr, out.stderr
    assert not os.listdir(tmp_path), "a run directory was created for a bad --devices"
    assert "10 seeds on 4 cpu devices, 3 per device (2 padding copies of seed 9" in out.stdout
    assert "4 seeds on 2 cpu devices, 2 per device\n" in out.stdout


def test_on_one_device_the_sharded_program_is_the_plain_one(tmp_path):
    """On one device the mesh costs nothing: the compiled chunk is the unsharded jit's, instruction
    for instruction (only names and sharding attributes differ)."""
    program = fakes.shared_program(fakes.small_config(tmp_path))
    assert program.layout.num_devices == 1
    sharded = program.compiled()[0].as_text()
    plain = jax.jit(program.chunk_fn, donate_argnums=0, compiler_options=program.compiler_options).lower(
        program.abstract_state(), program.steps_array(1)).compile().as_text()
    assert sharding.hlo_instructions(sharded) == sharding.hlo_instructions(plain)
    assert sum(sharding.hlo_instructions(plain).values()) > 1000
