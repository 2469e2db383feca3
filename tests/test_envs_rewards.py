"""envs.rewards.tolerance against dm_control's numpy original on many random inputs."""

import itertools
import zlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

from envs import rewards

N_CASES = 25  # random (bounds, margin, value_at_margin) draws per sigmoid
N_POINTS = 200  # x values per draw
TOLERANCE = 2e-6  # float32 arithmetic on float32 inputs; the reference sees the same rounded inputs


def _random_case(rng, sigmoid):
    lower = rng.uniform(-3, 3)
    width = rng.choice([0.0, rng.uniform(0, 2)])  # exact targets (width 0) are common in DMC
    upper = lower + width
    bound_kind = rng.randint(4)
    if bound_kind == 1:
        upper = np.inf
    elif bound_kind == 2:
        lower = -np.inf
    margin = rng.choice([0.0, rng.uniform(0.05, 5.0)])
    zero_ok = sigmoid in ("cosine", "linear", "quadratic")
    value_at_margin = 0.0 if (zero_ok and rng.rand() < 0.3) else rng.uniform(0.01, 0.99)
    return (lower, upper), margin, value_at_margin


@pytest.mark.parametrize("sigmoid", rewards.SIGMOIDS)
def test_tolerance_matches_dm_control(sigmoid):
    # crc32, not hash(): str hashes change per process (PYTHONHASHSEED), so the draw must not.
    rng = np.random.RandomState(zlib.crc32(sigmoid.encode()))
    ours_fn = jax.jit(rewards.tolerance, static_argnames=("margin", "sigmoid", "value_at_margin"))
    for _ in range(N_CASES):
        bounds, margin, value_at_margin = _random_case(rng, sigmoid)
        finite = [b for b in bounds if np.isfinite(b)]
        centre = np.mean(finite)
        x = centre + rng.uniform(-1, 1, N_POINTS) * (2 * margin + 3)
        x[:3] = finite[0]  # exactly on a bound
        # Round inputs to float32 first: with a small margin, rounding x or a bound alone
        # moves the reward by ~1e-5, which is the input's error, not the formula's.
        x = x.astype(np.float32).astype(np.float64)
        bounds = tuple(float(np.float32(b)) for b in bounds)
        ref = dm_rewards.tolerance(x, bounds, margin, sigmoid, value_at_margin)
        ours = ours_fn(
            jnp.asarray(x, jnp.float32), bounds, margin=margin, sigmoid=sigmoid,
            value_at_margin=value_at_margin,
        )
        assert ours.dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(ours), ref, atol=TOLERANCE, rtol=0, err_msg=str(
            (bounds, margin, value_at_margin)))


def test_tolerance_scalar_and_defaults():
    for x in (0.0, 0.3, -2.0, 7.5):
        assert float(rewards.tolerance(x)) == dm_rewards.tolerance(x)
        np.testing.assert_allclose(
            float(rewards.tolerance(x, margin=2.0)), dm_rewards.tolerance(x, margin=2.0), atol=1e-7
        )


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(bounds=(1.0, 0.0)),
        dict(margin=-1.0),
        dict(margin=1.0, sigmoid="gaussian", value_at_margin=0.0),
        dict(margin=1.0, sigmoid="linear", value_at_margin=1.0),
        dict(margin=1.0, sigmoid="nope"),
    ],
)
def test_tolerance_rejects_what_dm_control_rejects(kwargs):
    with pytest.raises(ValueError):
        dm_rewards.tolerance(0.5, **kwargs)
    with pytest.raises(ValueError):
        rewards.tolerance(0.5, **kwargs)


def test_tolerance_traced_bounds():
    """Bounds may come from State.info (e.g. a per-episode target size)."""
    f = jax.jit(lambda x, hi: rewards.tolerance(x, bounds=(0.0, hi), margin=0.5))
    for x, hi in itertools.product((0.1, 0.4, 1.0), (0.2, 0.5)):
        np.testing.assert_allclose(
            float(f(x, hi)), dm_rewards.tolerance(x, (0.0, hi), 0.5), atol=1e-6
        )
