"""boxd_mjx.tools.plot on fabricated run directories whose IQMs are known by hand (no JAX compile)."""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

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


def test_aggregate_is_iqm_of_task_iqms(runs_dir):
    agg = plot.aggregate_curves(plot.task_curves(plot.load_runs([str(runs_dir)])))
    for algo in ALGOS:
        steps = [1000, 2000] if algo == "boxd-td3" else [1000, 2000, 3000]
        assert agg[algo]["steps"] == steps
        # Two tasks: the IQM trims nothing (n < 4), so it is their mean.
        hand = [np.mean([hand_iqm(t, algo, s) for t in TASKS]) for s in steps]
        assert agg[algo]["iqm"] == pytest.approx(hand)
    assert agg["td3"]["note"] is None
    assert "different lengths" in agg["boxd-td3"]["note"]


def test_aggregate_trims_with_four_tasks():
    curves = {f"t{i}": {"x": {"steps": [10], "iqm": [v], "iqm_std": [0.0]}}
              for i, v in enumerate([0.0, 1.0, 2.0, 100.0])}
    # Four tasks: drop one from each end, mean of 1 and 2.
    assert plot.aggregate_curves(curves)["x"]["iqm"] == pytest.approx([1.5])


def test_bootstrap_ci():
    scores = {"a": np.arange(1.0, 9.0), "b": np.arange(1.0, 9.0) * 3}
    point, low, high = plot.stratified_bootstrap_iqm(scores, reps=2000, seed=0)
    pooled = np.sort(np.concatenate(list(scores.values())))
    assert point == pytest.approx(pooled[4:12].mean())  # 16 scores: drop 4 each end
    assert low < point < high
    # Same seed, same resample: the same call gives the same interval.
    assert plot.stratified_bootstrap_iqm(scores, reps=2000, seed=0) == (point, low, high)
    # Every seed scoring the same: no spread, the interval collapses onto the point.
    flat = plot.stratified_bootstrap_iqm({"a": [5.0] * 8, "b": [5.0] * 6}, reps=500, seed=1)
    assert flat == (5.0, 5.0, 5.0)
    # Every score ten times larger (same ordering, ten times the spread): ten times wider.
    wide = {t: 10 * s for t, s in scores.items()}
    _, wlow, whigh = plot.stratified_bootstrap_iqm(wide, reps=2000, seed=0)
    assert whigh - wlow == pytest.approx(10 * (high - low))
    assert whigh - wlow > high - low


def test_bootstrap_resamples_within_tasks():
    # Task a scores 0, task b scores 1, four seeds each: resampling within each task always keeps
    # four of each, so the pooled IQM is always 0.5; a pooled (unstratified) resample would vary.
    assert plot.stratified_bootstrap_iqm([[0.0] * 4, [1.0] * 4], reps=300) == (0.5, 0.5, 0.5)


def test_plot_writes_figures_and_summary(runs_dir, tmp_path):
    ref = tmp_path / "ref.md"
    ref.write_text('Numbers read off the paper.\n\n```json\n{"_source": "paper Fig. 4",\n'
                   ' "cheetah-run": {"BOXD-TD3": {"2000": 250.0, "3000": 260}}}\n```\n')
    summary = plot.plot([str(runs_dir)], reference=str(ref), reps=200)
    for name in ("tasks.png", "aggregate.png", "final_bars.png", "plot_summary.json"):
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
        assert f["ci_low"] <= f["iqm"] <= f["ci_high"]
    assert summary["tasks"]["cheetah-run"]["td3"]["iqm"][-1] == pytest.approx(
        hand_iqm("cheetah-run", "td3", 3000))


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


def test_bootstrap_is_the_stratified_percentile_procedure():
    # The same Generator drawn by hand: per task, seeds with replacement; IQM of the pooled draw;
    # 2.5 / 97.5 percentiles over the resamples.
    from boxd_mjx.training.scoring import iqm

    scores = [np.array([1.0, 5.0, 2.0, 9.0, 4.0]), np.array([10.0, 30.0, 20.0])]
    rng = np.random.default_rng(7)
    stats = []
    draws = [s[rng.integers(0, s.size, size=(50, s.size))] for s in scores]
    for r in range(50):
        stats.append(iqm(np.concatenate([d[r] for d in draws])))
    low, high = np.percentile(stats, [2.5, 97.5])
    point = iqm(np.concatenate(scores))
    got = plot.stratified_bootstrap_iqm(scores, reps=50, seed=7)
    assert got == pytest.approx((point, low, high))


def test_step_ticks_read_as_k_and_m():
    assert [plot.steps_label(x) for x in (0, 500, 10_000, 150_000, 1_000_000, 2_500_000)] == [
        "0", "500", "10k", "150k", "1M", "2.5M"]
