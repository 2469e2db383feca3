"""Paper-style figures from training run directories, with rliable's statistics.

    boxd-plot RUNS_DIR_OR_RUN_DIRS... [--out DIR] [--reference FILE.json|FILE.md] [--reps N] [--seed S]

Every directory holding eval.csv + config.json under the given paths is a run. Runs are grouped by
the config's (task, algo); several directories of one pair have their seeds merged (a seed that
appears in two of them is an error). A pair's curve uses the steps that every one of its seeds has
evaluated; an algorithm's aggregate uses the steps all of its tasks share (noted on the figure when
their lengths differ). Written into --out (default: the first path):

    tasks.png          one panel per task: IQM +- IQM-std over seeds of the eval return against env
                       steps, one colour per algorithm (BOXD variants solid, the others dashed)
    aggregate.png      per algorithm, the IQM of all its (task, seed) scores against env steps, with
                       a 95 % stratified-bootstrap band (the paper's Fig. 3 averages the per-task
                       IQMs instead: plot_summary.json's "mean_task_iqm")
    intervals.png      per algorithm, at the last step all its tasks share: the median, IQM and mean
                       over tasks, each with a 95 % stratified-bootstrap interval
    profiles.png       per algorithm, the fraction of its (task, seed) final scores above each
                       threshold (a performance profile), with a 95 % band
    improvement.png    P(BOXD variant > its base) for every base that ran beside its BOXD variant,
                       with a 95 % interval (written when such a pair is present)
    plot_summary.json  the numbers drawn

The statistics are rliable's (Agarwal et al., 2021, "Deep RL at the edge of the statistical
precipice"): `rliable.metrics` for the IQM, median, mean and probability of improvement,
`rliable.library.score_distributions` for the profiles, and `rliable.library.get_interval_estimates`
for every interval: percentile intervals over `reps` resamples of a stratified bootstrap, which
resamples each task's seeds with replacement independently of the other tasks. Each task goes to
rliable as its own score array (its independent-samples form), so tasks may have different seed
counts. rliable draws from NumPy's global generator: `seed` seeds it for the call, and its previous
state is restored after. Our own code is what rliable has no function for: reading run
directories, aligning their steps, the per-task IQM-std band of Fig. 4
(`boxd_mjx.training.scoring.iqm_std`) and the per-task figure; rliable's plotters draw the rest.
Scores are raw returns, pooled as they are: DeepMind Control's tasks share one 0-1000 scale.

Reference points (--reference) are a JSON object {task: {label: {step: value}}}, e.g.
    {"_source": "paper Fig. 4", "cheetah-run": {"BOXD-TD3": {"1000000": 750.0}}}
Step keys may be strings. The optional top-level "_source" names where the numbers come from (by
default the file's name); markers are labelled "label (source)". A .md file is read from its first
```json fenced block, so the numbers can sit in a document that cites them.
"""
from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import io
import json
import math
import os
import re
import sys
import textwrap
import warnings
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import scipy.stats
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.ticker import FuncFormatter

from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.training import files, metrics
from boxd_mjx.training.scoring import IQM_CUT, iqm, iqm_std

# One colour per algorithm, the same in every figure; a BOXD variant and its base differ.
ALGO_COLOURS = dict(zip(ALL_LEARNERS, (
    "tab:blue", "tab:green", "tab:purple", "tab:orange", "tab:red", "tab:brown", "tab:pink", "tab:gray",
    "tab:olive", "tab:cyan", "#393b79", "#e7ba52")))
SPARE_COLOURS = ("#843c39", "#5254a3", "#8ca252", "#bd9e39", "#ad494a", "#a55194")
CONFIDENCE = 0.95


class PlotError(ValueError):
    """Bad input: no runs, a duplicated seed, an unreadable reference file."""


# --- loading ---------------------------------------------------------------------------------

def find_run_dirs(paths: Sequence[str]) -> list[str]:
    """Every directory with eval.csv and config.json under `paths` (a path may be a run itself)."""
    found = {}
    for path in paths:
        if not os.path.isdir(path):
            raise PlotError(f"{path}: not a directory")
        for root, dirs, names in os.walk(path):
            dirs[:] = sorted(d for d in dirs if d != "checkpoints")
            if "eval.csv" in names and "config.json" in names:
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


