"""Annealing policy conditioning (paper Eq. 9, §4.2, App. F) and the UCB constant c_n (Eq. 3-6, Table 3).

At environment step t of T, a threshold s(t) is computed, p ~ U(0, 1] is drawn, and the explore policy
acts iff p > s; otherwise the task policy acts. Variants:

    step      s = floor(10 t / T) / 10     (Eq. 9, the default)
    linear    s = t / T                    (App. F "linear annealing")
    fixed:x   s = x, x in [0, 1]           ("100-0" is fixed:0, "90-10" fixed:0.1, "50-50" fixed:0.5)

A `Schedule` is two numeric leaves, `kind` and `value`, so schedules can be stacked and vmapped like any
other per-run hyperparameter (e.g. 10 seeds x 5 schedules in one program). p is drawn as 1 - U[0, 1),
i.e. from (0, 1], so that fixed:0 explores at every step and fixed:1 at none; P(explore) = 1 - s
exactly. `t` counts environment steps from 0, the random warm-up included (Algorithm 1's t).

`c_n(n)` is E[max of n standard normals], the UCB trade-off constant implied by taking the max over n
critics, by numerical integration of Eq. 6; `c_n_blom(n)` is Blom's approximation beside it.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import scipy.integrate
import scipy.stats
from flax import struct

from boxd_mjx.agents.names import SCHEDULES

STEP, LINEAR, FIXED = 0, 1, 2


@struct.dataclass
class Schedule:
    """Which threshold rule (`kind`: STEP, LINEAR or FIXED) and, for FIXED, the threshold `value`."""

    kind: jax.Array  # int32
    value: jax.Array  # float32; ignored unless kind == FIXED

    def threshold(self, t: jax.Array, total_steps: jax.Array | int) -> jax.Array:
        """s(t) in [0, 1]."""
        t = jnp.asarray(t)
        if jnp.issubdtype(t.dtype, jnp.integer):
            # Integer arithmetic, so the decile boundaries fall exactly where Eq. 9 puts them.
            tenths = (10 * t) // jnp.asarray(total_steps, t.dtype)
        else:
            tenths = jnp.floor(10.0 * t / total_steps)
        step = tenths.astype(jnp.float32) / 10.0
        linear = t.astype(jnp.float32) / jnp.asarray(total_steps, jnp.float32)
        s = jnp.select([self.kind == STEP, self.kind == LINEAR], [step, linear], self.value)
        return jnp.clip(s, 0.0, 1.0)

    def explore_prob(self, t: jax.Array, total_steps: jax.Array | int) -> jax.Array:
        """P(the explore policy acts at step t) = 1 - s(t)."""
        return 1.0 - self.threshold(t, total_steps)

    def choose_explore(self, key: jax.Array, t: jax.Array, total_steps: jax.Array | int) -> jax.Array:
        """Eq. 9: draw p ~ U(0, 1]; True (explore) iff p > s(t)."""
        p = 1.0 - jax.random.uniform(key)
        return p > self.threshold(t, total_steps)


def make_schedule(kind: int, value: float = 0.0) -> Schedule:
    return Schedule(kind=jnp.asarray(kind, jnp.int32), value=jnp.asarray(value, jnp.float32))


def parse_schedule(text: str) -> Schedule:
    """'step' | 'linear' | 'fixed:x' (x in [0, 1]) -> Schedule; anything else raises ValueError."""
    spec = str(text).strip().lower()
    if spec == "step":
        return make_schedule(STEP)
    if spec == "linear":
        return make_schedule(LINEAR)
    if spec.startswith("fixed:"):
        raw = spec[len("fixed:"):]
        try:
            value = float(raw)
        except ValueError:
            value = math.nan
        if not 0.0 <= value <= 1.0:  # also rejects nan
            raise ValueError(f"schedule {text!r}: the fixed threshold {raw!r} must be a number in [0, 1]")
        return make_schedule(FIXED, value)
    raise ValueError(f"unknown schedule {text!r}; expected one of 'step', 'linear' or 'fixed:x' with x in [0, 1]")


def stack_schedules(schedules: list[Schedule]) -> Schedule:
    """Stack schedules on a leading axis, to vmap over them."""
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *schedules)


# --- c_n -------------------------------------------------------------------------------------------


def _check_n(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"n={n!r} must be an integer >= 1")
    return int(n)


def c_n(n: int) -> float:
    """E[max(Z_1..Z_n)], Z iid N(0, 1): the integral of z n Phi(z)^(n-1) phi(z) over the real line."""
    n = _check_n(n)
    density = lambda z: z * n * scipy.stats.norm.cdf(z) ** (n - 1) * scipy.stats.norm.pdf(z)
    value, _ = scipy.integrate.quad(density, -np.inf, np.inf, epsabs=1e-12, epsrel=1e-12)
    return float(value)


def c_n_blom(n: int) -> float:
    """Blom's approximation of c_n: Phi^-1((n - 0.375) / (n + 0.25))."""
    n = _check_n(n)
    return float(scipy.stats.norm.ppf((n - 0.375) / (n + 0.25)))
