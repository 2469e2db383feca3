"""Evaluation by the paper's protocol, and the aggregate statistics over seeds.

Each seed plays `episodes` episodes (20 in the paper) with its deterministic task policy, all seeds
and episodes at once (vmapped), in one program compiled once per run. A seed's score is its mean
return. Seeds are aggregated with the interquartile mean as rliable defines it
(`scipy.stats.trim_mean(scores, 0.25)`), and the spread the paper shades is the IQM-std:

    IQM-std = population standard deviation (ddof=0) of the samples the IQM averages, i.e. of the
              scores left after sorting and dropping floor(0.25 n) from each end, exactly the ones
              `trim_mean(scores, 0.25)` keeps.

For n < 4 nothing is dropped, so IQM is the mean and IQM-std the plain std.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

IQM_CUT = 0.25


def interquartile_samples(scores) -> np.ndarray:
    """The sorted scores `trim_mean(scores, 0.25)` averages: floor(n/4) dropped from each end."""
    x = np.sort(np.asarray(scores, dtype=np.float64).ravel())
    cut = int(IQM_CUT * x.size)
    return x[cut : x.size - cut]


def iqm(scores) -> float:
    """Interquartile mean, rliable's definition (scipy's trim_mean with 25% cut each side)."""
    return float(scipy.stats.trim_mean(np.asarray(scores, dtype=np.float64).ravel(), IQM_CUT))


def iqm_std(scores) -> float:
    """Standard deviation (ddof=0) of the interquartile samples; see the module docstring."""
    return float(np.std(interquartile_samples(scores)))


def make_evaluate(
    env: Any,
    act: Callable[..., jax.Array],
    episodes: int,
    horizon: int,
) -> Callable[[Any, jax.Array], jax.Array]:
    """A jitted `evaluate(learner_states, keys) -> returns[seeds, episodes]`.

    `env` is a Brax-API env without auto-reset; each episode starts from `env.reset` and runs
    `horizon` steps (rewards after an early `done` are masked, though DMC never terminates early).
    `act` is the learner's `act(state, obs, key, deterministic, explore=False)`; it is called with
    `deterministic=True` and the task policy. `learner_states` and `keys` carry a leading seed axis.
    """

    def evaluate_seed(learner_state, key):
        reset_keys = jax.random.split(key, episodes)
        env_state = jax.vmap(env.reset)(reset_keys)
        act_key = jax.random.fold_in(key, 1)  # deterministic: the key is unused, passed for the contract

        def policy(obs):
            return act(learner_state, obs, act_key, True, explore=False)

        def step(carry, _):
            env_state, total, alive = carry
            action = jax.vmap(policy)(env_state.obs)
            env_state = jax.vmap(env.step)(env_state, action)
            total = total + alive * env_state.reward
            alive = alive * (1.0 - env_state.done.astype(jnp.float32))
            return (env_state, total, alive), None

        zeros = jnp.zeros((episodes,), jnp.float32)
        (_, total, _), _ = jax.lax.scan(step, (env_state, zeros, zeros + 1.0), None, length=horizon)
        return total

    return jax.jit(jax.vmap(evaluate_seed))