def _tasks_and_shared_steps(curves, algo: str, tasks: Sequence[str] | None = None
                            ) -> tuple[list[str], list[int]]:
    """The tasks `algo` ran (of `tasks`, if given), and the steps all of their curves have."""
    tasks = [task for task in sorted(curves) if algo in curves[task] and (tasks is None or task in tasks)]
    if not tasks:
        return [], []
    return tasks, sorted(set.intersection(*(set(curves[t][algo]["steps"]) for t in tasks)))


def _rliable():
    """rliable's library and metrics, imported on first use (they load pandas and arch: about a second)."""
    from rliable import library, metrics

    return library, metrics


@contextlib.contextmanager
def _seeded(seed: int):
    """NumPy's global generator seeded for the block (rliable's bootstrap draws from it), then restored."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimate(scores_by_task: Sequence[np.ndarray], func: Callable[..., np.ndarray], reps: int,
                      seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(point, low, high) of `func(*scores_by_task)`, a 1-D array, with rliable's 95 % percentile
    interval of the stratified bootstrap: every task's array resampled along its first axis (seeds)."""
    library, _ = _rliable()
    arrays = [np.asarray(a, dtype=np.float64) for a in scores_by_task]
    if not arrays or any(a.shape[0] == 0 for a in arrays):
        raise PlotError("an interval estimate needs at least one score per task")
    with _seeded(seed), warnings.catch_warnings():
        # rliable hands arch its (unused) random_state=None, which arch 7 warns about on every call.
        warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
        points, intervals = library.get_interval_estimates(
            {"x": arrays}, func, reps=reps, confidence_interval_size=CONFIDENCE)
    return np.asarray(points["x"], np.float64), np.asarray(intervals["x"][0]), np.asarray(intervals["x"][1])


def pooled_iqm(*scores_by_task: np.ndarray) -> np.ndarray:
    """rliable's aggregate IQM (the 25 % trimmed mean of every (task, seed) score) per column of the
    pooled scores: one value per evaluation step of (seeds, steps) arrays, one of 1-D arrays."""
    pooled = np.concatenate(scores_by_task, axis=0)
    if pooled.ndim == 1:
        return np.array([_rliable()[1].aggregate_iqm(pooled)])
    return scipy.stats.trim_mean(pooled, IQM_CUT, axis=0)  # aggregate_iqm, column by column


def median_iqm_mean(*scores_by_task: np.ndarray) -> np.ndarray:
    """rliable's aggregate median, IQM and mean of final scores. The median and mean are over tasks
    of each task's mean over seeds, so they take a (1, tasks) matrix of those means."""
    _, metrics = _rliable()
    task_means = np.array([[np.mean(s) for s in scores_by_task]])
    return np.array([metrics.aggregate_median(task_means),
                     metrics.aggregate_iqm(np.concatenate(scores_by_task)),
                     metrics.aggregate_mean(task_means)])


def aggregate_curves(runs, curves, reps: int = 2000, seed: int = 0) -> dict[str, dict]:
    """algo -> {"steps", "iqm", "ci_low", "ci_high", "mean_task_iqm", "tasks", "note"}: the IQM of
    every (task, seed) score at each step all the algorithm's tasks share, with its stratified-bootstrap
    interval; and the paper's Fig. 3 number, the mean over tasks of the per-task IQM."""
    algos = sorted({algo for by_algo in curves.values() for algo in by_algo})
    out = {}
    for algo in algos:
        tasks, steps = _tasks_and_shared_steps(curves, algo)
        note = None
        if len({tuple(curves[t][algo]["steps"]) for t in tasks}) > 1:
            note = f"{algo}: tasks have different lengths (last steps " + ", ".join(
                f"{t} {max(curves[t][algo]['steps'], default=None)}" for t in tasks
            ) + "); shared steps only"
        # The paper's Fig. 3 ("averaged IQM"): the mean over tasks of each task's IQM over seeds.
        mean_task_iqm = [float(np.mean([curves[t][algo]["iqm"][curves[t][algo]["steps"].index(s)] for t in tasks]))
                         for s in steps]
        entry = {"steps": steps, "iqm": [], "ci_low": [], "ci_high": [], "mean_task_iqm": mean_task_iqm,
                 "tasks": tasks, "note": note}
        if steps:
            scores = [np.stack([_scores_at(runs[(t, algo)]["returns"], s) for s in steps], axis=1)
                      for t in tasks]  # per task: (seeds, steps)
            point, low, high = interval_estimate(scores, pooled_iqm, reps, seed)
            entry.update(iqm=point.tolist(), ci_low=low.tolist(), ci_high=high.tolist())
        out[algo] = entry
    return out


