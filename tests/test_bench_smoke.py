"""`python -m boxd_mjx.bench` end to end on a tiny case: it runs, prints its table and writes JSON
with every column. Nothing here is timed or compared against a speed (benchmarks are not tests)."""
import json

from boxd_mjx import bench


def test_bench_writes_rows_for_plain_and_overlapped_iterations(tmp_path, capsys):
    out = tmp_path / "bench.json"
    result = bench.main(["--tasks", "cartpole-balance", "--backends", "mujoco", "--seeds", "2", "--iters", "2",
                         "--reps", "1", "--buffer-size", "300", "--episode-length", "50", "--opt-level", "0",
                         "--overlap", "both", "--out", str(out)])
    written = json.loads(out.read_text())
    assert written["rows"] == json.loads(json.dumps(result["rows"]))
    plain, overlapped = written["rows"]
    assert "error" not in plain and "error" not in overlapped, written["rows"]
    assert (plain["overlap"], overlapped["overlap"]) == (False, True)
    for key in ("iter_ms", "seed_steps_per_s", "env_ms", "update_ms", "compile_s", "update_flops"):
        assert plain[key] is not None and plain[key] > 0, key
    assert overlapped["iter_ms"] > 0 and "env_ms" not in overlapped  # full iteration only
    assert written["platform"] == "cpu" and written["versions"]
    table = capsys.readouterr().out
    assert "cartpole-balance" in table and " on " in table and "off" in table
