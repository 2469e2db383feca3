"""`python -m benchmarks.bench --algo A B ...`: a row per algorithm, each built by the trainer's own
`build` and `make_train` with that algorithm's defaults, and bad input refused before anything
compiles. Compiling and timing are replaced here (tests/test_bench_smoke.py runs them end to end):
only the programs' construction and the lowering of the trainer's chunk run."""
import json

import pytest

from benchmarks import bench, tables
from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.training import build

TINY = ["--tasks", "cartpole-balance", "--backends", "mujoco", "--seeds", "2", "--iters", "2", "--reps", "1",
        "--buffer-size", "300", "--episode-length", "50"]


def test_a_row_per_algorithm_with_its_own_resolved_settings(tmp_path, monkeypatch, capsys):
    lowered_names = []

    def no_compile(lowered, workers):
        lowered_names.extend(lowered)
        return {key: None for key in lowered}, {key: 0.0 for key in lowered}, 0.0

    def no_timing(case, compiled, compile_s, iter_times=None):
        return {**case.row, "iter_ms": 1.0, "seed_steps_per_s": 2.0, "compile_s": 0.0}

    full_case = bench.prepare_case  # the real build and lowering, of the full iteration only (cheaper)
    monkeypatch.setattr(bench, "prepare_case", lambda *args, **kwargs: full_case(*args, **{**kwargs, "components": False}))
    monkeypatch.setattr(bench, "compile_all", no_compile)
    monkeypatch.setattr(bench, "run_case", no_timing)
    out = tmp_path / "bench.json"
    bench.main(TINY + ["--algo", "td3", "sac", "--fuse", "off", "on", "--out", str(out)])
    rows = json.loads(out.read_text())["rows"]
    # --fuse makes no second row for algorithms without a fused form
    assert [(r["algo"], r["batch_size"], r["config"]["algo"]) for r in rows] == [("td3", 256, "td3"), ("sac", 256, "sac")]
    td3, sac = rows
    assert td3["learner_settings"]["hidden_sizes"] == [256, 256] and td3["learner_settings"]["policy_delay"] == 2
    assert sac["learner_settings"]["init_temperature"] == 1.0 and "policy_delay" not in sac["learner_settings"]
    # both cases' programs went to one compilation, so the compile-all-first design holds
    assert sorted({case for case, _ in lowered_names}) == [0, 1]
    table = capsys.readouterr().out
    assert " td3 " in table and " sac " in table
    # benchmarks/tables.py: each row beside the reference algorithm's row of the same case
    text = tables.algorithms_table(json.loads(out.read_text()), reference="td3")
    assert "| cartpole-balance | 2 | sac | 256 | 2 x 256-256 | 1.0 | - | - | 2.0 | - | - | 1.00 | - | - |" in text


def test_all_names_every_algorithm_once_in_order():
    assert bench.algo_names(["bro", "all"]) == ["bro", *[a for a in ALL_LEARNERS if a != "bro"]]


def test_each_algorithm_keeps_its_own_batch_unless_told_and_bad_input_stops_before_compiling(monkeypatch, capsys):
    for algo, own in (("td3", 256), ("bro", 128), ("bro-boxd", 128), ("top", 256)):
        config = lambda batch: bench.bench_config("cartpole-balance", algo, "mujoco", 2, "fast", "highest", 300, 50,
                                                  batch_size=batch)
        assert build.settle(config(None)).batch_size == own
        assert build.settle(config(64)).batch_size == 64
    bro = bench.resolved_settings(build.settle(bench.bench_config("cartpole-balance", "bro", "mujoco", 2, "fast",
                                                                   "highest", 300, 50)))
    assert bro["critic_width"] == 512 and bro["num_quantiles"] == 100 and bro["hidden_sizes"] is None
    small = bench.resolved_settings(build.settle(bench.bench_config("cartpole-balance", "bro", "mujoco", 2, "fast",
                                                                     "highest", 300, 50, hidden_sizes=(64, 64))))
    assert small["critic_width"] == small["actor_width"] == 64 and small["critic_blocks"] == 2  # what the row ran

    def must_not_compile(*args, **kwargs):
        raise AssertionError("compiled despite bad input")

    monkeypatch.setattr(bench, "prepare_case", must_not_compile)
    monkeypatch.setattr(bench, "compile_all", must_not_compile)
    with pytest.raises(SystemExit) as stop:
        bench.main(TINY + ["--algo", "td3", "bro", "--batch-size", "301"])
    assert stop.value.code == 2 and "--batch-size 301" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        bench.main(TINY + ["--algo", "td3", "nope"])
    assert "nope" in capsys.readouterr().err
