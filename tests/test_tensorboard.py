"""TensorBoard event files: the same numbers as the CSVs, read back, and purged on resume."""
import os

import numpy as np
import pytest

from boxd_mjx.training import metrics, tensorboard


def _log_chunk(logger, step, seeds, scale):
    per_seed = {"losses/critic": np.array([1.0, 3.0]) * scale, "charts/episode_return": np.array([np.nan, 4.0])}
    logger.log_train(step, seeds, per_seed, {"charts/seed_steps_per_s": 100.0 * scale})


def test_event_files_hold_the_csv_numbers(tmp_path):
    logger = metrics.RunLogger(str(tmp_path), "t", tensorboard=True)
    seeds = [3, 7]
    _log_chunk(logger, 10, seeds, 1.0)
    _log_chunk(logger, 20, seeds, 2.0)
    aggregate = logger.log_eval(20, seeds, [5.0, 9.0])
    logger.close()

    scalars = tensorboard.read_scalars(os.path.join(tmp_path, "tb"))
    assert scalars["losses/critic"] == [(10, 2.0), (20, 4.0)]  # mean over seeds
    assert scalars["charts/episode_return"] == [(10, 4.0), (20, 4.0)]  # NaN seeds left out of the mean
    assert scalars["charts/seed_steps_per_s"] == [(10, 100.0), (20, 200.0)]
    assert scalars["eval/return/seed_3"] == [(20, 5.0)]
    assert scalars["eval/return/seed_7"] == [(20, 9.0)]
    assert scalars["eval/iqm"] == [(20, pytest.approx(aggregate["iqm"]))]
    assert scalars["eval/iqm_std"] == [(20, pytest.approx(aggregate["iqm_std"]))]


def test_resume_purges_events_after_the_checkpoint(tmp_path):
    seeds = [0, 1]
    first = metrics.RunLogger(str(tmp_path), "t", tensorboard=True)
    for step in (10, 20, 30):
        _log_chunk(first, step, seeds, float(step))
    first.close()

    # A resume from step 20 drops the step-30 rows of train.csv, and must hide step 30's events too.
    second = metrics.RunLogger(str(tmp_path), "t", tensorboard=True)
    second.truncate(20)
    _log_chunk(second, 30, seeds, -1.0)
    second.close()

    scalars = tensorboard.read_scalars(os.path.join(tmp_path, "tb"))
    assert scalars["losses/critic"] == [(10, 20.0), (20, 40.0), (30, -2.0)]
    assert len(os.listdir(os.path.join(tmp_path, "tb"))) == 2  # one file per writer, none overwritten


def test_a_record_cut_off_by_a_kill_is_ignored(tmp_path):
    log = tensorboard.TensorBoardLog(str(tmp_path))
    log.train(1, {"x": np.array([1.0])}, {})
    log.train(2, {"x": np.array([2.0])}, {})
    log.close()
    (path,) = [os.path.join(log.log_dir, f) for f in os.listdir(log.log_dir)]
    with open(path, "r+b") as f:
        f.truncate(os.path.getsize(path) - 3)
    assert tensorboard.read_scalars(log.log_dir)["x"] == [(1, 1.0)]


def test_off_writes_no_event_files(tmp_path):
    logger = metrics.RunLogger(str(tmp_path), "t")
    _log_chunk(logger, 10, [0, 1], 1.0)
    logger.close()
    assert not os.path.exists(os.path.join(tmp_path, "tb"))
