"""The run directory's logs: eval.csv, train.csv, summary.json and the learning-curve PNG.

    RUN_DIR/
      config.json     the full TrainConfig (boxd-train --resume RUN_DIR reruns from it)
      eval.csv        step, seed, return            (one row per seed per evaluation; on goal tasks,
                      the PointMazes, also success: the seed's share of successful episodes)
      train.csv       step, seed, the learner's metrics (losses, Q means, ...; means over the chunk's
                      updates), charts/explore_share (share of post-warm-up steps acted by the explore
                      policy), charts/episode_return (mean of episodes finished in the chunk),
                      charts/updates, failed_step (-1 while finite), charts/seed_steps_per_s
                                                    (one row per seed per chunk)
      summary.json    final and best IQM, per-seed returns (goal tasks: the same of the success
                      rate), failed seeds, timings, versions
      curve.png       IQM +- IQM-std of the evaluation returns against env steps (goal tasks: and
                      of the success rate, in a second panel)
      tb/             TensorBoard event files of the same numbers (boxd_mjx.training.tensorboard)
      wandb/          with --wandb, Weights & Biases' files of the same numbers (boxd_mjx.training.wandb_log)
      checkpoints/    orbax checkpoints (boxd_mjx.training.checkpoint)

Every file is rewritten atomically (temporary file + os.replace) or appended a whole row at a time,
so a run killed at any moment leaves readable files; on resume, rows newer than the checkpoint are
dropped so the logs match the restored state.
"""
from __future__ import annotations

import csv
import io
import json
import math
import os
import tempfile
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from boxd_mjx.training import rundir, scoring
from boxd_mjx.training import tensorboard as tensorboard_lib
from boxd_mjx.training import wandb_log

CONFIG_FILE = "config.json"
EVAL_FILE = "eval.csv"
TRAIN_FILE = "train.csv"
SUMMARY_FILE = "summary.json"
CURVE_FILE = "curve.png"
EVAL_COLUMNS = ("step", "seed", "return")
SUCCESS_COLUMN = "success"  # eval.csv's column of goal tasks only, so other runs' files read as before
# train.csv columns that are no dashboard curve: the seeds' failed steps (-1 while finite; the
# dashboards get charts/failed_seeds, their count) and TD3's actor/updated (1 on the steps the delayed
# actor moved: its chunk mean is the constant 1 / policy_delay).
NOT_DASHBOARD = ("failed_step", "actor/updated")


def write_bytes(path: str, data: bytes) -> None:
    """Writes `data` atomically: to a fresh temporary file beside `path`, then renamed over it.
    A `path` that is a symbolic link is refused, so nothing is written outside the run directory."""
    rundir.refuse_symlink(path)
    handle, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp",
                                   dir=os.path.dirname(path) or ".")
    try:
        os.fchmod(handle, 0o644)  # mkstemp's 0600 would hide the run's files from other users
        with os.fdopen(handle, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: str, data: Any) -> None:
    """Writes JSON atomically."""
    text = json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n"
    write_bytes(path, text.encode())


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def read_csv(path: str) -> list[dict[str, str]]:
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def truncate_csv(path: str, max_step: int) -> None:
    """Drops rows with step > max_step (written after the checkpoint a resume starts from)."""
    if not os.path.exists(path):
        return
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns = reader.fieldnames or []
        rows = [row for row in reader if int(row["step"]) <= max_step]
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=columns)
    writer.writeheader()
    writer.writerows(rows)
    write_bytes(path, text.getvalue().encode())


def _format(value) -> str:
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    return str(value)


