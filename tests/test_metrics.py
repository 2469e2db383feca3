"""IQM / IQM-std (rliable's definition) and the run directory's log files."""
import csv
import json
import os

import numpy as np
import pytest
from rliable.metrics import aggregate_iqm

from boxd_mjx.training import files, metrics, scoring


def rliable_iqm(scores):
    """rliable's own IQM of one task's runs (a (runs, 1) matrix). The trainer keeps its one-line
    copy (`scoring.iqm`) so training never imports rliable's pandas and arch."""
    return aggregate_iqm(np.asarray(scores, dtype=np.float64).reshape(-1, 1))


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5, 7, 10, 11, 40])
def test_iqm_matches_rliable_definition(n):
    rng = np.random.default_rng(n)
    scores = rng.normal(500, 200, size=n) ** 1.0
    assert scoring.iqm(scores) == pytest.approx(rliable_iqm(scores), rel=1e-12, abs=1e-9)


def test_iqm_hand_computed():
    scores = [0, 1, 2, 3, 4, 5, 6, 7, 8, 100]  # n=10: floor(2.5)=2 dropped each side -> 2..7
    assert scoring.iqm(scores) == pytest.approx(4.5)
    kept = scoring.interquartile_samples(scores)
    np.testing.assert_array_equal(kept, [2, 3, 4, 5, 6, 7])
    assert scoring.iqm_std(scores) == pytest.approx(np.std([2, 3, 4, 5, 6, 7]))  # ddof=0


def test_iqm_std_uses_exactly_the_samples_iqm_averages():
    rng = np.random.default_rng(0)
    for n in range(1, 30):
        scores = rng.normal(size=n)
        kept = scoring.interquartile_samples(scores)
        assert np.mean(kept) == pytest.approx(rliable_iqm(scores))
        assert scoring.iqm_std(scores) == pytest.approx(np.std(kept))
    assert scoring.iqm_std([3.0]) == 0.0


def test_run_logger_writes_and_truncates(tmp_path):
    logger = metrics.RunLogger(str(tmp_path), "test")
    for step in (10, 20, 30):
        agg = logger.log_eval(step, [0, 1, 2], [step, step + 1.0, step + 2.0])
        logger.log_train(step, [0, 1, 2], {"critic/loss": np.array([1.0, 2.0, np.nan])},
                         {"charts/seed_steps_per_s": 5.0})
    assert agg["iqm"] == pytest.approx(31.0)
    rows = list(csv.DictReader(open(tmp_path / "eval.csv")))
    assert rows[0] == {"step": "10", "seed": "0", "return": "10.0"} and len(rows) == 9
    train = list(csv.DictReader(open(tmp_path / "train.csv")))
    assert train[2]["critic/loss"] == "nan" and train[0]["charts/seed_steps_per_s"] == "5.0"

    png = logger.plot()
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image

    assert matplotlib.image.imread(png).ndim == 3

    logger.truncate(20)
    assert [r["step"] for r in csv.DictReader(open(tmp_path / "eval.csv"))] == ["10"] * 3 + ["20"] * 3
    assert sorted(logger.eval_history) == [10, 20]
    # A new logger (a resumed process) rebuilds the curve from eval.csv.
    steps, iqms, _ = metrics.RunLogger(str(tmp_path), "test").curve()
    np.testing.assert_array_equal(steps, [10, 20])
    assert iqms[1] == pytest.approx(21.0)


def test_logger_refuses_other_columns(tmp_path):
    logger = metrics.RunLogger(str(tmp_path), "t")
    logger.log_train(1, [0], {"a": np.array([1.0])}, {})
    with pytest.raises(ValueError, match="columns"):
        logger.log_train(2, [0], {"b": np.array([1.0])}, {})


def test_write_json_is_atomic_and_handles_numpy(tmp_path):
    path = str(tmp_path / "x.json")
    files.write_json(path, {"a": np.float32(1.5), "b": np.int64(2), "c": (1, 2), "d": np.arange(2)})
    assert json.load(open(path)) == {"a": 1.5, "b": 2, "c": [1, 2], "d": [0, 1]}
    assert not os.path.exists(path + ".tmp")
