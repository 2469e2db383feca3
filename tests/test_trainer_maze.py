"""A PointMaze run through the trainer writes each seed's success rate beside its return: eval.csv's
success column, summary.json's final and best success IQM, and a second panel of curve.png; and a
resumed logger reads the column back."""
import csv
import functools
import json
import os

import numpy as np

from boxd_mjx.training import metrics, program, trainer
from boxd_mjx.training.config import TrainConfig
import xla_codegen

TEST_JIT_OPTIONS = xla_codegen.JIT_OPTIONS


def test_pointmaze_medium_logs_success_rates(tmp_path):
    config = TrainConfig(task="pointmaze-medium", algo="td3", seeds="0-1", steps=60, warmup=20, eval_every=30,
                         checkpoint_every=60, buffer_size=100, batch_size=8, hidden_sizes=(8,), eval_episodes=4,
                         episode_length=30, eval_horizon=30, out=str(tmp_path), name="maze", progress=False)
    build = functools.partial(program.make_train, compiler_options=TEST_JIT_OPTIONS)
    result = trainer.run(config, build=build, log=lambda _: None)
    assert result.program.with_success

    with open(os.path.join(result.run_dir, metrics.EVAL_FILE)) as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == ["step", "seed", "return", "success"]
        rows = list(reader)
    assert [(int(r["step"]), int(r["seed"])) for r in rows] == [(30, 0), (30, 1), (60, 0), (60, 1)]
    rates = np.array([float(r["success"]) for r in rows])
    assert np.all((rates >= 0) & (rates <= 1)) and np.allclose(rates * 4, np.round(rates * 4))  # k of 4 episodes

    summary = json.load(open(os.path.join(result.run_dir, metrics.SUMMARY_FILE)))
    final = summary["final_success"]
    assert final["step"] == 60 and final["rates"] == {"0": rates[2], "1": rates[3]}
    assert final["iqm"] == np.mean(rates[2:]) and summary["best_success_iqm"] == max(np.mean(rates[:2]), final["iqm"])
    assert os.path.getsize(os.path.join(result.run_dir, metrics.CURVE_FILE)) > 0

    again = metrics.RunLogger(result.run_dir, "maze", success=True)  # as a resume rebuilds it
    assert again.success_history == {30: {0: rates[0], 1: rates[1]}, 60: {0: rates[2], 1: rates[3]}}


def test_success_column_only_for_goal_tasks(tmp_path):
    plain = metrics.RunLogger(str(tmp_path / "plain"), "plain")
    plain.log_eval(10, [0, 1], [1.0, 2.0])
    with open(os.path.join(plain.run_dir, metrics.EVAL_FILE)) as f:
        assert next(csv.reader(f)) == ["step", "seed", "return"]  # boxd_mjx.tools.plot reads it as before
    goal = metrics.RunLogger(str(tmp_path / "goal"), "goal", success=True)
    aggregate = goal.log_eval(10, [0, 1, 2, 3], [1.0, 2.0, 3.0, 4.0], [0.0, 0.5, 0.5, 1.0])
    assert aggregate["success_iqm"] == 0.5 and aggregate["iqm"] == 2.5
    goal.plot()
    for logger, success in ((plain, [0.5, 0.5]), (goal, None)):
        try:
            logger.log_eval(20, [0, 1], [1.0, 2.0], success)
        except ValueError as error:
            assert "success column" in str(error)
        else:
            raise AssertionError("a success rate that does not fit the run's eval.csv was accepted")
