"""Paper-style figures from training run directories.

    boxd-plot RUNS_DIR_OR_RUN_DIRS... [--out DIR] [--reference FILE.json|FILE.md]

Every directory holding eval.csv + config.json under the given paths is a run. Runs are grouped by
the config's (task, algo); several directories of one pair have their seeds merged (a seed that
appears in two of them is an error). A pair's curve uses the steps that every one of its seeds has
evaluated. Written into --out (default: the first path):

    tasks.png          one panel per task: IQM +- IQM-std of the eval return against env steps, one
                       line per algorithm (BOXD variant solid, its base dashed, same colour)
    aggregate.png      per algorithm, the IQM over tasks of the per-task IQM, at the steps all
                       of the algorithm's tasks share (noted on the figure when their lengths
                       differ)
    final_bars.png     per algorithm, the IQM of the pooled (task, seed) scores at the last step all
                       its tasks share, with a 95 % stratified-bootstrap confidence interval
    plot_summary.json  the numbers drawn

IQM and IQM-std are `boxd_mjx.training.scoring.iqm` / `iqm_std`. The interval is rliable's
(`get_interval_estimates`, percentile stratified bootstrap): each task is a stratum whose seeds are
resampled with replacement independently of the other tasks, the IQM is recomputed over the pooled
resample, and the 2.5 / 97.5 percentiles over `reps` resamples bound it; the point is the IQM of
the original pooled scores. rliable is used if importable (and every task has as many seeds); it
was NOT installed where this was written, so normally our own implementation of that procedure
runs (numpy Generator seeded by `seed`) and the rliable branch is untested.

Reference points (--reference) are a JSON object {task: {label: {step: value}}}, e.g.
    {"_source": "paper Fig. 4", "cheetah-run": {"BOXD-TD3": {"1000000": 750.0}}}
Step keys may be strings. The optional top-level "_source" names where the numbers come from (by
default the file's name); markers are labelled "label (source)". A .md file is read from its first
```json fenced block, so the numbers can sit in a document that cites them.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
import sys
import textwrap
from typing import Any, Mapping, Sequence

import numpy as np
import scipy.stats
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

from boxd_mjx.training import files, metrics
from boxd_mjx.training.scoring import IQM_CUT, iqm, iqm_std

try:  # rliable's own stratified bootstrap, when installed
    from rliable import library as rly
except ImportError:  # pragma: no cover - depends on the environment
    rly = None

# Fixed hue per base algorithm so every figure colours an algorithm family the same way.
FAMILY_COLOURS = {"td3": "tab:blue", "sac": "tab:red", "redq": "tab:green"}
SPARE_COLOURS = ("tab:purple", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan")


class PlotError(ValueError):
    """Bad input: no runs, a duplicated seed, an unreadable reference file."""


# --- loading ---------------------------------------------------------------------------------

def find_run_dirs(paths: Sequence[str]) -> list[str]:
    """Every directory with eval.csv and config.json under `paths` (a path may be a run itself)."""
    found = {}
    for path in paths:
        if not os.path.isdir(path):
            raise PlotError(f"{path}: not a directory")
        for root, dirs, files in os.walk(path):
            dirs[:] = sorted(d for d in dirs if d != "checkpoints")
            if "eval.csv" in files and "config.json" in files:
                found.setdefault(os.path.realpath(root), root)  # a dir reached twice counts once
    return sorted(found.values())


def _read_eval(path: str) -> dict[int, dict[int, float]]:
    """seed -> step -> return (a repeated (step, seed) row keeps the last value)."""
    out: dict[int, dict[int, float]] = {}
    for row in files.read_csv(path, ("step", "seed", "return"), metrics.CSV_REMEDY)[1]:
        out.setdefault(int(row["seed"]), {})[int(row["step"])] = row["return"]
    return out


def load_runs(paths: Sequence[str]) -> dict[tuple[str, str], dict[str, Any]]:
    """(task, algo) -> {"dirs": [...], "returns": {seed: {step: return}}}, seeds merged."""
    runs: dict[tuple[str, str], dict[str, Any]] = {}
    owner: dict[tuple, str] = {}  # (task, algo, seed) -> the dir it came from
    for run_dir in find_run_dirs(paths):
        config = files.read_json(os.path.join(run_dir, "config.json"), "restore it, or leave this run out")
        if not isinstance(config.get("task"), str) or not isinstance(config.get("algo"), str):
            raise PlotError(f"{run_dir}/config.json has no 'task' or 'algo'")
        pair = (str(config["task"]), str(config["algo"]))
        entry = runs.setdefault(pair, {"dirs": [], "returns": {}})
        entry["dirs"].append(run_dir)
        for seed, by_step in _read_eval(os.path.join(run_dir, "eval.csv")).items():
            if (*pair, seed) in owner:
                raise PlotError(f"task {pair[0]!r}, algo {pair[1]!r}: seed {seed} appears in both "
                                f"{owner[(*pair, seed)]} and {run_dir}")
            owner[(*pair, seed)] = run_dir
            entry["returns"][seed] = by_step
    runs = {pair: entry for pair, entry in runs.items() if entry["returns"]}
    if not runs:
        raise PlotError("no evaluated runs (directories with eval.csv rows and config.json) under "
                        + ", ".join(map(str, paths)))
    return runs


# --- statistics ------------------------------------------------------------------------------

def _scores_at(returns: Mapping[int, Mapping[int, float]], step: int) -> np.ndarray:
    return np.array([returns[seed][step] for seed in sorted(returns)])


def task_curves(runs: Mapping[tuple[str, str], Mapping[str, Any]]) -> dict[str, dict[str, dict]]:
    """task -> algo -> {"steps", "iqm", "iqm_std", "seeds"} at the steps every seed has."""
    curves: dict[str, dict[str, dict]] = {}
    for (task, algo), entry in sorted(runs.items()):
        returns = entry["returns"]
        steps = sorted(set.intersection(*(set(r) for r in returns.values())))
        scores = [_scores_at(returns, step) for step in steps]
        curves.setdefault(task, {})[algo] = {
            "steps": steps, "iqm": [iqm(s) for s in scores],
            "iqm_std": [iqm_std(s) for s in scores], "seeds": sorted(returns)}
    return curves


def _tasks_and_shared_steps(curves, algo: str) -> tuple[list[str], list[int]]:
    """The tasks `algo` ran, and the steps all of their curves have."""
    tasks = [task for task in sorted(curves) if algo in curves[task]]
    return tasks, sorted(set.intersection(*(set(curves[t][algo]["steps"]) for t in tasks)))


def aggregate_curves(curves: Mapping[str, Mapping[str, dict]]) -> dict[str, dict]:
    """algo -> {"steps", "iqm", "tasks", "note"}: IQM over tasks of the per-task IQM."""
    algos = sorted({algo for by_algo in curves.values() for algo in by_algo})
    out = {}
    for algo in algos:
        tasks, steps = _tasks_and_shared_steps(curves, algo)
        values = [iqm([curves[t][algo]["iqm"][curves[t][algo]["steps"].index(s)] for t in tasks])
                  for s in steps]
        note = None
        if len({tuple(curves[t][algo]["steps"]) for t in tasks}) > 1:
            note = f"{algo}: tasks have different lengths (last steps " + ", ".join(
                f"{t} {max(curves[t][algo]['steps'], default=None)}" for t in tasks
            ) + "); shared steps only"
        out[algo] = {"steps": steps, "iqm": values, "tasks": tasks, "note": note}
    return out


def stratified_bootstrap_iqm(scores_by_task, reps: int = 2000, seed: int = 0,
                             ) -> tuple[float, float, float]:
    """(point, low, high): IQM of the pooled scores and its 95 % stratified-bootstrap interval.

    `scores_by_task` maps each task (stratum) to its per-seed scores (or is a sequence of them).
    """
    groups = scores_by_task.values() if isinstance(scores_by_task, Mapping) else scores_by_task
    arrays = [np.asarray(g, dtype=np.float64).ravel() for g in groups]
    if not arrays or any(a.size == 0 for a in arrays):
        raise PlotError("stratified_bootstrap_iqm needs at least one score per task")
    if rly is not None and len({a.size for a in arrays}) == 1:  # pragma: no cover - not installed
        matrix = np.stack(arrays, axis=1)  # rliable's layout: (runs, tasks)
        points, intervals = rly.get_interval_estimates(
            {"x": matrix}, lambda m: np.array([iqm(m)]), reps=reps,
            random_state=np.random.RandomState(seed))
        return float(points["x"][0]), float(intervals["x"][0][0]), float(intervals["x"][1][0])
    rng = np.random.default_rng(seed)
    # Resample each task's seeds independently, then pool the tasks: (reps, total seeds).
    draws = [a[rng.integers(0, a.size, size=(reps, a.size))] for a in arrays]
    pooled = np.concatenate(draws, axis=1)
    # evaluation.iqm per resample, vectorised over rows (its trim_mean, same cut).
    stats = scipy.stats.trim_mean(pooled, IQM_CUT, axis=1)
    low, high = np.percentile(stats, [2.5, 97.5])
    return iqm(np.concatenate(arrays)), float(low), float(high)


def final_scores(runs, curves, reps: int = 2000, seed: int = 0) -> dict[str, dict]:
    """algo -> final IQM (pooled over tasks) with its CI, at the last step all its tasks share."""
    out = {}
    for algo in sorted({a for by_algo in curves.values() for a in by_algo}):
        tasks, steps = _tasks_and_shared_steps(curves, algo)
        if not steps:
            continue  # its tasks share no evaluation step: nothing comparable to pool
        scores = {t: _scores_at(runs[(t, algo)]["returns"], steps[-1]) for t in tasks}
        point, low, high = stratified_bootstrap_iqm(scores, reps, seed)
        out[algo] = {"step": steps[-1], "tasks": tasks, "iqm": point, "ci_low": low,
                     "ci_high": high, "per_task_iqm": {t: iqm(s) for t, s in scores.items()},
                     "reps": reps, "bootstrap_seed": seed}
    return out


def load_reference(path: str) -> tuple[dict, str]:
    """({task: {label: {step: value}}}, source text) from a JSON file or a .md's ```json block."""
    with open(path) as f:
        text = f.read()
    if path.endswith(".md"):
        match = re.search(r"```json\s*\n(.*?)```", text, re.S)
        if match is None:
            raise PlotError(f"{path}: no ```json fenced block with reference points")
        text = match.group(1)
    try:
        data = json.loads(text)
        if not isinstance(data, dict):
            raise TypeError(f"top level is a {type(data).__name__}")
        source = str(data.pop("_source", os.path.basename(path)))
        points = {task: {label: {int(float(s)): float(v) for s, v in by_step.items()}
                         for label, by_step in labels.items()} for task, labels in data.items()}
    except (ValueError, AttributeError, TypeError) as error:
        raise PlotError(f"{path}: expected {{task: {{label: {{step: value}}}}}}: {error}"
                        ) from error
    return points, source


