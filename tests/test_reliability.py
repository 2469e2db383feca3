"""Nothing lost, nothing wrong in silence: corrupt checkpoints are caught before compiling and
skipped for the newest one that verifies; one process per run directory; no writes through links;
a failed start leaves no half-made run directory."""
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.training import checkpoint, files, rundir, trainer
from boxd_mjx.training.config import ConfigError


def _largest_array_file(run_dir, step):
    """The largest data file that a restore reads (orbax's finalised OCDBT store, state/d/)."""
    root = os.path.join(run_dir, "checkpoints", str(step), "state", "d")
    return max((os.path.join(root, f) for f in os.listdir(root)), key=os.path.getsize)


def _flip_bit(path):
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0x10
    open(path, "wb").write(bytes(data))


def _truncate(path):
    os.truncate(path, os.path.getsize(path) // 2)


def _garbage(path):
    open(path, "wb").write(np.random.default_rng(0).bytes(os.path.getsize(path)))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    config = fakes.small_config(tmp_path_factory.mktemp("whole"), steps=120, checkpoint_every=40)
    return fakes.run(config).host_state()


@pytest.mark.parametrize("damage", [_flip_bit, _truncate, _garbage], ids=["bit-flip", "truncated", "garbage"])
def test_a_corrupt_checkpoint_is_caught_before_compiling_and_the_older_one_resumes_exactly(
        tmp_path, damage, uninterrupted):
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    fakes.run(config, stop_at_step=80)  # checkpoints at 40 and 80
    damage(_largest_array_file(str(tmp_path / "run"), 80))
    logs = []
    resumed = fakes.run(config.replace(resume=str(tmp_path / "run")), logs)
    warning = next(i for i, line in enumerate(logs) if line.startswith("WARNING: checkpoint"))
    compiled = next(i for i, line in enumerate(logs) if line.startswith("compiled"))
    assert warning < compiled, logs  # found before anything was compiled
    assert "/80" in logs[warning] and "step 40" in logs[warning]
    assert any("resuming from the checkpoint of step 40" in line for line in logs)
    assert fakes.tree_equal(resumed.host_state(), uninterrupted)


def test_an_array_that_differs_from_its_recorded_hash_is_caught(tmp_path):
    """A change that still decodes (here: the recorded hash of one array altered) is caught by the hash."""
    import json

    state = {"a": np.arange(6.0, dtype=np.float32), "b": np.ones((2, 3), np.int32)}
    saver = checkpoint.Checkpointer(str(tmp_path), {"x": 1})
    saver.save(10, state)
    saver.close()
    meta_file = tmp_path / "checkpoints" / "10" / "meta" / "metadata"
    meta = json.loads(meta_file.read_text())
    meta["hashes"]["00001"] = "0" * 32
    meta_file.write_text(json.dumps(meta))
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    reader = checkpoint.Checkpointer(str(tmp_path), {"x": 1}, create=False)
    with pytest.raises(checkpoint.CheckpointCorrupt, match=r"checkpoints/10: its metadata .* does not match the hash"):
        reader.restore(abstract)  # the record itself changed
    meta["meta_hash"] = files.record_hash({k: v for k, v in meta.items() if k != "meta_hash"})
    meta_file.write_text(json.dumps(meta))  # a consistent record, so only the array's hash can tell
    with pytest.raises(checkpoint.CheckpointCorrupt, match=r"array \['b'\] does not match the hash"):
        reader.restore(abstract)
    assert checkpoint.array_hash(state["a"]) != checkpoint.array_hash(state["a"].astype(np.float64))


def test_resume_strict_refuses_a_corrupt_checkpoint(tmp_path):
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    fakes.run(config, stop_at_step=80)
    _flip_bit(_largest_array_file(str(tmp_path / "run"), 80))
    with pytest.raises(checkpoint.CheckpointCorrupt, match="checkpoints/80.*--resume-strict"):
        fakes.run(config.replace(resume=str(tmp_path / "run"), resume_strict=True))


def test_a_second_process_on_a_run_directory_is_refused_with_the_holders_pid(tmp_path):
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import sys, time; sys.path.insert(0, sys.argv[1]); from boxd_mjx.training import rundir; "
        "lock = rundir.RunLock(sys.argv[2]); print('held', flush=True); time.sleep(60)"),
        os.path.dirname(os.path.dirname(os.path.abspath(__file__))), str(run_dir)],
        stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(rundir.RunLockedError, match=f"in use by process {holder.pid}"):
            rundir.RunLock(str(run_dir))
        assert rundir.holder_of(str(run_dir))["pid"] == str(holder.pid)
        (run_dir / "config.json").write_text("{}")
        config = fakes.small_config(tmp_path, name="run")
        with pytest.raises(rundir.RunLockedError, match=f"in use by process {holder.pid}"):
            trainer.prepare_run_dir(config)  # the same --name while it trains
    finally:
        holder.kill()
        holder.wait()
    # The OS released the dead holder's flock: the next process takes it over and says whose it was.
    lock = rundir.RunLock(str(run_dir))
    assert f"from process {holder.pid}" in lock.describe_previous() and "no longer running" in lock.describe_previous()
    lock.release()
    assert rundir.holder_of(str(run_dir)) is None


