"""TensorBoard event files of a run, under RUN_DIR/tb/, with the same tags as train.csv.

    tensorboard --logdir runs          # every run under runs/, one line each

Train tags (`losses/...`, `charts/...`) hold the mean over seeds of each chunk's row; evaluation
writes `eval/iqm`, `eval/iqm_std` and one `eval/return/seed_S` per seed (and `eval/success_iqm` on
goal tasks). A resumed run purges the
events after its checkpoint's step (TensorBoard's purge_step), as train.csv drops those rows.
`read_scalars` reads the files back without TensorBoard installed.
"""
from __future__ import annotations

import glob
import os
import struct
from typing import Mapping, Sequence

import numpy as np

from boxd_mjx.training import files

TB_DIR = "tb"


class TensorBoardLog:
    """A SummaryWriter opened on first use, flushed after every call so a killed run loses nothing."""

    def __init__(self, run_dir: str):
        self.log_dir = os.path.join(run_dir, TB_DIR)
        self._writer = None
        self._purge_step: int | None = None

    def purge_after(self, step: int) -> None:
        """Events newer than `step` (left by a run that was interrupted later) are dropped on reading."""
        self._purge_step = int(step) + 1

    def _open(self):
        if self._writer is None:
            from tensorboardX import SummaryWriter

            files.make_dir(self.log_dir)  # refused if tb/ is a symbolic link: the events stay in the run directory

            # A numbered suffix keeps two writers of one second apart (the name holds whole seconds)
            # and sorts them in the order they were opened, as TensorBoard reads them.
            count = len(glob.glob(os.path.join(self.log_dir, "events.out.tfevents.*")))
            self._writer = SummaryWriter(self.log_dir, purge_step=self._purge_step, flush_secs=10**6,
                                         filename_suffix=f".{count:04d}")
        return self._writer

    def train(self, step: int, per_seed: Mapping[str, np.ndarray], shared: Mapping[str, float]) -> None:
        writer = self._open()
        for tag, values in sorted(per_seed.items()):
            values = np.asarray(values, dtype=np.float64)
            finite = values[np.isfinite(values)]
            if finite.size:  # a metric that is NaN for every seed (no episode ended) is left out
                writer.add_scalar(tag, float(finite.mean()), step)
        for tag, value in sorted(shared.items()):
            writer.add_scalar(tag, float(value), step)
        self._flush()

    def eval(self, step: int, seeds: Sequence[int], returns: Sequence[float], iqm: float, iqm_std: float,
             success_iqm: float | None = None) -> None:
        writer = self._open()
        writer.add_scalar("eval/iqm", float(iqm), step)
        writer.add_scalar("eval/iqm_std", float(iqm_std), step)
        if success_iqm is not None:  # goal tasks: the IQM over seeds of the success rate
            writer.add_scalar("eval/success_iqm", float(success_iqm), step)
        for seed, ret in zip(seeds, returns):
            writer.add_scalar(f"eval/return/seed_{int(seed)}", float(ret), step)
        self._flush()

    def _flush(self) -> None:
        try:
            self._writer.flush()
        except OSError as error:  # a full disk
            raise files.WriteError(self.log_dir, error) from None

    def close(self) -> None:
        if self._writer is not None:
            writer, self._writer = self._writer, None
            try:
                writer.close()
            except OSError as error:
                raise files.WriteError(self.log_dir, error) from None


def _records(path: str):
    """The payloads of a TFRecord file: u64 length, u32 crc, data, u32 crc (crcs not checked)."""
    with open(path, "rb") as f:
        while True:
            head = f.read(12)
            if len(head) < 12:
                return
            (length,) = struct.unpack("<Q", head[:8])
            data = f.read(length)
            if len(data) < length or len(f.read(4)) < 4:
                return  # a record cut off by a kill: the file ends here
            yield data


def read_scalars(log_dir: str) -> dict[str, list[tuple[int, float]]]:
    """Every scalar in the event files of `log_dir`, tag -> [(step, value)] in step order.

    A purge marker (written by a resumed run) drops the earlier files' events at or after its step,
    as TensorBoard shows them.
    """
    from tensorboardX.proto import event_pb2

    scalars: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(glob.glob(os.path.join(log_dir, "events.out.tfevents.*"))):
        for data in _records(path):
            event = event_pb2.Event.FromString(data)
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                scalars = {tag: [(s, v) for s, v in points if s < event.step] for tag, points in scalars.items()}
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    scalars.setdefault(value.tag, []).append((int(event.step), float(value.simple_value)))
    return {tag: sorted(points) for tag, points in scalars.items() if points}
