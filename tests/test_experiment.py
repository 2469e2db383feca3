"""The experiment runner: pair states, validation before any run, and (slow) a whole resumable run."""
import json
import os

import pytest

from boxd_mjx.tools import experiment

TINY = ["--warmup", "500", "--eval-every", "1000", "--eval-episodes", "1", "--episode-length", "100",
        "--buffer-size", "5000", "--hidden-sizes", "32", "32", "--batch-size", "32"]


def test_pair_states(tmp_path):
    run = tmp_path / "cheetah-run_td3"
    assert experiment.pair_state(str(run)) == "new"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert experiment.pair_state(str(run)) == "stale"  # a start that never reached a checkpoint
    (run / "checkpoints" / "50000").mkdir(parents=True)
    assert experiment.pair_state(str(run)) == "resumable"
    (run / "summary.json").write_text(json.dumps({"status": "running"}))
    assert experiment.pair_state(str(run)) == "resumable"
    (run / "summary.json").write_text(json.dumps({"status": "finished"}))
    assert experiment.pair_state(str(run)) == "finished"


def test_bad_pairs_are_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "exp"
    rc = experiment.main(["--tasks", "cheetah-run", "nope-task", "--algos", "td3", "--out", str(out)])
    assert rc == 2 and "nope-task / td3: --task 'nope-task': not one of" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cheetah-run", "--algos", "td3", "--out", str(out), "--", "--warmup", "-1"])
    assert rc == 2 and "--warmup -1: must be at least 0" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cheetah-run", "--algos", "td3", "--out", str(out), "--concurrent", "0"])
    assert rc == 2 and "--concurrent 0" in capsys.readouterr().err
    assert not out.exists()


def test_commands_pass_the_flags_and_resume(tmp_path):
    args = experiment.main.__globals__["argparse"].Namespace(out=str(tmp_path), seeds="0-9", steps=1000)
    fresh = experiment.pair_command("hopper-hop", "boxd-td3", args, ["--preset", "paper"], resume=False)
    assert fresh[-2:] == ["--preset", "paper"] and fresh[fresh.index("--name") + 1] == "hopper-hop_boxd-td3"
    resumed = experiment.pair_command("hopper-hop", "boxd-td3", args, ["--preset", "paper"], resume=True)
    assert resumed[resumed.index("--resume") + 1] == os.path.join(str(tmp_path), "hopper-hop_boxd-td3")


@pytest.mark.slow
def test_two_pairs_run_concurrently_and_a_second_call_skips_them(tmp_path):
    out = str(tmp_path / "exp")
    argv = ["--tasks", "cartpole-balance", "--algos", "td3", "sac", "--seeds", "0-1", "--steps", "2000",
            "--out", out, "--concurrent", "2", "--", *TINY]
    assert experiment.main(argv) == 0
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    assert {k: v["status"] for k, v in manifest["pairs"].items()} == {
        "cartpole-balance_td3": "finished", "cartpole-balance_sac": "finished"}
    assert all(v["final"]["step"] == 2000 for v in manifest["pairs"].values())
    mtime = os.path.getmtime(os.path.join(out, "cartpole-balance_td3", "summary.json"))
    assert experiment.main(argv) == 0  # everything finished: nothing runs again
    assert os.path.getmtime(os.path.join(out, "cartpole-balance_td3", "summary.json")) == mtime