def test_no_write_goes_through_a_symlink(tmp_path):
    outside = tmp_path / "outside.json"
    outside.write_text("keep")
    os.symlink(outside, tmp_path / "summary.json")
    with pytest.raises(rundir.UnsafePathError, match="symbolic link"):
        files.write_json(str(tmp_path / "summary.json"), {"a": 1})
    assert outside.read_text() == "keep"
    # Temporary files have fresh names: a link planted at the old fixed name is never followed.
    os.symlink(outside, tmp_path / "eval.json.tmp")
    files.write_json(str(tmp_path / "eval.json"), {"a": 1})
    assert outside.read_text() == "keep" and os.path.islink(tmp_path / "eval.json.tmp")


def test_a_symlinked_checkpoint_step_is_refused_before_anything_is_deleted(tmp_path):
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    fakes.run(config, stop_at_step=40)
    elsewhere = tmp_path / "elsewhere"
    os.rename(tmp_path / "run" / "checkpoints" / "40", elsewhere)
    os.symlink(elsewhere, tmp_path / "run" / "checkpoints" / "40")
    with pytest.raises(rundir.UnsafePathError, match="symbolic link"):
        fakes.run(config.replace(resume=str(tmp_path / "run")))
    assert elsewhere.is_dir() and any(elsewhere.iterdir())


def test_a_failed_start_leaves_no_run_directory(tmp_path):
    config = fakes.small_config(tmp_path, name="fails", buffer_size=2 * 10**9)  # the memory check refuses it
    with pytest.raises(MemoryError):
        trainer.run(config, program=fakes.make_program(config), log=lambda _: None)
    assert not (tmp_path / "fails").exists()
    (tmp_path / "a_file").write_text("x")
    with pytest.raises(ConfigError, match="cannot create the run directory"):
        trainer.prepare_run_dir(fakes.small_config(tmp_path, out=str(tmp_path / "a_file")))


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--task", "cartpole-balance", "--algo", "td3", "--seeds", "0-1", "--steps", "3000", "--warmup", "500",
        "--eval-every", "1500", "--eval-episodes", "1", "--episode-length", "100", "--buffer-size", "5000",
        "--hidden-sizes", "32", "32", "--batch-size", "32", "--checkpoint-every", "1500", "--no-progress"]


def _final_hashes(run_dir):
    import json

    steps = sorted(int(s) for s in os.listdir(os.path.join(run_dir, "checkpoints")) if s.isdigit())
    meta = json.load(open(os.path.join(run_dir, "checkpoints", str(steps[-1]), "meta", "metadata")))
    return steps[-1], meta["hashes"]


