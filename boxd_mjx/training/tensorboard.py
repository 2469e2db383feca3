"""TensorBoard event files of a run, under RUN_DIR/tb/: the scalars `metrics.RunLogger` fans out.

    tensorboard --logdir runs          # every run under runs/ (pip install tensorboard to view)

Each chunk writes the seed mean of every train.csv column the learner reports (`critic/loss`,
`critic/q_mean`, `critic/target_mean`, `actor/loss`, SAC's `alpha/...`, BOXD's `explore/...` and
`boxd/...`), `charts/explore_share`, `charts/episode_return`, `charts/updates`,
`charts/seed_steps_per_s` and `charts/failed_seeds`; each evaluation writes `eval/iqm`,
`eval/iqm_std`, one `eval/return/seed_S` per seed (and `eval/success_iqm` on goal tasks). A resumed
run purges the events after its checkpoint's step (TensorBoard's purge_step), as train.csv drops
those rows. `read_scalars` reads the files back without TensorBoard installed.
"""
from __future__ import annotations

import glob
import os
import struct
from typing import Mapping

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

    def write(self, step: int, scalars: Mapping[str, float]) -> None:
        writer = self._open()
        for tag, value in sorted(scalars.items()):
            writer.add_scalar(tag, float(value), step)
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