# --- figures ---------------------------------------------------------------------------------

def algo_styles(algos) -> dict[str, dict]:
    """Colour by base algorithm (boxd-td3 and td3 share one), base dashed, BOXD solid; ordered
    so each base sits just before its BOXD variant."""
    families = sorted({a.removeprefix("boxd-") for a in algos})
    spare = iter(SPARE_COLOURS * (len(families) // len(SPARE_COLOURS) + 1))
    colour = {f: FAMILY_COLOURS.get(f) or next(spare) for f in families}
    paired = sorted(algos, key=lambda a: (a.removeprefix("boxd-"), a.startswith("boxd-")))
    return {a: {"color": colour[a.removeprefix("boxd-")],
                "linestyle": "-" if a.startswith("boxd-") else "--"} for a in paired}


def steps_label(x: float, _pos=None) -> str:
    """Env steps as tick text: 150k, 1M, 2.5M (full numbers collide on a narrow panel)."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def _draw_tasks(curves, styles, reference, source, path):
    """One panel per task. References are drawn only up to the panel's last evaluated step (plus the
    next reference step), so a short run is compared at the steps it reached; the panel lists them
    beside it and the figure names their source once, at the bottom."""
    tasks = sorted(curves)
    cols = min(4, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    width = 6.2 if reference else 4.2
    fig = Figure(figsize=(width * cols, 3.6 * rows + (1.0 if reference else 0.6)), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, task in zip(axes, tasks):
        last = max(max(c["steps"]) for c in curves[task].values() if c["steps"])
        for algo in (a for a in styles if a in curves[task]):
            c = curves[task][algo]
            x, y, s = np.array(c["steps"]), np.array(c["iqm"]), np.array(c["iqm_std"])
            ax.plot(x, y, label=algo, **styles[algo])
            ax.fill_between(x, y - s, y + s, color=styles[algo]["color"], alpha=0.15, lw=0)
        marks = []
        for i, (label, by_step) in enumerate(sorted(reference.get(task, {}).items())):
            steps = sorted(by_step)
            later = [x for x in steps if x > last]
            shown = [x for x in steps if x <= last] + later[:1]
            marks += ax.plot(shown, [by_step[x] for x in shown], ls="none", marker="*^sDvo<>"[i % 8], ms=7,
                             color=f"C{(i + 3) % 10}", alpha=0.8, label=label)
        if marks:  # the algorithms are in the figure legend; each panel lists its references
            ax.legend(handles=marks, fontsize=6.5, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
        ax.set(title=task, xlabel="env steps", ylabel="eval return (IQM ± IQM-std)")
        ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
        ax.grid(alpha=0.3)
    for ax in axes[len(tasks):]:
        ax.set_visible(False)
    handles = [Line2D([], [], **styles[a]) for a in styles]
    fig.legend(handles, list(styles), loc="outside upper center", ncols=min(6, len(styles)))
    if reference and source:
        # As the figure's x label, so the constrained layout keeps it clear of the panels' own labels.
        fig.supxlabel("References: " + textwrap.shorten(source, 260), fontsize=6, wrap=True, x=0.01, ha="left")
    fig.savefig(path, dpi=110, format="png")


def _draw_aggregate(aggregate, styles, path):
    fig = Figure(figsize=(6.5, 4.5), layout="constrained")
    ax = fig.subplots()
    for algo in (name for name in styles if name in aggregate):
        a = aggregate[algo]
        ax.plot(a["steps"], a["iqm"], marker=".", label=f"{algo} ({len(a['tasks'])} tasks)",
                **styles[algo])
    notes = [a["note"].replace("); ", ");\n") for a in aggregate.values() if a["note"]]
    if notes:  # bottom right: empty while curves rise
        ax.text(0.99, 0.02, "\n".join(notes), transform=ax.transAxes, ha="right", va="bottom",
                fontsize=6.5, bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
    ax.set(title="IQM over tasks of the per-task IQM", xlabel="env steps", ylabel="eval return")
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110, format="png")


def _draw_final(final, styles, path):
    fig = Figure(figsize=(max(4.0, 1.3 * len(final) + 2), 4.5), layout="constrained")
    ax = fig.subplots()
    names = [a for a in styles if a in final]
    points = np.array([final[a]["iqm"] for a in names])
    errors = np.array([[final[a]["iqm"] - final[a]["ci_low"], final[a]["ci_high"] - final[a]["iqm"]]
                       for a in names]).T
    ax.bar(range(len(names)), points, yerr=errors, capsize=5, edgecolor="black",
           color=[styles[a]["color"] for a in names],
           hatch=[None if a.startswith("boxd-") else "//" for a in names])
    ax.set_xticks(range(len(names)),
                  [f"{a}\n{len(final[a]['tasks'])} task(s)\n@ {final[a]['step']}" for a in names],
                  fontsize=8)
    ax.set(title="final IQM, 95 % stratified-bootstrap CI", ylabel="eval return")
    ax.grid(alpha=0.3, axis="y")
    fig.savefig(path, dpi=110, format="png")


def _clean(x):
    """JSON-safe copy: string keys, non-finite floats as null."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def plot(paths: Sequence[str], out: str | None = None, reference: str | None = None,
         reps: int = 2000, seed: int = 0) -> dict:
    """Loads the runs under `paths`, writes the three PNGs and plot_summary.json into `out`."""
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out = str(out if out is not None else paths[0])
    if reps < 1:
        raise PlotError(f"--reps {reps}: the bootstrap needs at least 1 resample (default 2000)")
    runs = load_runs(paths)
    ref_points, source = load_reference(reference) if reference else ({}, None)
    curves = task_curves(runs)
    aggregate = aggregate_curves(curves)
    final = final_scores(runs, curves, reps, seed)
    styles = algo_styles(sorted({algo for _, algo in runs}))
    files.make_dir(out, link_ok=True)
    figures = {n: os.path.join(out, n) for n in ("tasks.png", "aggregate.png", "final_bars.png")}
    for draw, name, args in ((_draw_tasks, "tasks.png", (curves, styles, ref_points, source)),
                             (_draw_aggregate, "aggregate.png", (aggregate, styles)),
                             (_draw_final, "final_bars.png", (final, styles))):
        image = io.BytesIO()
        draw(*args, image)
        files.write_bytes(figures[name], image.getvalue())
    summary = {
        "runs": {f"{t}/{a}": {"dirs": e["dirs"], "seeds": sorted(e["returns"])}
                 for (t, a), e in sorted(runs.items())},
        "tasks": curves, "aggregate": aggregate, "final": final,
        "bootstrap": "rliable.library.get_interval_estimates" if rly is not None
                     else "own stratified bootstrap (rliable not installed)",
        "reference": {"file": reference, "source": source, "points": ref_points,
                      "unmatched_tasks": sorted(set(ref_points) - set(curves))},
        "figures": sorted(figures.values()),
    }
    summary = _clean(summary)
    files.write_json(os.path.join(out, "plot_summary.json"), summary)
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="boxd-plot",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("paths", nargs="+", help="run directories, or directories holding them")
    parser.add_argument("--out", help="where the figures go (default: the first path)")
    parser.add_argument("--reference", help="reference points, JSON {task: {label: {step: value}}} "
                                            "or a .md with a ```json block")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples (default 2000)")
    parser.add_argument("--seed", type=int, default=0, help="bootstrap generator seed (default 0)")
    args = parser.parse_args(argv)
    try:
        summary = plot(args.paths, args.out, args.reference, args.reps, args.seed)
    except (PlotError, files.RunFileError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for path in summary["figures"]:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