def final_scores(runs, curves, reps: int = 2000, seed: int = 0) -> dict[str, dict]:
    """algo -> its median, IQM and mean over tasks at the last step all its tasks share, each with
    its stratified-bootstrap interval; and the scores themselves (per task, per seed)."""
    out = {}
    for algo in sorted({a for by_algo in curves.values() for a in by_algo}):
        tasks, steps = _tasks_and_shared_steps(curves, algo)
        if not steps:
            continue  # its tasks share no evaluation step: nothing comparable to pool
        scores = {t: _scores_at(runs[(t, algo)]["returns"], steps[-1]) for t in tasks}
        point, low, high = interval_estimate(list(scores.values()), median_iqm_mean, reps, seed)
        out[algo] = {"step": steps[-1], "tasks": tasks, "reps": reps, "bootstrap_seed": seed,
                     "per_task_iqm": {t: iqm(s) for t, s in scores.items()},
                     "scores": {t: s.tolist() for t, s in scores.items()},
                     **{name: float(point[i]) for i, name in enumerate(FINAL_METRICS)},
                     **{f"{name}_ci": [float(low[i]), float(high[i])] for i, name in enumerate(FINAL_METRICS)},
                     "ci_low": float(low[1]), "ci_high": float(high[1])}
    return out


FINAL_METRICS = ("median", "iqm", "mean")  # median_iqm_mean's order


def performance_profiles(final: Mapping[str, dict], reps: int = 2000, seed: int = 0, points: int = 101
                         ) -> dict[str, Any]:
    """{"tau": thresholds, algo: {"profile", "ci_low", "ci_high"}}: the fraction of an algorithm's
    (task, seed) final scores above each threshold (rliable's score distribution), 0 to the best score."""
    library, _ = _rliable()
    top = max((max(max(s) for s in f["scores"].values()) for f in final.values()), default=1.0)
    tau = np.linspace(0.0, top if top > 0 else 1.0, points)
    out: dict[str, Any] = {"tau": tau.tolist()}
    for algo, f in final.items():
        def profile(*scores_by_task):
            return library.score_distributions(np.concatenate(scores_by_task), tau)
        point, low, high = interval_estimate([np.asarray(s) for s in f["scores"].values()], profile, reps, seed)
        out[algo] = {"profile": point.tolist(), "ci_low": low.tolist(), "ci_high": high.tolist()}
    return out


def boxd_pairs(algos: Sequence[str]) -> list[tuple[str, str]]:
    """(BOXD variant, its base) for every base present with its variant: boxd-td3 over td3, bro-boxd over bro."""
    present = set(algos)
    return [(variant, base) for base in sorted(present) for variant in (f"boxd-{base}", f"{base}-boxd")
            if variant in present]


def probability_of_improvement(runs, curves, reps: int = 2000, seed: int = 0) -> dict[str, dict]:
    """"X > Y" -> P(X > Y) for each (BOXD variant X, base Y): rliable's probability of improvement
    (per task the Mann-Whitney probability that a seed of X beats a seed of Y, averaged over the tasks
    both ran), at the last step all their curves share, with its stratified-bootstrap interval."""
    _, metrics = _rliable()
    out = {}
    for variant, base in boxd_pairs(sorted({a for by_algo in curves.values() for a in by_algo})):
        both = [t for t in sorted(curves) if variant in curves[t] and base in curves[t]]
        _, variant_steps = _tasks_and_shared_steps(curves, variant, both)
        _, base_steps = _tasks_and_shared_steps(curves, base, both)
        steps = sorted(set(variant_steps) & set(base_steps))
        if not steps:
            continue
        x = [_scores_at(runs[(t, variant)]["returns"], steps[-1]) for t in both]
        y = [_scores_at(runs[(t, base)]["returns"], steps[-1]) for t in both]

        def improvement(*arrays, n=len(both)):
            # per task, as rliable's probability_of_improvement does with a (seeds, tasks) matrix
            return np.array([np.mean([metrics.probability_of_improvement(arrays[t][:, None], arrays[n + t][:, None])
                                      for t in range(n)])])
        point, low, high = interval_estimate(x + y, improvement, reps, seed)
        out[f"{variant} > {base}"] = {"x": variant, "y": base, "tasks": both, "step": steps[-1],
                                      "probability": float(point[0]), "ci_low": float(low[0]),
                                      "ci_high": float(high[0])}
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

