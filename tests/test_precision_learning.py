"""The learning-equivalence check for lower matmul precisions (benchmarks/precision_learning.py), on
hand-made run directories: IQM and IQM-std by hand, a gap just inside and just outside the band."""
import json

import pytest

from benchmarks import precision_learning


def _run(path, precision, returns_by_step, task="cheetah-run", algo="boxd-td3"):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"task": task, "algo": algo, "matmul_precision": precision}))
    rows = ["step,seed,return"] + [f"{step},{seed},{r}" for step, returns in returns_by_step.items()
                                   for seed, r in enumerate(returns)]
    (path / "eval.csv").write_text("\n".join(rows) + "\n")


# 8 seeds: the IQM keeps the middle 4 of the sorted returns.
REFERENCE = {10000: [0, 100, 10, 20, 30, 40, 500, 1], 20000: [5, 5, 5, 5, 5, 5, 5, 5]}
# step 10000: middle four 10, 20, 30, 40 -> IQM 25, IQM-std sqrt(125) = 11.18


def test_within_and_outside_the_reference_band(tmp_path, capsys):
    _run(tmp_path / "ref" / "a", "highest", REFERENCE)
    inside = {10000: [r + 11.0 for r in REFERENCE[10000]], 20000: REFERENCE[20000]}
    _run(tmp_path / "in" / "a", "high", inside)
    result = precision_learning.compare(str(tmp_path / "ref"), str(tmp_path / "in"))
    step = result["pairs"][0]["steps"][0]
    assert step["reference_iqm"] == pytest.approx(25.0) and step["reference_iqm_std"] == pytest.approx(125 ** 0.5)
    assert step["gap"] == pytest.approx(11.0) and result["within"]
    # at 20000 the reference has no spread: only an equal IQM is within
    assert result["pairs"][0]["steps"][1]["within"]

    outside = {10000: [r - 11.5 for r in REFERENCE[10000]], 20000: [5.01] * 8}
    _run(tmp_path / "out" / "a", "high", outside)
    assert precision_learning.main([str(tmp_path / "ref"), str(tmp_path / "out")]) == 1
    result = json.load(open(tmp_path / "out" / "precision_learning.json"))
    assert [s["within"] for s in result["pairs"][0]["steps"]] == [False, False]
    assert "NOT within" in capsys.readouterr().out


def test_refuses_runs_that_cannot_be_compared(tmp_path, capsys):
    _run(tmp_path / "ref" / "a", "high", REFERENCE)
    _run(tmp_path / "cand" / "a", "high", REFERENCE)
    assert precision_learning.main([str(tmp_path / "ref"), str(tmp_path / "cand")]) == 2
    assert "not 'highest'" in capsys.readouterr().err
    _run(tmp_path / "ref2" / "a", "highest", REFERENCE)
    _run(tmp_path / "other" / "a", "high", REFERENCE, task="walker-run")
    assert precision_learning.main([str(tmp_path / "ref2"), str(tmp_path / "other")]) == 2
    assert "no (task, algo) in both" in capsys.readouterr().err
    _run(tmp_path / "few" / "a", "high", {step: r[:6] for step, r in REFERENCE.items()})
    assert precision_learning.main([str(tmp_path / "ref2"), str(tmp_path / "few")]) == 2
    assert "the same seeds expected" in capsys.readouterr().err


def test_noise_floor_swaps_each_seeds_two_runs(tmp_path):
    # 2 seeds (n < 4: IQM is the mean, IQM-std the plain std). Seed 0 scores 0 in both runs; seed 1
    # scores 10 (reference) and 30 (candidate): gap 15 - 5 = 10 > std 5, outside. Of the 4 swaps, those
    # that swap seed 1 make the reference [0, 30] (std 15) and the gap 10 within: null mean 0.5, p 0.5.
    _run(tmp_path / "ref" / "a", "highest", {10000: [0, 10]})
    _run(tmp_path / "cand" / "a", "high", {10000: [0, 30]})
    floor = precision_learning.compare(str(tmp_path / "ref"), str(tmp_path / "cand"))["pairs"][0]["noise_floor"]
    assert floor == {"observed_outside": 1, "null_mean_outside": 0.5, "p_value": 0.5, "chance_within": 0.5,
                     "swaps": 4, "exact": True}
    # runs equal to the reference: nothing outside, and every swap has at least as many outside
    _run(tmp_path / "same" / "a", "high", REFERENCE)
    _run(tmp_path / "ref8" / "a", "highest", REFERENCE)
    floor = precision_learning.compare(str(tmp_path / "ref8"), str(tmp_path / "same"))["pairs"][0]["noise_floor"]
    assert floor["observed_outside"] == 0 and floor["p_value"] == 1.0 and floor["swaps"] == 2 ** 8
    assert floor["chance_within"] == 1.0
