"""The experiment runner: run states, validation before any run, packing runs into programs, and a
whole experiment (one packed program, each run's directory as its run alone, a second call skipping it)."""
import json
import os

import pytest

from boxd_mjx.tools import experiment
from boxd_mjx.tools import train as train_cli

TINY = ["--warmup", "100", "--eval-every", "200", "--eval-episodes", "1", "--episode-length", "100",
        "--buffer-size", "1000", "--hidden-sizes", "8", "--batch-size", "16", "--no-tensorboard"]


def test_run_states(tmp_path):
    run = tmp_path / "cheetah-run_td3"
    assert experiment.run_state(str(run)) == ("new", 0)
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert experiment.run_state(str(run)) == ("stale", 0)  # a start that never reached a checkpoint
    (run / "checkpoints" / "50000").mkdir(parents=True)
    (run / "checkpoints" / "100000").mkdir(parents=True)
    assert experiment.run_state(str(run)) == ("resumable", 100000)
    (run / "summary.json").write_text(json.dumps({"status": "running"}))
    assert experiment.run_state(str(run)) == ("resumable", 100000)
    (run / "summary.json").write_text(json.dumps({"status": "finished"}))
    assert experiment.run_state(str(run)) == ("finished", 0)


def test_bad_runs_are_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "exp"
    rc = experiment.main(["--tasks", "cheetah-run", "nope-task", "--algos", "td3", "--out", str(out)])
    assert rc == 2 and "--task 'nope-task': not one of" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cheetah-run", "--algos", "td3", "--out", str(out), "--", "--warmup", "-1"])
    assert rc == 2 and "cheetah-run_td3: --warmup -1: must be at least 0" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cheetah-run", "--algos", "td3", "--out", str(out), "--concurrent", "0"])
    assert rc == 2 and "--concurrent 0" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cheetah-run", "--algos", "td3", "--out", str(out), "--grid", "lr=fast"])
    assert rc == 2 and "--grid lr=fast: 'fast' is not a number" in capsys.readouterr().err
    assert not out.exists()


def test_the_steps_default_is_the_trainers():
    args, flags = experiment.parse(["--tasks", "cheetah-run", "--algos", "td3", "--out", "x"])
    assert args.steps == train_cli.parse_args([]).steps


def test_runs_pack_into_programs_by_domain_and_step(tmp_path):
    out = str(tmp_path)
    runs = experiment.experiment_runs(["hopper-hop", "hopper-stand", "cheetah-run"], ["td3", "boxd-td3"],
                                      ["--seeds", "0-1", "--steps", "1000", *TINY], out)
    names = lambda programs: [[run.name for run in program] for program in programs]
    assert names(experiment.plan_programs(runs, pack=True)) == [
        ["hopper-hop_td3", "hopper-hop_boxd-td3", "hopper-stand_td3", "hopper-stand_boxd-td3"],
        ["cheetah-run_td3", "cheetah-run_boxd-td3"]]
    assert len(experiment.plan_programs(runs, pack=False)) == 6
    # a run that continues from a checkpoint packs only with runs at its step
    resumable = [experiment.dataclasses.replace(runs[0], state="resumable", step=200,
                                                config=runs[0].config.replace(resume=None))] + runs[1:4]
    assert names(experiment.plan_programs(resumable, pack=True)) == [
        ["hopper-hop_boxd-td3", "hopper-stand_td3", "hopper-stand_boxd-td3"], ["hopper-hop_td3"]]
    grid = experiment.experiment_runs(["cartpole-balance"], ["td3"], ["--steps", "1000", *TINY], out,
                                      grid_specs=["lr=1e-4,3e-4"])
    assert [run.name for run in grid] == ["cartpole-balance_td3_lr-0.0001", "cartpole-balance_td3_lr-0.0003"]


def test_an_experiment_runs_one_program_and_each_run_is_its_run_alone(tmp_path):
    """Two grid points of one task: one program (manifest.json names it and its runs); each run's
    eval.csv equals the same run trained alone by boxd-train; a second call finds them finished."""
    out = str(tmp_path / "exp")
    argv = ["--tasks", "cartpole-balance", "--algos", "td3", "--seeds", "0-1", "--steps", "400", "--out", out,
            "--grid", "tau=0.005,0.01", "--", *TINY]
    assert experiment.main(argv) == 0
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    (program,) = manifest["programs"].values()
    assert program["status"] == "finished" and program["runs"] == [
        "cartpole-balance_td3_tau-0.005", "cartpole-balance_td3_tau-0.01"]
    assert {name: run["status"] for name, run in manifest["runs"].items()} == dict.fromkeys(program["runs"], "finished")
    alone = tmp_path / "alone"
    assert train_cli.main(["--task", "cartpole-balance", "--algo", "td3", "--seeds", "0-1", "--steps", "400",
                           "--tau", "0.01", "--out", str(alone), "--name", "run", "--no-progress", *TINY]) == 0
    assert open(os.path.join(out, program["runs"][1], "eval.csv")).read() == (alone / "run" / "eval.csv").read_text()
    mtime = os.path.getmtime(os.path.join(out, program["runs"][0], "summary.json"))
    assert experiment.main(argv) == 0  # everything finished: nothing runs again
    assert os.path.getmtime(os.path.join(out, program["runs"][0], "summary.json")) == mtime


@pytest.mark.slow
def test_two_programs_run_concurrently(tmp_path):
    out = str(tmp_path / "exp")
    argv = ["--tasks", "cartpole-balance", "point_mass-easy", "--algos", "td3", "--seeds", "0-1", "--steps", "400",
            "--out", out, "--concurrent", "2", "--", *TINY]
    assert experiment.main(argv) == 0
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    assert len(manifest["programs"]) == 2 and all(p["status"] == "finished" for p in manifest["programs"].values())
