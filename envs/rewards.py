"""JAX port of dm_control's reward shaping helper `tolerance`.

`dm_control.utils.rewards.tolerance` is the building block of every Control Suite reward: 1 inside
`bounds`, decaying with a chosen sigmoid to `value_at_margin` at distance `margin` outside them.
This port keeps the same signature, defaults, argument checks and formulas, so a task file can be
read side by side with its dm_control original. `x` (and `bounds`) may be traced JAX values;
`margin`, `sigmoid` and `value_at_margin` choose the formula, so they must be Python numbers /
strings known at trace time (every dm_control task passes constants there).

The numpy original is the test oracle: tests/test_envs_rewards.py compares the two on random inputs.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

# The value returned by tolerance() at `margin` distance from the bounds (dm_control's default).
DEFAULT_VALUE_AT_MARGIN = 0.1

SIGMOIDS = (
    "gaussian",
    "hyperbolic",
    "long_tail",
    "reciprocal",
    "cosine",
    "linear",
    "quadratic",
    "tanh_squared",
)

# These sigmoids reach exactly 0 at finite distance, so dm_control lets them have value_at_1 == 0.
_SIGMOIDS_WITH_ZERO = ("cosine", "linear", "quadratic")


def _sigmoids(x: jnp.ndarray, value_at_1: float, sigmoid: str) -> jnp.ndarray:
    """Returns 1 when `x` == 0 and decays to `value_at_1` at `x` == 1 (dm_control's `_sigmoids`)."""
    if sigmoid in _SIGMOIDS_WITH_ZERO:
        if not 0 <= value_at_1 < 1:
            raise ValueError(
                f"`value_at_1` must be nonnegative and smaller than 1, got {value_at_1}."
            )
    elif not 0 < value_at_1 < 1:
        raise ValueError(f"`value_at_1` must be strictly between 0 and 1, got {value_at_1}.")

    # The scales are Python floats computed once at trace time, exactly as dm_control computes them.
    if sigmoid == "gaussian":
        scale = math.sqrt(-2 * math.log(value_at_1))
        return jnp.exp(-0.5 * (x * scale) ** 2)
    if sigmoid == "hyperbolic":
        scale = math.acosh(1 / value_at_1)
        return 1 / jnp.cosh(x * scale)
    if sigmoid == "long_tail":
        scale = math.sqrt(1 / value_at_1 - 1)
        return 1 / ((x * scale) ** 2 + 1)
    if sigmoid == "reciprocal":
        scale = 1 / value_at_1 - 1
        return 1 / (jnp.abs(x) * scale + 1)
    if sigmoid == "cosine":
        scale = math.acos(2 * value_at_1 - 1) / math.pi
        scaled_x = x * scale
        return jnp.where(jnp.abs(scaled_x) < 1, (1 + jnp.cos(jnp.pi * scaled_x)) / 2, 0.0)
    if sigmoid == "linear":
        scale = 1 - value_at_1
        scaled_x = x * scale
        return jnp.where(jnp.abs(scaled_x) < 1, 1 - scaled_x, 0.0)
    if sigmoid == "quadratic":
        scale = math.sqrt(1 - value_at_1)
        scaled_x = x * scale
        return jnp.where(jnp.abs(scaled_x) < 1, 1 - scaled_x**2, 0.0)
    if sigmoid == "tanh_squared":
        scale = math.atanh(math.sqrt(1 - value_at_1))
        return 1 - jnp.tanh(x * scale) ** 2
    raise ValueError(f"Unknown sigmoid type {sigmoid!r}; valid: {', '.join(SIGMOIDS)}.")


def tolerance(
    x,
    bounds=(0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = DEFAULT_VALUE_AT_MARGIN,
) -> jnp.ndarray:
    """Returns 1 when `x` is inside `bounds` (inclusive), between 0 and 1 otherwise.

    Same contract as `dm_control.utils.rewards.tolerance`, returning a JAX array of `x`'s shape
    (a 0-d array for scalar `x`, where dm_control returns a Python float).

    Args:
      x: scalar or array (may be traced).
      bounds: `(lower, upper)`; may be infinite or equal (an exact target); may be traced.
      margin: distance over which the value decays from 1 to `value_at_margin`; 0 means a hard
        0/1 indicator. Must be a Python number.
      sigmoid: one of `SIGMOIDS`.
      value_at_margin: the value at `margin` distance outside the bounds.
    """
    lower, upper = bounds
    # dm_control checks these eagerly; do the same whenever the bounds are concrete numbers.
    if isinstance(lower, (int, float)) and isinstance(upper, (int, float)) and lower > upper:
        raise ValueError("Lower bound must be <= upper bound.")
    if margin < 0:
        raise ValueError("`margin` must be non-negative.")

    x = jnp.asarray(x)
    in_bounds = jnp.logical_and(lower <= x, x <= upper)
    if margin == 0:
        return jnp.where(in_bounds, 1.0, 0.0).astype(_float_dtype(x))
    distance = jnp.where(x < lower, lower - x, x - upper) / margin
    value = jnp.where(in_bounds, 1.0, _sigmoids(distance, value_at_margin, sigmoid))
    return value.astype(_float_dtype(x))


def _float_dtype(x: jnp.ndarray):
    """Integer inputs give float32 (JAX's default float), float inputs keep their precision."""
    return x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32
