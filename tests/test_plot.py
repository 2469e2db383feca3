"""boxd_mjx.tools.plot on fabricated run directories whose IQMs are known by hand (no JAX compile)."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest
import scipy.stats

from boxd_mjx.tools import plot

TASKS = ("cartpole-balance", "cheetah-run")
ALGOS = ("td3", "boxd-td3")
SEEDS = range(8)


def offset(task, algo):
    return 100.0 * TASKS.index(task) + 10.0 * (ALGOS.index(algo) if algo in ALGOS else 5)


def returns_at(task, algo, step, seed):
    """Seed i scores i + 1 plus a per-(task, algo, step) offset: IQM = offset + 4.5 by hand
    (1..8 sorted, the middle 50 % is 3, 4, 5, 6)."""
    return offset(task, algo) + step / 1000.0 + (seed + 1)


def hand_iqm(task, algo, step):
    return offset(task, algo) + step / 1000.0 + (3 + 4 + 5 + 6) / 4


def steps_of(task, algo):
    # boxd-td3 on cheetah-run stopped early: the aggregate and final bar use the shared steps.
    return (1000, 2000) if (task, algo) == ("cheetah-run", "boxd-td3") else (1000, 2000, 3000)


def write_run(run_dir, task, algo, seeds, steps, value=returns_at):
    os.makedirs(run_dir)
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"task": task, "algo": algo, "seeds": len(seeds)}, f)
    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump({"algo": algo}, f)
    with open(os.path.join(run_dir, "eval.csv"), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["step", "seed", "return"])
        for step in steps:
            for seed in seeds:
                writer.writerow([step, seed, value(task, algo, step, seed)])


@pytest.fixture
def runs_dir(tmp_path):
    root = tmp_path / "runs"
    for task in TASKS:
        for algo in ALGOS:
            if (task, algo) == ("cartpole-balance", "td3"):  # one pair split over two dirs
                write_run(root / f"{task}_{algo}_a", task, algo, range(4), steps_of(task, algo))
                write_run(root / "nested" / f"{task}_{algo}_b", task, algo, range(4, 8),
                          steps_of(task, algo))
            else:
                write_run(root / f"{task}_{algo}", task, algo, SEEDS, steps_of(task, algo))
    return root


def test_task_curves_match_hand_iqm(runs_dir):
    runs = plot.load_runs([str(runs_dir)])
    assert sorted(runs) == sorted((t, a) for t in TASKS for a in ALGOS)
    assert len(runs[("cartpole-balance", "td3")]["dirs"]) == 2
    curves = plot.task_curves(runs)
    for task in TASKS:
        for algo in ALGOS:
            c = curves[task][algo]
            assert c["seeds"] == list(SEEDS)
            assert c["steps"] == list(steps_of(task, algo))
            assert c["iqm"] == pytest.approx([hand_iqm(task, algo, s) for s in c["steps"]])
            assert c["iqm_std"] == pytest.approx([np.sqrt(1.25)] * len(c["steps"]))  # std(3..6)


def pooled_hand_iqm(algo, step):
    """Both tasks' seeds pooled (16 scores): the middle 8 are cartpole's seeds 5-8 and cheetah's 1-4."""
    return 10.0 * ALGOS.index(algo) + step / 1000.0 + (5 + 6 + 7 + 8 + 101 + 102 + 103 + 104) / 8


def test_aggregate_is_rliables_iqm_over_tasks_and_seeds(runs_dir):
    runs = plot.load_runs([str(runs_dir)])
    agg = plot.aggregate_curves(runs, plot.task_curves(runs), reps=200)
    for algo in ALGOS:
        steps = [1000, 2000] if algo == "boxd-td3" else [1000, 2000, 3000]
        a = agg[algo]
        assert a["steps"] == steps and a["tasks"] == list(TASKS)
        assert a["iqm"] == pytest.approx([pooled_hand_iqm(algo, s) for s in steps])
        assert a["mean_task_iqm"] == pytest.approx([np.mean([hand_iqm(t, algo, s) for t in TASKS]) for s in steps])
        assert all(lo < point < hi for lo, point, hi in zip(a["ci_low"], a["iqm"], a["ci_high"]))  # the band
    assert agg["td3"]["note"] is None
    assert "different lengths" in agg["boxd-td3"]["note"]


