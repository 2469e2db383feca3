"""Results do not change: four short CPU runs replayed bitwise against their recording.

tests/fixtures/results.json holds, for boxd-td3 (fused and unfused), sac and redq on
cartpole-balance (2 seeds), a hash of every leaf of the final learner state and replay buffer, and
eval.csv. The fast suite replays one dual-policy case (BOXD-TD3, unfused: the schedule and both
learners) and one single-policy case (SAC), compiled without LLVM optimisation; `-m slow` replays
the other two as well, and all four exactly as train.py compiles them. Re-record only for an intended change of results:
`python tests/results_fixture.py [--fast]`.
"""
import json

import jax
import pytest

import results_fixture as fixture

RECORDED = json.load(open(fixture.FIXTURE))


def check(name, fast, tmp_path):
    if jax.default_backend() != RECORDED["platform"]:
        pytest.skip(f"recorded on {RECORDED['platform']}")
    got = fixture.run_case(name, str(tmp_path), fast)
    want = RECORDED["fast" if fast else "train_py"][name]
    assert got["step"] == want["step"]
    assert got["eval_csv"] == want["eval_csv"]
    for part in ("learner", "buffer"):
        differ = sorted(path for path in want[part] if got[part].get(path) != want[part][path])
        assert set(got[part]) == set(want[part]) and not differ, f"{part} leaves changed: {differ[:8]}"


FAST = ("boxd-td3-unfused", "sac")


@pytest.mark.parametrize("name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in sorted(fixture.CASES)])
def test_results_are_unchanged(name, tmp_path):
    check(name, True, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(fixture.CASES))
def test_results_are_unchanged_as_train_py_compiles(name, tmp_path):
    check(name, False, tmp_path)
