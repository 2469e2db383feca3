"""The measurement tools in benchmarks/ run end to end on tiny cases: they print their tables and write
JSON with every column. Nothing here is timed or compared against a speed (benchmarks are not tests)."""
import importlib.util
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import pytest

import envs
from benchmarks import bench, envs_bench

ROOT = pathlib.Path(__file__).resolve().parents[1]
# TD3 (one learner to trace and compile; every algorithm's program comes from the same build and
# step), small networks and minibatches: the tools are checked for running end to end, not for speed.
HIDDEN, BATCH = 32, 32
TINY = ["--tasks", "cartpole-balance", "--algo", "td3", "--backends", "mujoco", "--seeds", "2", "--iters", "2",
        "--reps", "1", "--buffer-size", "300", "--episode-length", "50", "--opt-level", "0",
        "--hidden-sizes", str(HIDDEN), str(HIDDEN), "--batch-size", str(BATCH)]


def load_script(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("overlap", [
    "off",
    pytest.param("both", marks=pytest.mark.slow),  # adds the overlapped row: another training chunk to compile
])
def test_bench_times_the_step_functions_and_writes_every_column(tmp_path, capsys, monkeypatch, overlap):
    """A plain row, and with --overlap both an overlapped one after it. The lowered module's FLOP count
    is withheld (as on a GPU), so the row's FLOPs come from the compiled one-update program of the
    step's own functions."""
    def no_analysis(self):
        raise NotImplementedError("no FLOPs from the lowered module")

    monkeypatch.setattr(jax.stages.Lowered, "cost_analysis", no_analysis)
    out = tmp_path / "bench.json"
    result = bench.main(TINY + ["--overlap", overlap, "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["rows"] == json.loads(json.dumps(result["rows"]))
    plain, *overlapped = written["rows"]
    assert len(overlapped) == (overlap == "both")
    assert "error" not in plain and plain["overlap"] is False, plain
    assert plain["algo"] == "td3" and plain["fuse"] is False and "gating" not in plain  # --fuse auto, as it became
    assert plain["host_callback"] == "auto"
    for key in ("iter_ms", "seed_steps_per_s", "env_ms", "update_ms", "compile_s", "update_flops", "update_tflops"):
        assert plain[key] is not None and plain[key] > 0, key
    # At least the first layer of TD3's two critics on the minibatch (a multiply-add: 2 FLOPs), both seeds.
    obs_size, action_size = 5, 1  # cartpole
    assert plain["update_flops"] >= 2 * 2 * 2 * BATCH * (obs_size + action_size) * HIDDEN
    assert (plain["hidden_sizes"], plain["batch_size"]) == ([HIDDEN, HIDDEN], BATCH)
    for row in overlapped:  # the full iteration only
        assert "error" not in row and row["overlap"] is True, row
        assert row["iter_ms"] > 0 and "env_ms" not in row
    assert written["platform"] == "cpu" and written["versions"]
    table = capsys.readouterr().out
    assert "cartpole-balance" in table and "off" in table and "iter ms" in table


def test_bench_rows_per_nonfinite_and_delay_setting_timed_in_turn(tmp_path, capsys, monkeypatch):
    """--nonfinite freeze off and --delay select branch give a row each, and --in-turn times their
    full iterations in turn (the full iteration only here: the component programs are the test above's).
    --host-callback pure sets $BOXD_HOST_CALLBACK for the rows' envs only (the test above has the default)."""
    full_case = bench.prepare_case
    monkeypatch.setattr(bench, "prepare_case", lambda *args, **kwargs: full_case(*args, **{**kwargs, "components": False}))
    monkeypatch.delenv("BOXD_HOST_CALLBACK", raising=False)
    from envs import host

    made = []  # the callback each host env was built with
    read = host.host_callback
    monkeypatch.setattr(host, "host_callback", lambda: made.append(read()) or made[-1])
    out = tmp_path / "bench.json"
    bench.main(TINY + ["--nonfinite", "freeze", "off", "--delay", "select", "branch", "--host-callback", "pure",
                       "--in-turn", "--out", str(out)])
    assert made and set(made) == {"pure"}
    written = json.loads(out.read_text())
    assert written["in_turn"] is True
    assert [(r["nonfinite"], r["delay"], r["host_callback"]) for r in written["rows"]] == [
        ("freeze", "select", "pure"), ("freeze", "branch", "pure"), ("off", "select", "pure"), ("off", "branch", "pure")]
    assert "BOXD_HOST_CALLBACK" not in os.environ
    for row in written["rows"]:
        assert "error" not in row and len(row["iter_ms_all"]) == row["reps"] and row["iter_ms"] > 0, row
    assert " chk dly " in capsys.readouterr().out


@pytest.mark.parametrize("backends", [
    ["mujoco"], pytest.param(["mjx", "mujoco"], marks=pytest.mark.slow),  # an MJX step compiles for minutes here
])
def test_envs_bench_writes_a_row_per_physics_and_batch(tmp_path, capsys, backends):
    report = envs_bench.main(["--tasks", "cartpole-balance", "--backends", *backends, "--solvers", "fast",
                              "--batches", "1", "3", "--steps", "3", "--dm-steps", "20", "--compile-workers", "2",
                              "--out", str(tmp_path)])
    (path,) = tmp_path.glob("envs_bench_cpu_*.json")
    written = json.loads(path.read_text())
    assert written == json.loads(json.dumps(report))
    rows = {(r["backend"], r["solver"], r["batch"]): r for r in written["mjx"]}
    expected = {("mujoco", "host MuJoCo C", 1), ("mujoco", "host MuJoCo C", 3)}
    if "mjx" in backends:
        expected |= {("mjx", "fast", 1), ("mjx", "fast", 3)}
    assert set(rows) == expected
    for row in rows.values():
        assert "error" not in row, row
        assert row["steps_per_s"] > 0 and row["ms_per_iteration"] > 0 and row["compile_s"] > 0
    # a reset per physics and a run per (physics, batch), all compiled by one compile_all call
    compiled = written["meta"]["compile"]["cartpole-balance"]
    assert compiled["programs"] == 3 * len(backends) and compiled["workers"] == 2
    assert written["dm_control"]["cartpole-balance"]["steps_per_s"] > 0
    assert "host MuJoCo C" in capsys.readouterr().out


@pytest.mark.parametrize("main", [bench.main, envs_bench.main], ids=["bench", "envs_bench"])
def test_benchmarks_take_the_dog_tasks_and_name_the_choices_for_a_bad_one(main, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--tasks", "dog-fetch"])  # refused by argparse, before anything is built
    assert exit_info.value.code == 2
    message = capsys.readouterr().err
    assert "dog-fetch" in message and all(name in message for name in envs.HARD_TASKS)


def test_compile_all_hands_back_a_failed_compilation_in_its_place():
    good = jax.jit(lambda x: x + 1).lower(jnp.zeros(3))

    class Broken:
        def compile(self):
            raise ValueError("no such program")

    compiled, seconds, wall = envs_bench.compile_all({"good": good, "broken": Broken()}, workers=2)
    assert isinstance(compiled["broken"], ValueError)
    assert (compiled["good"](jnp.ones(3)) == 2).all()
    assert set(seconds) == {"good", "broken"} and wall >= max(seconds.values())


def test_tables_render_the_committed_h100_results_and_their_ratio():
    tables = load_script("tables")
    results = ROOT / "benchmarks" / "results"
    ours = results / "2026-12-15_h100_bench_cheetah-run_host-v2.json"
    theirs = results / "2026-12-15_h100_paper_pipeline_cheetah-run.json"
    text = tables.main([str(ours), str(theirs)])
    best = max(r["seed_steps_per_s"] for r in json.loads(ours.read_text())["rows"])
    pipe = max(r["seed_steps_per_s"] for r in json.loads(theirs.read_text())["rows"])
    assert f"| {best / pipe:.1f}x |" in text and "NVIDIA H100" in text
    assert "| cheetah-run | mujoco | highest | on | cond | off | - | 10 | 4.943 |" in text

    # Per precision, and against the pipeline's best row of at most as many processes as seeds.
    text = tables.main([str(p) for p in sorted(results.glob("2026-12-15_h100_s8_*.json"))])
    assert "| cheetah-run | 1 | highest | 883 (mujoco, overlap on, gating select, fused on) | 159 (1) | 5.5x |" in text
    assert "| cheetah-run | 100 | highest | 11,852 " in text and "| 1,149 (10) | 10.3x |" in text
    assert "| cheetah-run | 100 | high | 15,478 " in text


def test_hlo_copies_counts_bytes_per_computation_and_names_cond_branches():
    tool = load_script("hlo_copies")
    hlo = "\n".join([
        "%keep (p: (f32[2,3])) -> f32[2,3] {",
        "  %a = f32[2,3]{1,0} get-tuple-element(%p), index=0",
        "  ROOT %copy.1 = f32[2,3]{1,0} copy(%a)",
        "}",
        "%drop (p: (f32[2,3])) -> f32[2,3] {",
        "  ROOT %b = f32[2,3]{1,0} constant(0)",
        "}",
        "ENTRY %main (x: f32[2,3], q: pred[]) -> f32[2,3] {",
        "  %copy.2 = s32[]{:T(256)} copy(%q)",
        "  %copy.3 = pred[4]{0} copy(%q)",
        "  ROOT %c = f32[2,3]{1,0} conditional(%q, %x, %x), branch_computations={%drop, %keep}",
        "}",
    ])
    row = tool.copies(hlo)
    assert row["conditionals"] == 1 and row["copies"] == 3 and row["copy_bytes"] == 24 + 4 + 4
    top = {t["computation"]: t for t in row["top"]}
    assert top["keep"] == {"computation": "keep", "bytes": 24, "copies": 1, "cond_branch": "true"}
    assert top["main"]["copies"] == 2 and top["main"]["cond_branch"] is None


def test_update_profile_writes_a_row_per_case_and_the_fused_update_has_fewer_ops(tmp_path, capsys):
    update_profile = load_script("update_profile")
    out = tmp_path / "profile.json"
    result = update_profile.main(["--seeds", "2", "--fuse", "off", "on", "--options", "trainer", "--reps", "2",
                                  "--hidden", "8", "--batch-size", "4", "--profile", "--opt-level", "0",
                                  "--out", str(out)])
    rows = json.load(open(out))["rows"]
    assert [(r["seeds"], r["fuse"]) for r in rows] == [(2, False), (2, True)] and rows == result["rows"]
    assert all(r["update_ms"] > 0 and r["profile"]["ms_by_op_kind"] for r in rows)
    unfused, fused = (r["top_level_ops"] for r in rows)
    assert fused["fusion"] < 0.7 * unfused["fusion"]  # one op for both learners, not two
    assert "update ms" in capsys.readouterr().out


def test_flat_optimizer_times_both_variants_and_they_compute_the_same(tmp_path, capsys):
    from benchmarks import flat_optimizer

    out = tmp_path / "flat.json"
    flat_optimizer.main(["--algos", "td3", "--seeds", "2", "--batch-size", "8", "--calls", "1", "--reps", "1",
                         "--out", str(out)])
    row = json.load(open(out))["rows"][0]
    assert row["per_leaf_ms"] > 0 and row["flat_ms"] > 0
    assert row["kernels_total"]["per_leaf"] > 0 and row["kernels_total"]["flat"] > 0
    assert row["max_state_difference"] < 1e-5  # the same Adam and Polyak math, up to FMA contraction
    assert "| td3 | 2 | " in capsys.readouterr().out


def test_reductions_ab_times_the_variants_and_each_changes_what_it_names(tmp_path, capsys):
    import flax.linen as nn
    import jax
    import jax.numpy as jnp

    from benchmarks import reductions_ab

    from boxd_mjx.agents import networks

    # the dot-sum LayerNorm is flax's function, to float rounding, on a row and on a batch
    x = 3.0 * jax.random.normal(jax.random.PRNGKey(0), (4, 64)) + 1.0
    params = nn.LayerNorm().init(jax.random.PRNGKey(1), x)
    for rows in (x, x[0]):
        assert jnp.allclose(reductions_ab.LayerNorm().apply(params, rows), nn.LayerNorm().apply(params, rows),
                            atol=2e-6)
    # and a DroQ critic traced under the variant's `nn` takes the parameters it was initialised with
    critic = networks.Critic(hidden_sizes=(64, 64), droq=True)
    obs, action = x[:, :10], x[:, 10:14]
    critic_params = critic.init(jax.random.PRNGKey(2), obs, action)
    patches, _ = reductions_ab.VARIANTS["dot-sums"]
    plain = critic.apply(critic_params, obs, action)
    original = networks.nn
    networks.nn = patches["nn"]
    try:
        assert jnp.allclose(critic.apply(critic_params, obs, action), plain, atol=1e-5)
    finally:
        networks.nn = original
    out = tmp_path / "reductions.json"
    reductions_ab.main(["--algos", "td3", "--seeds", "2", "--batch-size", "256", "--calls", "1", "--reps", "2",
                        "--out", str(out)])
    row = json.load(open(out))["rows"][0]
    assert set(row["median_ms"]) == set(reductions_ab.VARIANTS) and all(t > 0 for t in row["median_ms"].values())
    # the trainer's XLA:CPU splits reductions into reduce-windows; with the rewriter off there are none
    if jax.devices()[0].platform == "cpu":
        assert row["reduce_windows"]["trainer"] > 0 and row["reduce_windows"]["no-tree-reduction"] == 0
    assert "| td3 | 2 | " in capsys.readouterr().out


def test_delay_ab_times_select_and_branch_and_the_branch_is_a_conditional(tmp_path, capsys):
    from benchmarks import delay_ab, update_ab

    out = tmp_path / "delay.json"
    delay_ab.main(["--algos", "td3", "--seeds", "2", "--batch-size", "8", "--calls", "2", "--reps", "1",
                   "--out", str(out)])
    row = json.load(open(out))["rows"][0]
    assert row["select_ms"] > 0 and row["branch_ms"] > 0 and row["ratio"] > 0
    args = type("Args", (), {"seeds": 2, "batch_size": 8, "obs_size": 17, "action_size": 6})
    _, branch = delay_ab.branch_program("td3", args)
    _, select = update_ab.update_program("td3", args, {})
    assert " conditional(" in branch.as_text() and " conditional(" not in select.as_text()
    assert "| td3 | 2 | 8 |" in capsys.readouterr().out


def test_callback_ab_times_three_loops_that_agree(tmp_path, capsys):
    """No callback, pure_callback and the in-place buffer_callback: one row each, with the same
    results (the tool asserts the two callbacks' bits equal before timing)."""
    from benchmarks import callback_ab

    out = tmp_path / "callback_ab.json"
    callback_ab.main(["--batch", "3", "--width", "8", "--steps", "20", "--reps", "1", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    assert [r["callback"] for r in rows] == ["none", "pure", "buffer"]
    assert all(r["us_per_step"] > 0 and len(r["rounds_us"]) == 1 for r in rows)
    assert "| buffer | 3 x 8 |" in capsys.readouterr().out


@pytest.mark.slow  # a benchmark of a lever not kept (docs/performance.md); 15-30 s in the interpreter
def test_pallas_droq_kernels_compute_the_trainers_target_values(tmp_path, capsys):
    """In Pallas' interpreter: the two kernels give the trainer's critic values, dropout masks included
    (a wrong mask offset moves them by about half their largest size, and the check refuses it)."""
    pallas_droq = load_script("pallas_droq")
    out = tmp_path / "pallas.json"
    pallas_droq.main(["--seeds", "1", "--batch", "32", "--hidden", "64", "--block-rows", "16", "--reps", "1",
                      "--dropout-rate", "0.1", "--interpret", "--out", str(out)])
    row = json.loads(out.read_text())["rows"][0]
    assert row["max_abs_error"] < 1e-5 * max(row["max_abs_value"], 1.0)
    assert row["xla"]["ms"] > 0 and row["pallas"]["ms"] > 0 and "speedup" in row
    assert "| 1 | highest | 16, 4 |" in capsys.readouterr().out