def test_point_estimates_are_rliables_on_the_seeds_by_tasks_matrix():
    from rliable import metrics

    rng = np.random.default_rng(3)
    matrix = rng.normal(size=(6, 4)) * [1, 10, 100, 5]  # (seeds, tasks)
    columns = list(matrix.T)
    assert plot.pooled_iqm(*columns)[0] == pytest.approx(metrics.aggregate_iqm(matrix))
    assert plot.median_iqm_mean(*columns) == pytest.approx(
        [metrics.aggregate_median(matrix), metrics.aggregate_iqm(matrix), metrics.aggregate_mean(matrix)])
    steps = np.stack([matrix, 2 * matrix + 1], axis=-1)  # (seeds, tasks, steps): column by column
    assert plot.pooled_iqm(*(steps[:, t] for t in range(4))) == pytest.approx(
        [metrics.aggregate_iqm(steps[..., j]) for j in range(2)])


def test_median_iqm_mean_by_hand():
    # Task means 2, 25 and 100: median 25, mean 42.33; the IQM of the 9 pooled scores drops 2 at each end.
    got = plot.median_iqm_mean(np.array([1.0, 2, 3]), np.array([10.0, 20, 30, 40]), np.array([100.0, 100]))
    assert got == pytest.approx([25.0, (3 + 10 + 20 + 30 + 40) / 5, (2 + 25 + 100) / 3])


def test_intervals_agree_with_rliables_matrix_form():
    """Our per-task arrays (rliable's independent-samples form) and rliable's (seeds, tasks) matrix
    are the same stratified bootstrap: their intervals agree to the resampling noise."""
    from rliable import library, metrics

    rng = np.random.default_rng(0)
    matrix = rng.normal(size=(10, 3)) * [1.0, 2.0, 4.0] + [0.0, 5.0, 10.0]
    point, low, high = plot.interval_estimate(list(matrix.T), plot.pooled_iqm, reps=4000, seed=1)
    np.random.seed(2)
    ref_point, ref = library.get_interval_estimates({"x": matrix}, lambda m: np.array([metrics.aggregate_iqm(m)]),
                                                    reps=4000)
    assert point == pytest.approx(ref_point["x"])
    width = ref["x"][1, 0] - ref["x"][0, 0]
    assert low[0] == pytest.approx(ref["x"][0, 0], abs=0.1 * width)
    assert high[0] == pytest.approx(ref["x"][1, 0], abs=0.1 * width)


def test_bootstrap_ci():
    scores = [np.arange(1.0, 9.0), np.arange(1.0, 9.0) * 3]
    point, low, high = (x[0] for x in plot.interval_estimate(scores, plot.pooled_iqm, reps=2000, seed=0))
    pooled = np.sort(np.concatenate(scores))
    assert point == pytest.approx(pooled[4:12].mean())  # 16 scores: drop 4 each end
    assert low < point < high
    # Same seed, same resample: the same call gives the same interval; another seed another one.
    again = plot.interval_estimate(scores, plot.pooled_iqm, reps=2000, seed=0)
    assert (again[1][0], again[2][0]) == (low, high)
    other = plot.interval_estimate(scores, plot.pooled_iqm, reps=2000, seed=1)
    assert (other[1][0], other[2][0]) != (low, high)
    # Every seed scoring the same: no spread, the interval collapses onto the point.
    flat = plot.interval_estimate([[5.0] * 8, [5.0] * 6], plot.pooled_iqm, reps=500, seed=1)
    assert [x[0] for x in flat] == [5.0, 5.0, 5.0]
    # Every score ten times larger (same ordering, the same resamples): ten times wider.
    _, wlow, whigh = plot.interval_estimate([10 * s for s in scores], plot.pooled_iqm, reps=2000, seed=0)
    assert whigh[0] - wlow[0] == pytest.approx(10 * (high - low))


def test_bootstrap_leaves_numpys_global_generator_as_it_was():
    np.random.seed(123)
    expected = np.random.random()
    np.random.seed(123)
    plot.interval_estimate([np.arange(5.0), np.arange(3.0)], plot.pooled_iqm, reps=50, seed=9)
    assert np.random.random() == expected


def test_bootstrap_resamples_within_tasks():
    # Task a scores 0, task b scores 1, four seeds each: resampling within each task always keeps
    # four of each, so the pooled IQM is always 0.5; a pooled (unstratified) resample would vary.
    got = plot.interval_estimate([[0.0] * 4, [1.0] * 4], plot.pooled_iqm, reps=300, seed=0)
    assert [x[0] for x in got] == [0.5, 0.5, 0.5]


