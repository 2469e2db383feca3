"""Evaluation by the paper's protocol, and the aggregate statistics over seeds.

Each seed plays `episodes` episodes (20 in the paper) with its deterministic task policy, all seeds
and episodes at once (vmapped), in one program compiled once per run. A seed's score is its mean
return. Seeds are aggregated with the interquartile mean as rliable defines it
(`scipy.stats.trim_mean(scores, 0.25)`), and the spread the paper shades is the IQM-std:

    IQM-std = population standard deviation (ddof=0) of the samples the IQM averages, i.e. of the
              scores left after sorting and dropping floor(0.25 n) from each end, exactly the ones
              `trim_mean(scores, 0.25)` keeps.

For n < 4 nothing is dropped, so IQM is the mean and IQM-std the plain std.

Goal tasks (the PointMazes, whose env sets `info["success"]`) are scored by success rate, the
paper's metric for them: an episode succeeds if its last step ends within the goal radius (the
`info["success"]` of the step at the time limit, or of the step that terminated it), and a seed's
success rate is the share of its episodes that succeed. `make_evaluate_episodes` returns both the
returns and these per-episode flags; `success_rate` reduces them per seed.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple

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


class EpisodeScores(NamedTuple):
    """What one evaluation gives per seed and episode ([seeds, episodes] each)."""

    returns: jax.Array
    success: jax.Array | None  # 1.0 if the episode ended in success; None for tasks without success


def success_rate(success) -> np.ndarray:
    """Per-seed success rate (share of successful episodes) from [seeds, episodes] flags."""
    success = np.asarray(success, np.float64)
    if success.ndim != 2:
        raise ValueError(f"success must be [seeds, episodes], got shape {success.shape}")
    return success.mean(axis=1)


def make_evaluate_episodes(
    env: Any,
    act: Callable[..., jax.Array],
    episodes: int,
    horizon: int,
) -> Callable[[Any, jax.Array], EpisodeScores]:
    """A jitted `evaluate(learner_states, keys) -> EpisodeScores` ([seeds, episodes] each).

    `env` is a Brax-API env without auto-reset; each episode starts from `env.reset` and runs
    `horizon` steps (rewards after an early `done` are masked, though DMC never terminates early).
    `act` is the learner's `act(state, obs, key, deterministic, explore=False)`; it is called with
    `deterministic=True` and the task policy. `learner_states` and `keys` carry a leading seed axis;
    with a task set for `env` (envs.tasksets), so do the seeds' task indices, a third argument.
    If the env's state carries `info["success"]`, `success` holds each episode's last live step's
    flag (module docstring); otherwise it is None.
    """

    def evaluate_seed(learner_state, key, task=None):
        reset_keys = jax.random.split(key, episodes)
        if task is None:
            env_state = jax.vmap(env.reset)(reset_keys)
        else:  # a task set's row: every episode plays the seed's own task
            env_state = jax.vmap(env.reset_task, in_axes=(0, None))(reset_keys, task)
        with_success = "success" in env_state.info  # known when traced: no cost for other tasks
        act_key = jax.random.fold_in(key, 1)  # deterministic: the key is unused, passed for the contract

        def policy(obs):
            return act(learner_state, obs, act_key, True, explore=False)

        def step(carry, _):
            env_state, total, alive, success = carry
            action = jax.vmap(policy)(env_state.obs)
            env_state = jax.vmap(env.step)(env_state, action)
            total = total + alive * env_state.reward
            if with_success:  # the flag of the episode's latest live step
                success = jnp.where(alive > 0, env_state.info["success"].astype(jnp.float32), success)
            alive = alive * (1.0 - env_state.done.astype(jnp.float32))
            return (env_state, total, alive, success), None

        zeros = jnp.zeros((episodes,), jnp.float32)
        (_, total, _, success), _ = jax.lax.scan(step, (env_state, zeros, zeros + 1.0, zeros), None, length=horizon)
        return EpisodeScores(returns=total, success=success if with_success else None)

    return jax.jit(jax.vmap(evaluate_seed))


def make_evaluate(
    env: Any,
    act: Callable[..., jax.Array],
    episodes: int,
    horizon: int,
) -> Callable[[Any, jax.Array], jax.Array]:
    """A jitted `evaluate(learner_states, keys) -> returns[seeds, episodes]`: the returns of
    `make_evaluate_episodes` (see there)."""
    evaluate = make_evaluate_episodes(env, act, episodes, horizon)
    return jax.jit(lambda learner_states, keys: evaluate(learner_states, keys).returns)
