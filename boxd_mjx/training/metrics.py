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

Every file is rewritten atomically (temporary file + os.replace) or appended whole rows in one write
(`files`), so a run killed at any moment, or one whose disk fills, leaves readable files; they are
read back through `files`' checked readers. On resume, rows newer than the checkpoint are dropped so
the logs match the restored state.
"""
from __future__ import annotations

import csv
import io
import math
import os
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from boxd_mjx.training import files, scoring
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


# A damaged log cannot be repaired for the user: its row holds what the run measured.
CSV_REMEDY = ("restore the file, or delete that line (a resume rewrites every row after its checkpoint), "
              "then run the command again")


def read_csv(path: str) -> list[dict[str, str]]:
    """The rows of a CSV of this run directory as text (no parsing), [] if there is none."""
    columns, rows = files.read_csv(path, (), CSV_REMEDY, parse=str)
    return rows


def read_log(path: str) -> list[dict[str, float]]:
    """The rows of eval.csv or train.csv, every cell a number; RunFileError naming a bad line."""
    return files.read_csv(path, ("step", "seed"), CSV_REMEDY)[1]


def truncate_csv(path: str, max_step: int) -> None:
    """Drops rows with step > max_step (written after the checkpoint a resume starts from)."""
    if not os.path.exists(path):
        return
    columns, rows = files.read_csv(path, ("step",), CSV_REMEDY)
    lines = files.read_text(path, CSV_REMEDY).splitlines(keepends=True)
    kept = [line for line, row in zip(lines[1:], rows) if row["step"] <= max_step]
    files.write_bytes(path, "".join(lines[:1] + kept).encode())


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
        files.make_dir(run_dir, link_ok=True)  # the run directory itself may be a link; what it holds may not
        self.sinks = ([tensorboard_lib.TensorBoardLog(run_dir)] if tensorboard else []) + (
            [wandb_log.WandbLog(run_dir, wandb)] if wandb is not None else [])
        # step -> per-seed returns (and success rates), rebuilt from eval.csv so a resumed run redraws
        # the whole curve.
        self.eval_history: dict[int, dict[int, float]] = {}
        self.success_history: dict[int, dict[int, float]] = {}
        path = self.path(EVAL_FILE)
        columns, rows = files.read_csv(path, self.eval_columns, CSV_REMEDY)
        for row in rows:
            self.eval_history.setdefault(int(row["step"]), {})[int(row["seed"])] = row["return"]
            if success:
                self.success_history.setdefault(int(row["step"]), {})[int(row["seed"])] = row[SUCCESS_COLUMN]
        files.read_csv(self.path(TRAIN_FILE), ("step", "seed"), CSV_REMEDY)  # refused now, not at the resume's end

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
        path = self.path(name)
        new = not os.path.exists(path) or os.path.getsize(path) == 0
        if not new:
            header = files.read_text(path, CSV_REMEDY).split("\n", 1)[0].rstrip("\r").split(",")
            if header != list(columns):
                raise files.RunFileError(f"{path} line 1: columns {header}, but this run writes {list(columns)}; "
                                         "it belongs to another run: move it away, then run the command again")
        text = io.StringIO(newline="")
        writer = csv.writer(text)
        if new:
            writer.writerow(columns)
        for row in rows:
            writer.writerow([_format(row[c]) for c in columns])
        files.append_text(path, text.getvalue())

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
        files.write_bytes(path, image.getvalue())
        return path

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        files.write_json(self.path(SUMMARY_FILE), dict(summary))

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