def test_tasks_with_different_seed_counts(tmp_path):
    write_run(tmp_path / "a", "cartpole-balance", "sac", range(3), (1000,))
    write_run(tmp_path / "b", "cheetah-run", "sac", range(6), (1000,))
    runs = plot.load_runs([str(tmp_path)])
    final = plot.final_scores(runs, plot.task_curves(runs), reps=100)["sac"]
    pooled = [returns_at("cartpole-balance", "sac", 1000, s) for s in range(3)] + [
        returns_at("cheetah-run", "sac", 1000, s) for s in range(6)]
    assert final["iqm"] == pytest.approx(scipy.stats.trim_mean(pooled, 0.25))
    assert final["iqm_ci"][0] <= final["iqm"] <= final["iqm_ci"][1]


def test_probability_of_improvement_by_hand():
    # x = [3, 4], y = [1, 2, 5]: x beats y in 4 of the 6 pairs.
    runs = {("t", "boxd-td3"): {"returns": {0: {10: 3.0}, 1: {10: 4.0}}},
            ("t", "td3"): {"returns": {0: {10: 1.0}, 1: {10: 2.0}, 2: {10: 5.0}}}}
    got = plot.probability_of_improvement(runs, plot.task_curves(runs), reps=200)["boxd-td3 > td3"]
    assert got["probability"] == pytest.approx(4 / 6) and got["step"] == 10 and got["tasks"] == ["t"]
    assert 0.0 <= got["ci_low"] <= got["probability"] <= got["ci_high"] <= 1.0
    # Two tasks, X better on one and worse on the other: the average over tasks is 1/2.
    runs = {(t, algo): {"returns": {s: {10: float(v + s)} for s in range(3)}}
            for t, values in (("a", (10, 0)), ("b", (0, 10))) for algo, v in zip(("sac", "boxd-sac"), values)}
    assert plot.probability_of_improvement(runs, plot.task_curves(runs), reps=50)["boxd-sac > sac"][
        "probability"] == pytest.approx(0.5)


def test_probability_of_improvement_is_rliables_on_a_matrix():
    from rliable import metrics

    rng = np.random.default_rng(5)
    x, y = rng.normal(size=(5, 3)) + 0.5, rng.normal(size=(7, 3))
    runs = {(f"t{t}", algo): {"returns": {s: {1: float(m[s, t])} for s in range(m.shape[0])}}
            for t in range(3) for algo, m in (("bro-boxd", x), ("bro", y))}
    got = plot.probability_of_improvement(runs, plot.task_curves(runs), reps=50)
    assert list(got) == ["bro-boxd > bro"]
    assert got["bro-boxd > bro"]["probability"] == pytest.approx(metrics.probability_of_improvement(x, y))


def test_boxd_pairs_and_distinct_colours():
    assert plot.boxd_pairs(["bro", "bro-boxd", "td3", "boxd-td3", "sac", "oac"]) == [
        ("bro-boxd", "bro"), ("boxd-td3", "td3")]
    from boxd_mjx.agents.names import ALL_LEARNERS

    styles = plot.algo_styles(list(ALL_LEARNERS))
    assert len({s["color"] for s in styles.values()}) == len(ALL_LEARNERS)  # td3 and boxd-td3 differ too
    assert styles["boxd-td3"]["linestyle"] == styles["bro-boxd"]["linestyle"] == "-"
    assert styles["td3"]["linestyle"] == "--"
    assert list(styles).index("td3") + 1 == list(styles).index("boxd-td3")  # a base beside its variant


def test_performance_profile_by_hand():
    final = {"x": {"scores": {"a": [0.0, 10.0], "b": [20.0, 30.0]}}}
    profiles = plot.performance_profiles(final, reps=100, points=7)  # tau 0, 5, ..., 30
    assert profiles["tau"] == pytest.approx([0, 5, 10, 15, 20, 25, 30])
    assert profiles["x"]["profile"] == pytest.approx([3 / 4, 3 / 4, 2 / 4, 2 / 4, 1 / 4, 1 / 4, 0])
    assert all(lo <= p <= hi for lo, p, hi in zip(profiles["x"]["ci_low"], profiles["x"]["profile"],
                                                  profiles["x"]["ci_high"]))