@pytest.mark.slow  # three processes each compile the host-physics program (~45 s each); the fast case is below
def test_sigint_checkpoints_the_exact_step_and_the_resume_is_bitwise_equal(tmp_path):
    import json
    import signal
    import time

    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": os.path.expanduser("~/.cache/boxd-mjx/jax"),
           "PYTHONUNBUFFERED": "1"}
    train = [sys.executable, os.path.join(ROOT, "train.py"), *TINY, "--out", str(tmp_path)]
    whole = subprocess.run([*train, "--name", "whole"], env=env, capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr[-2000:]

    stopped = subprocess.Popen([*train, "--name", "stopped"], env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    for line in stopped.stdout:  # wait until it trains (the handler is installed from then on)
        if line.startswith("training from step"):
            break
    time.sleep(2.0)
    sent = time.perf_counter()
    stopped.send_signal(signal.SIGINT)
    out = stopped.communicate(timeout=120)[0]
    assert time.perf_counter() - sent < 15, "the signal was not acted on within about 10 s"
    assert stopped.returncode == 130, out[-2000:]
    assert "--resume" in out and "interrupted by SIGINT at step" in out
    summary = json.load(open(tmp_path / "stopped" / "summary.json"))
    step, _ = _final_hashes(str(tmp_path / "stopped"))
    assert summary["status"] == "interrupted (SIGINT)" and summary["step"] == step
    assert 0 < step < 3000

    resumed = subprocess.run([sys.executable, os.path.join(ROOT, "train.py"), "--resume", str(tmp_path / "stopped"),
                              "--no-progress"], env=env, capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert _final_hashes(str(tmp_path / "stopped")) == _final_hashes(str(tmp_path / "whole"))
    evals = lambda name: open(tmp_path / name / "eval.csv").read()
    assert evals("stopped") == evals("whole")


def test_a_stop_as_a_chunk_ends_logs_its_evaluation_before_exiting(tmp_path, uninterrupted):
    """The signal lands before the chunk's last piece: the run evaluates step 40, then stops there, so
    the resumed run's eval.csv and train.csv are those of a run never stopped."""
    import signal

    whole = fakes.small_config(tmp_path / "whole", steps=120, checkpoint_every=40, progress_every=10)
    fakes.run(whole)
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10)
    program = fakes.SignalOnPiece(fakes.shared_program(config), n=4, signum=signal.SIGINT)  # pieces 1-4 end at 40
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    assert stopped.value.step == 40
    run_dir = str(tmp_path / "run")
    rows = lambda d, name: [line.split(",")[:2] for line in open(os.path.join(d, name)).read().splitlines()]
    assert {step for step, _ in rows(run_dir, "eval.csv")[1:]} == {"40"}
    resumed = fakes.run(config.replace(resume=run_dir))
    assert fakes.tree_equal(resumed.host_state(), uninterrupted)
    for name in ("eval.csv", "train.csv"):
        assert rows(run_dir, name) == rows(str(tmp_path / "whole" / "run"), name)


@pytest.mark.parametrize("signum", ["SIGINT", "SIGTERM"])
def test_a_stop_signal_checkpoints_mid_chunk_and_the_resume_is_bitwise_equal(tmp_path, signum, uninterrupted):
    import json
    import signal

    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10)
    program = fakes.SignalOnPiece(fakes.shared_program(config), n=5, signum=getattr(signal, signum))
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    assert stopped.value.exit_code == 128 + getattr(signal, signum) and stopped.value.step == 50  # 5 pieces of 10
    assert signal.getsignal(signal.SIGINT) is before  # handlers restored (SIG_IGN where a shell started us in the background)
    run_dir = str(tmp_path / "run")
    assert checkpoint.Checkpointer(run_dir, {}, create=False).steps() == [40, 50]
    summary = json.load(open(os.path.join(run_dir, "summary.json")))
    assert summary["status"] == f"interrupted ({signum})" and summary["step"] == 50
    resumed = fakes.run(config.replace(resume=run_dir))
    assert fakes.tree_equal(resumed.host_state(), uninterrupted)


def _kill_and_resume(tmp_path, name, delay_s):
    """Starts the worker process, SIGKILLs it `delay_s` after its training starts, then resumes the run
    to its end in this process (or runs it afresh, when it died before its first checkpoint).
    Returns the final checkpoint's hashes."""
    import shutil
    import time

    import fault_worker

    worker = [sys.executable, os.path.join(ROOT, "tests", "fault_worker.py"), str(tmp_path), name]
    process = subprocess.Popen(worker, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    for line in process.stdout:
        if line.startswith("training from step"):
            break
    time.sleep(delay_s)
    process.kill()
    process.communicate()
    run_dir = tmp_path / name
    has_checkpoint = (run_dir / "checkpoints").is_dir() and any(
        p.name.isdigit() for p in (run_dir / "checkpoints").iterdir())
    if not has_checkpoint:  # killed before any checkpoint: nothing to resume, start over
        shutil.rmtree(run_dir)
    fakes.run(fault_worker.config(str(tmp_path), name, resume=has_checkpoint))
    return _final_hashes(str(run_dir))


def _fault_moments(count):
    return [float(x) for x in np.random.default_rng(20261217).uniform(0.0, 3.0, size=count)]


@pytest.fixture(scope="module")
def fault_reference(tmp_path_factory):
    import fault_worker

    out = tmp_path_factory.mktemp("fault_reference")
    fakes.run(fault_worker.config(str(out), "whole"))
    return _final_hashes(str(out / "whole"))


@pytest.mark.xdist_group("fault_reference")  # one worker runs these, so the reference run is trained once
@pytest.mark.parametrize("delay_s", _fault_moments(3), ids=lambda d: f"{d:.2f}s")
def test_killed_at_a_random_moment_the_resumed_run_is_bitwise_equal(tmp_path, delay_s, fault_reference):
    assert _kill_and_resume(tmp_path, "killed", delay_s) == fault_reference


@pytest.mark.slow
@pytest.mark.parametrize("delay_s", _fault_moments(20), ids=lambda d: f"{d:.2f}s")
def test_killed_at_twenty_random_moments_every_resume_is_bitwise_equal(tmp_path, delay_s, fault_reference):
    assert _kill_and_resume(tmp_path, "killed", delay_s) == fault_reference
