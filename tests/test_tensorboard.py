"""The dashboards: TensorBoard event files with the same numbers as the CSVs, read back and purged on
resume; and Weights & Biases (offline) logging the same scalars."""
import os
import struct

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
    log.write(1, {"x": 1.0})
    log.write(2, {"x": 2.0})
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


def test_noise_columns_stay_out_of_the_dashboards(tmp_path):
    """failed_step (per seed, -1 while finite) and TD3's actor/updated (its chunk mean is 1 / policy_delay)
    stay in train.csv only; the dashboards get the count of frozen seeds."""
    logger = metrics.RunLogger(str(tmp_path), "t", tensorboard=True)
    per_seed = {"actor/loss": np.array([1.0, 2.0]), "actor/updated": np.array([0.5, 0.5]),
                "failed_step": np.array([-1, 30])}
    logger.log_train(40, [0, 1], per_seed, {})
    logger.close()
    scalars = tensorboard.read_scalars(os.path.join(tmp_path, "tb"))
    assert set(scalars) == {"actor/loss", "charts/failed_seeds"}
    assert scalars["charts/failed_seeds"] == [(40, 1.0)]
    rows = metrics.read_csv(os.path.join(tmp_path, "train.csv"))
    assert [r["failed_step"] for r in rows] == ["-1", "30"] and rows[0]["actor/updated"] == "0.5"


def wandb_records(path):
    """The records of a W&B transaction log (run-ID.wandb): a 7-byte header (":W&B", 0xBEE1, version),
    then LevelDB's log format, 32 KiB blocks of chunks (crc32, u16 length, type: full, first, middle, last)."""
    data = open(path, "rb").read()
    if data[:4] != b":W&B":
        pytest.skip(f"{path}: not the W&B transaction log this reader knows")
    pos, pending = 7, b""
    while pos + 7 <= len(data):
        left = 32768 - pos % 32768
        if left < 7:  # a block's tail too short for a chunk header is padding
            pos += left
            continue
        _, length, kind = struct.unpack("<IHB", data[pos:pos + 7])
        chunk, pos = data[pos + 7:pos + 7 + length], pos + 7 + length
        if kind == 1:
            yield chunk
        elif kind in (2, 3):
            pending = (pending if kind == 3 else b"") + chunk
        elif kind == 4:
            yield pending + chunk


def read_wandb_history(run_dir) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] of the history records in the offline W&B runs under run_dir/wandb, in
    step order (the runs' folders are named by the second they started and a random id, so two runs
    of one second do not sort in the order they ran)."""
    import glob
    import json

    from wandb.proto import wandb_internal_pb2

    history: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(glob.glob(os.path.join(run_dir, "wandb", "offline-run-*", "run-*.wandb"))):
        for data in wandb_records(path):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(data)
            if record.WhichOneof("record_type") != "history":
                continue
            step = int(record.history.step.num)
            for item in record.history.item:
                tag = item.key or "/".join(item.nested_key)
                if not tag.startswith("_"):
                    history.setdefault(tag, []).append((step, json.loads(item.value_json)))
    return {tag: sorted(points, key=lambda point: point[0]) for tag, points in history.items()}


def test_wandb_offline_logs_the_tensorboard_scalars(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    from boxd_mjx.training import wandb_log

    assert wandb_log.problem() is None  # offline: no account needed
    logger = metrics.RunLogger(str(tmp_path), "t", tensorboard=True, wandb={"task": "cheetah-run", "algo": "td3"})
    seeds = [3, 7]
    _log_chunk(logger, 10, seeds, 1.0)
    _log_chunk(logger, 20, seeds, 2.0)
    logger.log_eval(20, seeds, [5.0, 9.0])
    logger.close()
    tb = tensorboard.read_scalars(os.path.join(tmp_path, "tb"))
    history = read_wandb_history(str(tmp_path))
    assert {tag: sorted(points) for tag, points in history.items()} == {
        tag: [(s, pytest.approx(v)) for s, v in points] for tag, points in tb.items()}
    assert history["losses/critic"] == [(10, 2.0), (20, 4.0)]


def test_wandb_without_the_package_or_credentials_is_refused_before_compiling(tmp_path, monkeypatch):
    import importlib.util

    from boxd_mjx.training import build, wandb_log
    from boxd_mjx.training.config import ConfigError, TrainConfig

    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    monkeypatch.setenv("WANDB_MODE", "online")
    monkeypatch.setenv("NETRC", str(tmp_path / "no-netrc"))
    config = TrainConfig(task="cartpole-balance", algo="td3", wandb=True, out=str(tmp_path))
    if importlib.util.find_spec("wandb") is not None:
        with pytest.raises(ConfigError, match="--wandb True: no W&B credentials .*WANDB_MODE=offline"):
            build.settle(config)
        monkeypatch.setenv("WANDB_API_KEY", "x" * 40)
        build.settle(config)  # a key is enough to start
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(ConfigError, match="pip install wandb"):
        build.settle(config)
    assert wandb_log.problem().startswith("needs the wandb package")