class RunLogger:
    """Appends to eval.csv / train.csv, redraws summary.json and curve.png after each eval, and fans
    the same numbers out as scalars to each dashboard the run writes (`sinks`: TensorBoard, W&B)."""

    def __init__(self, run_dir: str, title: str, tensorboard: bool = False, success: bool = False,
                 wandb: Mapping[str, Any] | None = None):
        """`wandb`: the run's settled config, to log to Weights & Biases as well (None: no W&B)."""
        self.run_dir = run_dir
        self.title = title
        self.success = success  # a goal task: eval.csv has a success column
        self.eval_columns = EVAL_COLUMNS + ((SUCCESS_COLUMN,) if success else ())
        os.makedirs(run_dir, exist_ok=True)
        self.sinks = ([tensorboard_lib.TensorBoardLog(run_dir)] if tensorboard else []) + (
            [wandb_log.WandbLog(run_dir, wandb)] if wandb is not None else [])
        # step -> per-seed returns (and success rates), rebuilt from eval.csv so a resumed run redraws
        # the whole curve.
        self.eval_history: dict[int, dict[int, float]] = {}
        self.success_history: dict[int, dict[int, float]] = {}
        for row in read_csv(self.path(EVAL_FILE)):
            self.eval_history.setdefault(int(row["step"]), {})[int(row["seed"])] = float(row["return"])
            if success and row.get(SUCCESS_COLUMN) not in (None, ""):
                self.success_history.setdefault(int(row["step"]), {})[int(row["seed"])] = float(row[SUCCESS_COLUMN])

    def path(self, name: str) -> str:
        return os.path.join(self.run_dir, name)

    def truncate(self, max_step: int) -> None:
        """Forgets everything logged after `max_step` (used when resuming from that step)."""
        for name in (EVAL_FILE, TRAIN_FILE):
            truncate_csv(self.path(name), max_step)
        self.eval_history = {s: r for s, r in self.eval_history.items() if s <= max_step}
        self.success_history = {s: r for s, r in self.success_history.items() if s <= max_step}
        for sink in self.sinks:
            sink.purge_after(max_step)

    def _append(self, name: str, columns: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> None:
        path = rundir.refuse_symlink(self.path(name))
        new = not os.path.exists(path) or os.path.getsize(path) == 0
        if not new:
            with open(path, newline="") as f:
                header = next(csv.reader(f), [])
            if list(header) != list(columns):
                raise ValueError(f"{path} has columns {header}, this run writes {list(columns)}")
        with open(path, "a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(columns)
            for row in rows:
                writer.writerow([_format(row[c]) for c in columns])
            f.flush()

    def log_eval(self, step: int, seeds: Sequence[int], returns: Sequence[float],
                 success: Sequence[float] | None = None) -> dict[str, float]:
        """Records each seed's mean return (and, on a goal task, success rate) at `step`; returns the
        IQM and IQM-std over seeds (and success_iqm, success_iqm_std)."""
        if (success is not None) != self.success:
            raise ValueError(f"this run's eval.csv {'has' if self.success else 'has no'} a success column")
        returns = [float(r) for r in returns]
        rates = [float(r) for r in success] if success is not None else [None] * len(returns)
        self._append(EVAL_FILE, self.eval_columns, (
            {"step": step, "seed": seed, "return": ret, SUCCESS_COLUMN: rate}
            for seed, ret, rate in zip(seeds, returns, rates)
        ))
        self.eval_history[int(step)] = dict(zip(map(int, seeds), returns))
        aggregate = {"iqm": scoring.iqm(returns), "iqm_std": scoring.iqm_std(returns)}
        if success is not None:
            self.success_history[int(step)] = dict(zip(map(int, seeds), rates))
            aggregate.update(success_iqm=scoring.iqm(rates), success_iqm_std=scoring.iqm_std(rates))
        self._fan_out(step, eval_scalars(seeds, returns, aggregate))
        return aggregate

    def log_train(self, step: int, seeds: Sequence[int], per_seed: Mapping[str, np.ndarray],
                  shared: Mapping[str, float]) -> None:
        """One row per seed: `per_seed` maps a column to an array over seeds, `shared` to a number."""
        columns = ["step", "seed", *sorted(per_seed), *sorted(shared)]
        rows = []
        for i, seed in enumerate(seeds):
            row = {"step": step, "seed": seed, **shared}
            row.update({name: _scalar(values[i]) for name, values in per_seed.items()})
            rows.append(row)
        self._append(TRAIN_FILE, columns, rows)
        self._fan_out(step, train_scalars(per_seed, shared))

    def _fan_out(self, step: int, scalars: Mapping[str, float]) -> None:
        """The one place scalars leave for the dashboards."""
        for sink in self.sinks:
            sink.write(step, scalars)

    def curve(self, history: Mapping[int, Mapping[int, float]] | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Steps, IQM and IQM-std of the evaluations so far: of the returns, or of `history`
        (`success_history` for the success rate)."""
        history = self.eval_history if history is None else history
        steps = np.array(sorted(history), dtype=np.int64)
        scores = [list(history[s].values()) for s in steps]
        return (
            steps,
            np.array([scoring.iqm(x) for x in scores]),
            np.array([scoring.iqm_std(x) for x in scores]),
        )

    def plot(self) -> str:
        """Redraws curve.png (IQM +- IQM-std against steps; goal tasks: of the success rate beside
        it) atomically; returns its path."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        panels = [(self.eval_history, "evaluation return")]
        if self.success:
            panels.append((self.success_history, "success rate"))
        fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4), dpi=100, squeeze=False)
        for ax, (history, label) in zip(axes[0], panels):
            steps, mean, spread = self.curve(history)
            ax.plot(steps, mean, marker="o" if len(steps) < 30 else None, label="IQM")
            ax.fill_between(steps, mean - spread, mean + spread, alpha=0.25, label="IQM-std")
            ax.set_xlabel("environment steps")
            ax.set_ylabel(label)
            ax.set_title(self.title)
            ax.grid(alpha=0.3)
            ax.legend(loc="lower right")
        fig.tight_layout()
        path = self.path(CURVE_FILE)
        image = io.BytesIO()
        fig.savefig(image, format="png")
        plt.close(fig)
        write_bytes(path, image.getvalue())
        return path

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        write_json(self.path(SUMMARY_FILE), dict(summary))

    def close(self) -> None:
        for sink in self.sinks:
            sink.close()


def train_scalars(per_seed: Mapping[str, np.ndarray], shared: Mapping[str, float]) -> dict[str, float]:
    """A chunk's dashboard scalars: each train.csv column's mean over the seeds where it is finite (one
    NaN for every seed, e.g. no episode ended, is left out), the shared ones as they are, and
    charts/failed_seeds (the seeds frozen so far) in place of the per-seed failed steps."""
    scalars = {}
    for tag, values in per_seed.items():
        values = np.asarray(values, dtype=np.float64)
        finite = values[np.isfinite(values)]
        if tag not in NOT_DASHBOARD and finite.size:
            scalars[tag] = float(finite.mean())
    if "failed_step" in per_seed:
        scalars["charts/failed_seeds"] = float(np.sum(np.asarray(per_seed["failed_step"]) >= 0))
    scalars.update({tag: float(value) for tag, value in shared.items()})
    return scalars


def eval_scalars(seeds: Sequence[int], returns: Sequence[float], aggregate: Mapping[str, float]) -> dict[str, float]:
    """An evaluation's dashboard scalars: the IQM and IQM-std over seeds, each seed's mean return,
    and on a goal task the IQM of the success rates."""
    scalars = {"eval/iqm": float(aggregate["iqm"]), "eval/iqm_std": float(aggregate["iqm_std"])}
    if "success_iqm" in aggregate:
        scalars["eval/success_iqm"] = float(aggregate["success_iqm"])
    scalars.update({f"eval/return/seed_{int(seed)}": float(ret) for seed, ret in zip(seeds, returns)})
    return scalars


def _scalar(value):
    value = np.asarray(value)
    return value.item() if value.dtype.kind in "iub" else float(value)
