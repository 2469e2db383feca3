"""The experiment runner: run states, validation before any run, packing runs into programs, a
whole experiment (one packed program, each run's directory as its run alone, a second call skipping
it), and the same experiment as Ray tasks on a local Ray cluster."""
import importlib.util
import json
import os
import sys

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


def _experiment_argv(out) -> list[str]:
    """Two grid points of one task, packed into one program by default."""
    return ["--tasks", "cartpole-balance", "--algos", "td3", "--seeds", "0-1", "--steps", "400", "--out", str(out),
            "--grid", "tau=0.005,0.01", "--poll-s", "0.5", "--", *TINY]


@pytest.fixture(scope="module")
def local_experiment(tmp_path_factory):
    """The experiment of `_experiment_argv` run by the local launcher: its directory."""
    out = tmp_path_factory.mktemp("local") / "exp"
    assert experiment.main(_experiment_argv(out)) == 0
    return out


ONE_WORKER = pytest.mark.xdist_group("local_experiment")  # one worker runs the local experiment, once


@ONE_WORKER
def test_an_experiment_runs_one_program_and_each_run_is_its_run_alone(local_experiment, tmp_path):
    """Two grid points of one task: one program (manifest.json names it and its runs); each run's
    eval.csv equals the same run trained alone by boxd-train; a second call finds them finished."""
    out = str(local_experiment)
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    (program,) = manifest["programs"].values()
    assert program["status"] == "finished" and program["runs"] == [
        "cartpole-balance_td3_tau-0.005", "cartpole-balance_td3_tau-0.01"]
    assert {name: run["status"] for name, run in manifest["runs"].items()} == dict.fromkeys(program["runs"], "finished")
    assert manifest["launcher"] == "local"
    alone = tmp_path / "alone"
    assert train_cli.main(["--task", "cartpole-balance", "--algo", "td3", "--seeds", "0-1", "--steps", "400",
                           "--tau", "0.01", "--out", str(alone), "--name", "run", "--no-progress", *TINY]) == 0
    assert open(os.path.join(out, program["runs"][1], "eval.csv")).read() == (alone / "run" / "eval.csv").read_text()
    mtime = os.path.getmtime(os.path.join(out, program["runs"][0], "summary.json"))
    assert experiment.main(_experiment_argv(out)) == 0  # everything finished: nothing runs again
    assert os.path.getmtime(os.path.join(out, program["runs"][0], "summary.json")) == mtime


def test_the_ray_launcher_is_refused_without_ray(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails, as where Ray is not installed
    out = tmp_path / "exp"
    rc = experiment.main(["--tasks", "cartpole-balance", "--algos", "td3", "--out", str(out), "--launcher", "ray"])
    assert rc == 2 and 'needs Ray, not installed here: pip install "boxd-mjx[ray]"' in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cartpole-balance", "--algos", "td3", "--out", str(out),
                          "--ray-gpus-per-program", "1"])
    assert rc == 2 and "--ray-gpus-per-program: only with --launcher ray" in capsys.readouterr().err
    rc = experiment.main(["--tasks", "cartpole-balance", "--algos", "td3", "--out", str(out), "--launcher", "local",
                          "--ray-address", "auto"])
    assert rc == 2 and "--ray-address: only with --launcher ray" in capsys.readouterr().err
    assert not out.exists()


@ONE_WORKER
@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason='needs Ray: pip install -e ".[dev]"')
@pytest.mark.parametrize("pack", ["on", pytest.param("off", marks=pytest.mark.slow)])
def test_programs_run_as_ray_tasks_on_a_local_cluster(local_experiment, tmp_path, monkeypatch, pack):
    """The same experiment as Ray tasks on a new local cluster: one program of two runs (--pack on),
    or two programs at once (--pack off). The manifest names the launcher, each program's node and
    its runs; each run's log and eval.csv are the local launcher's (runs sharing one program are
    bitwise the runs alone)."""
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    out = tmp_path / "ray"
    argv = _experiment_argv(out)
    cut = argv.index("--")
    assert experiment.main([*argv[:cut], "--pack", pack, "--launcher", "ray", "--ray-address", "local",
                            *argv[cut:]]) == 0
    manifest = json.load(open(out / "manifest.json"))
    assert manifest["launcher"] == "ray" and manifest["ray"]["gpus_per_program"] == 0
    assert manifest["device"].startswith("ray cluster at ")
    names = ["cartpole-balance_td3_tau-0.005", "cartpole-balance_td3_tau-0.01"]
    programs = manifest["programs"]
    assert sorted(run for program in programs.values() for run in program["runs"]) == names
    assert len(programs) == (1 if pack == "on" else 2)
    for name, program in programs.items():
        assert program["status"] == "finished" and program["node"] and program["launcher"] == "ray"
        assert (out / f"{name}.log").read_text().startswith("ray: started on node ")
    for name in names:
        assert manifest["runs"][name]["status"] == "finished"
        assert (out / name / "eval.csv").read_text() == (local_experiment / name / "eval.csv").read_text()


@pytest.mark.slow
def test_two_programs_run_concurrently(tmp_path):
    out = str(tmp_path / "exp")
    argv = ["--tasks", "cartpole-balance", "point_mass-easy", "--algos", "td3", "--seeds", "0-1", "--steps", "400",
            "--out", out, "--concurrent", "2", "--", *TINY]
    assert experiment.main(argv) == 0
    manifest = json.load(open(os.path.join(out, "manifest.json")))
    assert len(manifest["programs"]) == 2 and all(p["status"] == "finished" for p in manifest["programs"].values())