def test_plot_writes_figures_and_summary(runs_dir, tmp_path):
    ref = tmp_path / "ref.md"
    ref.write_text('Numbers read off the paper.\n\n```json\n{"_source": "paper Fig. 4",\n'
                   ' "cheetah-run": {"BOXD-TD3": {"2000": 250.0, "3000": 260}}}\n```\n')
    summary = plot.plot([str(runs_dir)], reference=str(ref), reps=200)
    for name in ("tasks.png", "aggregate.png", "intervals.png", "profiles.png", "improvement.png",
                 "plot_summary.json"):
        path = runs_dir / name
        assert path.is_file() and path.stat().st_size > 0, name
    on_disk = json.loads((runs_dir / "plot_summary.json").read_text())
    assert on_disk == summary
    assert summary["reference"]["source"] == "paper Fig. 4"
    points = summary["reference"]["points"]["cheetah-run"]["BOXD-TD3"]
    assert points == {"2000": 250.0, "3000": 260.0}
    final = summary["final"]
    assert final["td3"]["step"] == 3000 and final["boxd-td3"]["step"] == 2000
    for algo, f in final.items():
        hand = {t: hand_iqm(t, algo, f["step"]) for t in TASKS}
        assert f["per_task_iqm"] == pytest.approx(hand)
        assert f["iqm"] == pytest.approx(pooled_hand_iqm(algo, f["step"]))
        for metric in ("median", "iqm", "mean"):
            assert f[f"{metric}_ci"][0] <= f[metric] <= f[f"{metric}_ci"][1]
    assert summary["tasks"]["cheetah-run"]["td3"]["iqm"][-1] == pytest.approx(
        hand_iqm("cheetah-run", "td3", 3000))
    # boxd-td3's seeds each score 10 more than td3's on both tasks: it beats td3 in every pair.
    improvement = summary["improvement"]["boxd-td3 > td3"]
    assert improvement["probability"] == 1.0 and improvement["step"] == 2000
    assert summary["bootstrap"]["library"].startswith("rliable ") and summary["bootstrap"]["reps"] == 200
    assert set(summary["profiles"]) == {"tau", "td3", "boxd-td3"}


class RecordingFigure(plot.Figure):
    """A Figure that keeps itself for the test instead of only saving."""
    made = []

    def savefig(self, *args, **kwargs):
        RecordingFigure.made.append(self)


def test_figures_colour_each_algorithm_and_band_the_aggregate(tmp_path, monkeypatch):
    write_run(tmp_path / "a", "cartpole-balance", "td3", SEEDS, (1000, 2000))
    write_run(tmp_path / "b", "cartpole-balance", "boxd-td3", SEEDS, (1000, 2000))
    RecordingFigure.made = []
    monkeypatch.setattr(plot, "Figure", RecordingFigure)
    plot.plot([str(tmp_path)], reps=100)
    tasks, aggregate = RecordingFigure.made[:2]
    colours = {line.get_label(): line.get_color() for line in tasks.axes[0].get_lines()}
    assert colours["td3"] != colours["boxd-td3"]
    ax = aggregate.axes[0]
    assert "1 task x seeds" in ax.get_title() and "tasks" not in ax.get_title()
    assert [t.get_text() for t in ax.get_legend().get_texts()] == ["td3", "boxd-td3"]
    from matplotlib.collections import PolyCollection

    assert sum(isinstance(c, PolyCollection) for c in ax.collections) == 2  # each algorithm's band


def test_single_run_dir_and_json_reference(tmp_path):
    run = tmp_path / "one"
    write_run(run, "cartpole-balance", "sac", SEEDS, (1000, 2000))
    ref = tmp_path / "ref.json"
    ref.write_text(json.dumps({"cartpole-balance": {"SAC (paper Table 1)": {"2000": 9.0}}}))
    out = tmp_path / "figs"
    assert plot.main([str(run), "--out", str(out), "--reference", str(ref), "--reps", "100"]) == 0
    summary = json.loads((out / "plot_summary.json").read_text())
    hand = hand_iqm("cartpole-balance", "sac", 2000)
    assert summary["final"]["sac"]["iqm"] == pytest.approx(hand)
    assert summary["reference"]["source"] == "ref.json"
    assert (out / "tasks.png").stat().st_size > 0


def test_duplicate_seed_is_an_error(tmp_path):
    write_run(tmp_path / "a", "cheetah-run", "sac", range(4), (1000,))
    write_run(tmp_path / "b", "cheetah-run", "sac", range(3, 6), (1000,))
    with pytest.raises(plot.PlotError, match="seed 3 appears in both"):
        plot.load_runs([str(tmp_path)])
    # The same directory reached twice is not a duplicate.
    assert len(plot.load_runs([str(tmp_path / "a"), str(tmp_path / "a")])) == 1


def test_no_runs_is_an_error(tmp_path, capsys):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    with pytest.raises(plot.PlotError, match="no evaluated runs"):
        plot.load_runs([str(tmp_path / "empty")])
    assert plot.main([str(tmp_path / "empty")]) == 2
    assert "no evaluated runs" in capsys.readouterr().err
    assert plot.main([str(tmp_path / "missing")]) == 2


def test_step_ticks_read_as_k_and_m():
    assert [plot.steps_label(x) for x in (0, 500, 10_000, 150_000, 1_000_000, 2_500_000)] == [
        "0", "500", "10k", "150k", "1M", "2.5M"]
