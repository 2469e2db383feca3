"""End to end on a real task: `python train.py ...` writes every output of the run directory.

The fast test reads the session's shared run (conftest's `cartpole_run`, on the default CPU physics:
MuJoCo C on host threads); the MJX one (`-m slow`) compiles an MJX step, minutes on this CPU. Both
compile without LLVM optimisation.
"""
import csv
import functools
import json

import numpy as np
import pytest

from boxd_mjx.tools import train
from boxd_mjx.training import program
from conftest import CARTPOLE_FLAGS, TEST_JIT_OPTIONS


@pytest.fixture
def fast_compile(monkeypatch):
    from boxd_mjx.training import trainer

    monkeypatch.setattr(trainer, "make_train", functools.partial(program.make_train, compiler_options=TEST_JIT_OPTIONS))


def test_train_py_writes_every_output(cartpole_run):
    # The defaults --backend auto and --boxd-fuse auto resolve on the CPU to MuJoCo C on host threads
    # (envs.auto_backend) and the unfused pair; config.json records what auto became.
    run_dir, out = cartpole_run  # 600 steps, warm-up 200, evaluations and checkpoints every 250, 2 kept
    assert str(run_dir) in out and "replay buffers: 2 seeds x 5,000 transitions" in out
    assert "(mujoco physics)" in out and "auto settings for 2 seeds on cpu: --backend mujoco, --boxd-fuse off" in out

    config = json.load(open(run_dir / "config.json"))
    assert config["task"] == "cartpole-balance" and config["steps"] == 600 and config["hidden_sizes"] == [32, 32]
    assert (config["backend"], config["boxd_fuse"], config["lr"], config["dropout"]) == ("mujoco", "off", 3e-4, 0.001)

    rows = list(csv.DictReader(open(run_dir / "eval.csv")))
    assert [(int(r["step"]), int(r["seed"])) for r in rows] == [(s, i) for s in (250, 500, 600) for i in (0, 1)]
    returns = np.array([float(r["return"]) for r in rows])
    assert np.all(np.isfinite(returns)) and np.all((returns >= 0) & (returns <= 1000))

    train_rows = list(csv.DictReader(open(run_dir / "train.csv")))
    assert len(train_rows) == 6
    for column in ("critic/loss", "critic/q_mean", "explore/critic/q_mean", "charts/explore_share",
                   "charts/seed_steps_per_s", "failed_step"):
        assert column in train_rows[0], column
    last = train_rows[-1]
    assert np.isfinite(float(last["critic/loss"])) and 0.0 <= float(last["charts/explore_share"]) <= 1.0
    assert int(last["charts/updates"]) == 100 and float(last["charts/seed_steps_per_s"]) > 0

    summary = json.load(open(run_dir / "summary.json"))
    assert summary["status"] == "finished" and summary["step"] == 600 and summary["failed_seeds"] == {}
    assert summary["final"]["step"] == 600 and np.isfinite(summary["final"]["iqm"])
    assert summary["final"]["iqm"] == pytest.approx(np.mean(returns[-2:]))  # IQM of 2 is their mean

    png = run_dir / "curve.png"
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    image = matplotlib.image.imread(str(png))
    assert image.ndim == 3 and image.shape[0] > 100 and image.shape[1] > 100

    from boxd_mjx.training import checkpoint

    assert checkpoint.Checkpointer(str(run_dir), {}, create=False).steps() == [500, 600]


@pytest.mark.slow  # an MJX cartpole step compiles for minutes on this CPU
def test_train_py_trains_on_mjx_physics(tmp_path, fast_compile, capsys):
    flags = CARTPOLE_FLAGS + ["--backend", "mjx", "--steps", "300", "--warmup", "100", "--eval-every", "300",
                              "--eval-episodes", "2", "--checkpoint-every", "300", "--out", str(tmp_path), "--name", "mjx"]
    assert train.main(flags) == 0
    assert "(mjx physics)" in capsys.readouterr().out
    summary = json.load(open(tmp_path / "mjx" / "summary.json"))
    assert summary["physics_backend"] == "mjx" and summary["status"] == "finished"
    assert summary["failed_seeds"] == {} and np.isfinite(summary["final"]["iqm"])
    rows = list(csv.DictReader(open(tmp_path / "mjx" / "train.csv")))
    assert np.isfinite(float(rows[-1]["critic/loss"])) and int(rows[-1]["charts/updates"]) == 200
