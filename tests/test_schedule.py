"""Annealing policy conditioning (Eq. 9 and its variants) and the UCB constant c_n (Table 3)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import schedule as sched

TOTAL = 20_000
VARIANTS = ["step", "linear", "fixed:0", "fixed:0.1", "fixed:0.5"]


def expected_threshold(spec: str, t: np.ndarray) -> np.ndarray:
    if spec == "step":
        return np.floor(10 * t / TOTAL) / 10
    if spec == "linear":
        return t / TOTAL
    return np.full(t.shape, float(spec.split(":")[1]))


def test_table_3_c_n_values():
    table = {2: 0.564, 3: 0.846, 4: 1.029, 10: 1.539}
    for n, value in table.items():
        assert round(sched.c_n(n), 3) == value
    assert abs(sched.c_n(2) - 1 / np.sqrt(np.pi)) < 1e-9  # Eq. 2, exactly
    assert sched.c_n(1) == pytest.approx(0.0, abs=1e-12)


def test_blom_is_close_to_exact():
    for n in (2, 3, 4, 10, 50):
        assert abs(sched.c_n_blom(n) - sched.c_n(n)) < 0.03
    assert sched.c_n_blom(1) == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("bad", [0, -1, 2.5, True, "3"])
def test_c_n_rejects_bad_n(bad):
    with pytest.raises(ValueError, match="n="):
        sched.c_n(bad)


def test_thresholds_match_the_formulas_at_every_step():
    t = np.arange(TOTAL)
    for spec in VARIANTS:
        s = np.asarray(jax.jit(sched.parse_schedule(spec).threshold, static_argnums=1)(jnp.asarray(t), TOTAL))
        np.testing.assert_allclose(s, expected_threshold(spec, t), atol=1e-6, err_msg=spec)
    # Decile boundaries of Eq. 9 are exact: s jumps at t = T/10 precisely.
    step = sched.parse_schedule("step")
    assert float(step.threshold(TOTAL // 10 - 1, TOTAL)) == 0.0
    assert float(step.threshold(TOTAL // 10, TOTAL)) == pytest.approx(0.1)


def test_fraction_of_explore_steps_per_decile_is_one_minus_s_for_every_variant():
    """All five schedules as one vmapped leaf; per decile, the explore share within binomial error."""
    schedules = sched.stack_schedules([sched.parse_schedule(spec) for spec in VARIANTS])
    t = jnp.arange(TOTAL)
    keys = jax.random.split(jax.random.PRNGKey(0), TOTAL)
    choose = lambda schedule: jax.vmap(lambda k, step: schedule.choose_explore(k, step, TOTAL))(keys, t)
    explored = np.asarray(jax.jit(jax.vmap(choose))(schedules))
    assert explored.shape == (len(VARIANTS), TOTAL) and explored.dtype == bool
    per_decile = TOTAL // 10
    for row, spec in zip(explored, VARIANTS):
        probability = 1.0 - expected_threshold(spec, np.arange(TOTAL))
        for decile in range(10):
            window = slice(decile * per_decile, (decile + 1) * per_decile)
            expected = probability[window].mean()
            # Sum of independent Bernoullis: variance is the sum of p (1 - p).
            sigma = np.sqrt(np.sum(probability[window] * (1 - probability[window]))) / per_decile
            observed = row[window].mean()
            assert abs(observed - expected) <= 4 * sigma + 1e-9, (spec, decile, observed, expected)
    np.testing.assert_array_equal(explored[VARIANTS.index("fixed:0")], True)  # 100-0: always explore


def test_seeds_draw_independently():
    schedule = sched.parse_schedule("fixed:0.5")
    keys = jax.random.split(jax.random.PRNGKey(1), 10)
    per_seed = lambda k: jax.vmap(lambda step_key: schedule.choose_explore(step_key, 0, TOTAL))(jax.random.split(k, 64))
    draws = jax.jit(jax.vmap(per_seed))(keys)
    assert len({np.asarray(d).tobytes() for d in draws}) == 10


@pytest.mark.parametrize("bad", ["", "steps", "fixed", "fixed:", "fixed:1.5", "fixed:-0.1", "fixed:abc", "fixed:nan"])
def test_parse_rejects_bad_schedules_clearly(bad):
    with pytest.raises(ValueError, match="schedule"):
        sched.parse_schedule(bad)


def test_explore_prob_and_parse_are_consistent():
    assert float(sched.parse_schedule("fixed:0.1").explore_prob(123, TOTAL)) == pytest.approx(0.9)
    assert float(sched.parse_schedule("linear").explore_prob(TOTAL // 4, TOTAL)) == pytest.approx(0.75)
    assert float(sched.parse_schedule(" STEP ").explore_prob(TOTAL - 1, TOTAL)) == pytest.approx(0.1)
