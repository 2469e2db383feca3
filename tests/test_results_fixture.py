"""Results do not change: four short CPU runs replayed against their recording.

tests/fixtures/results.npz holds, for boxd-td3 (fused and unfused), sac and redq on
cartpole-balance (2 seeds), every leaf of the final learner state and replay buffer; results.json
their step, eval.csv and hashes, and the machine that recorded them. The recording may come from
another CPU, so a replay is compared to the tolerances of tests/recordings.py, not bitwise (the
reason is in tests/results_fixture.py). The fast suite replays one dual-policy case (BOXD-TD3,
unfused: the schedule and both learners) and one single-policy case (SAC), compiled without LLVM
optimisation; `-m slow` replays the other two as well, and all four exactly as train.py compiles
them. Re-record only for an intended change of results: `python tests/results_fixture.py [--fast]`.
"""
import jax
import pytest

import recordings
import results_fixture as fixture

RECORDED = fixture.load()


def replay(name, fast, tmp_path, **overrides):
    if jax.default_backend() != RECORDED["platform"]:
        pytest.skip(f"recorded on {RECORDED['platform']}")
    got = fixture.run_case(name, str(tmp_path), fast, **overrides)
    return got, *fixture.differences(got, fast, name, RECORDED)


def check(name, fast, tmp_path):
    _, problems, comparison = replay(name, fast, tmp_path)
    recorded_on = RECORDED[fixture.section(fast)]["recorded_on"]
    assert not problems, recordings.message(f"{name} ({fixture.section(fast)})", problems, comparison, recorded_on)


FAST = ("boxd-td3-unfused", "sac")
# The SAC replay and the changed-constant run below compile one program: one worker runs both.
SAC_WORKER = pytest.mark.xdist_group("results_fixture_sac")


def fast_case(name):
    return pytest.param(name, marks=SAC_WORKER if name == "sac" else () if name in FAST else pytest.mark.slow)


@pytest.mark.parametrize("name", [fast_case(n) for n in sorted(fixture.CASES)])
def test_results_are_unchanged(name, tmp_path):
    check(name, True, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(fixture.CASES))
def test_results_are_unchanged_as_train_py_compiles(name, tmp_path):
    check(name, False, tmp_path)


@SAC_WORKER
def test_a_learner_constant_changed_by_one_percent_fails_the_comparison(tmp_path):
    """SAC's tau 0.005 -> 0.00505. tau is a leaf of the learner state, so the program is the one the
    replay compiled. Not only the leaf holding tau must fail, but what training made of it."""
    _, problems, _ = replay("sac", True, tmp_path, tau=0.00505)
    failed = {problem.split(":")[0] for problem in problems}
    assert "learner.config.hparams.tau" in failed
    assert {"learner.target_critic_params['params']['Dense_0']['bias']",
            "learner.critic.params['params']['Dense_0']['bias']",
            "learner.critic.opt_state.mu['params']['Dense_0']['kernel']"} <= failed, problems


def test_the_recorded_arrays_are_those_whose_hashes_were_recorded():
    for section in ("fast", "train_py"):
        for name, case in RECORDED[section]["cases"].items():
            assert recordings.hashes(fixture.recorded_arrays(section == "fast", name)) == case["hashes"], (section, name)