def is_boxd(algo: str) -> bool:
    return algo.startswith("boxd-") or algo.endswith("-boxd")


def base_of(algo: str) -> str:
    return algo.removeprefix("boxd-").removesuffix("-boxd")


def algo_styles(algos) -> dict[str, dict]:
    """A colour per algorithm (ALGO_COLOURS: the same in every figure), BOXD variants solid and the
    others dashed; ordered so each base sits just before its BOXD variant."""
    spare = iter(SPARE_COLOURS * (len(algos) // len(SPARE_COLOURS) + 1))
    paired = sorted(algos, key=lambda a: (base_of(a), is_boxd(a)))
    return {a: {"color": ALGO_COLOURS.get(a) or next(spare), "linestyle": "-" if is_boxd(a) else "--"}
            for a in paired}


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}" + ("" if n == 1 else "s")


def steps_label(x: float, _pos=None) -> str:
    """Env steps as tick text: 150k, 1M, 2.5M (full numbers collide on a narrow panel)."""
    if abs(x) >= 1e6:
        return f"{x / 1e6:g}M"
    return f"{x / 1e3:g}k" if abs(x) >= 1e3 else f"{x:g}"


def _save(fig: Figure, path: str, **options) -> None:
    """The figure as a PNG at `path`, written whole (a temporary file, then renamed) through `files`."""
    image = io.BytesIO()
    fig.savefig(image, format="png", **options)
    files.write_bytes(path, image.getvalue())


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
    _save(fig, path, dpi=110)


def _plot_utils():
    from rliable import plot_utils  # seaborn and pyplot: imported only to draw

    return plot_utils


def _draw_aggregate(aggregate, styles, path):
    """rliable's sample-efficiency curve: the IQM over (task, seed) with its 95 % band."""
    plot_utils = _plot_utils()
    fig = Figure(figsize=(7, 4.8), layout="constrained")
    ax = fig.subplots()
    task_sets = {tuple(a["tasks"]) for a in aggregate.values()}
    for algo in (name for name in styles if name in aggregate and aggregate[name]["steps"]):
        a = aggregate[algo]
        label = algo if len(task_sets) == 1 else f"{algo} ({_count(len(a['tasks']), 'task')})"
        plot_utils.plot_sample_efficiency_curve(
            a["steps"], {label: np.array(a["iqm"])}, {label: np.array([a["ci_low"], a["ci_high"]])},
            colors={label: styles[algo]["color"]}, ax=ax, marker="." if len(a["steps"]) < 40 else "",
            xlabel="env steps", ylabel="eval return (IQM)", labelsize="medium", ticklabelsize="small")
    notes = [a["note"].replace("); ", ");\n") for a in aggregate.values() if a["note"]]
    if notes:  # bottom right: empty while curves rise
        ax.text(0.99, 0.02, "\n".join(notes), transform=ax.transAxes, ha="right", va="bottom",
                fontsize=6.5, bbox={"facecolor": "white", "alpha": 0.8, "lw": 0})
    over = f"{_count(len(task_sets.pop()), 'task')} x seeds" if len(task_sets) == 1 else "each algorithm's tasks x seeds"
    ax.set_title(f"IQM over {over}, 95 % stratified-bootstrap CI", fontsize="medium")
    ax.xaxis.set_major_formatter(FuncFormatter(steps_label))
    ax.legend(fontsize=8)
    _save(fig, path, dpi=110)


def _draw_intervals(final, styles, path):
    """rliable's interval estimates: median, IQM and mean, each with its 95 % interval."""
    import matplotlib.pyplot as plt

    plot_utils = _plot_utils()
    names = [a for a in styles if a in final]
    points = {a: np.array([final[a][m] for m in FINAL_METRICS]) for a in names}
    intervals = {a: np.array([final[a][f"{m}_ci"] for m in FINAL_METRICS]).T for a in names}
    labels = {a: f"{a} ({_count(len(final[a]['tasks']), 'task')} @ {steps_label(final[a]['step'])})" for a in names}
    fig, _ = plot_utils.plot_interval_estimates(
        {labels[a]: points[a] for a in names}, {labels[a]: intervals[a] for a in names},
        metric_names=["Median", "IQM", "Mean"], algorithms=[labels[a] for a in names],
        colors={labels[a]: styles[a]["color"] for a in names}, xlabel="eval return (final)",
        subfigure_width=3.6, row_height=max(0.45, 1.6 / len(names)), xlabel_y_coordinate=-0.25)
    _save(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _draw_profiles(profiles, final, styles, path):
    """rliable's performance profiles: the fraction of (task, seed) final scores above tau."""
    plot_utils = _plot_utils()
    fig = Figure(figsize=(7, 4.8), layout="constrained")
    ax = fig.subplots()
    names = [a for a in styles if a in final]
    plot_utils.plot_performance_profiles(
        {a: np.array(profiles[a]["profile"]) for a in names}, np.array(profiles["tau"]),
        {a: (np.array(profiles[a]["ci_low"]), np.array(profiles[a]["ci_high"])) for a in names},
        ax=ax, colors={a: styles[a]["color"] for a in names},
        linestyles={a: "solid" if is_boxd(a) else "dashed" for a in names},
        xlabel=r"final eval return $\tau$", ylabel=r"fraction of runs with return $> \tau$",
        labelsize="medium", ticklabelsize="small", legend=True, legendsize="small")
    ax.set_title("performance profiles, 95 % stratified-bootstrap CI", fontsize="medium")
    _save(fig, path, dpi=110)


def _draw_improvement(improvement, styles, path):
    """rliable's probability of improvement, one row per (BOXD variant, base) pair."""
    plot_utils = _plot_utils()
    fig = Figure(figsize=(6, 1.6 + 0.6 * len(improvement)), layout="constrained")
    ax = fig.subplots()
    pairs = {f"{p['x']},{p['y']}": p for p in improvement.values()}
    plot_utils.plot_probability_of_improvement(
        {k: p["probability"] for k, p in pairs.items()}, {k: (p["ci_low"], p["ci_high"]) for k, p in pairs.items()},
        ax=ax, colors=[styles[p["x"]]["color"] for p in pairs.values()],
        xlabel="P(X > Y) at the last shared step, 95 % stratified-bootstrap CI",
        left_ylabel="X", right_ylabel="Y", labelsize="medium", ticklabelsize="small")
    ax.set_xlim(0, 1)
    ax.axvline(0.5, color="black", lw=0.8, ls=":")
    _save(fig, path, dpi=110, bbox_inches="tight")  # rliable puts the X and Y labels above the axes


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
    """Loads the runs under `paths`, writes the figures and plot_summary.json into `out`."""
    if reps < 1:
        raise PlotError(f"--reps {reps}: the bootstrap needs at least 1 resample (default 2000)")
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    out = str(out if out is not None else paths[0])
    runs = load_runs(paths)
    ref_points, source = load_reference(reference) if reference else ({}, None)
    curves = task_curves(runs)
    aggregate = aggregate_curves(runs, curves, reps, seed)
    final = final_scores(runs, curves, reps, seed)
    profiles = performance_profiles(final, reps, seed) if final else {}
    improvement = probability_of_improvement(runs, curves, reps, seed)
    styles = algo_styles(sorted({algo for _, algo in runs}))
    files.make_dir(out, link_ok=True)
    names = ["tasks.png", "aggregate.png"] + (["intervals.png", "profiles.png"] if final else [])
    figures = {n: os.path.join(out, n) for n in names + (["improvement.png"] if improvement else [])}
    _draw_tasks(curves, styles, ref_points, source, figures["tasks.png"])
    _draw_aggregate(aggregate, styles, figures["aggregate.png"])
    if final:
        _draw_intervals(final, styles, figures["intervals.png"])
        _draw_profiles(profiles, final, styles, figures["profiles.png"])
    if improvement:
        _draw_improvement(improvement, styles, figures["improvement.png"])
    summary = {
        "runs": {f"{t}/{a}": {"dirs": e["dirs"], "seeds": sorted(e["returns"])}
                 for (t, a), e in sorted(runs.items())},
        "tasks": curves, "aggregate": aggregate, "final": final, "profiles": profiles,
        "improvement": improvement,
        "bootstrap": {"library": f"rliable {importlib.metadata.version('rliable')}",
                      "function": "rliable.library.get_interval_estimates",
                      "method": "percentile, stratified over tasks", "confidence": CONFIDENCE,
                      "reps": reps, "seed": seed},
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
