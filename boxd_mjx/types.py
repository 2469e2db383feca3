"""Shared data types: the replay batch and the learner contract every algorithm implements.

A learner is a bundle of three pure functions (no hidden state, keys are arguments):

    init(key, obs_size, action_size, config) -> state
    update(state, batch, key) -> (state, metrics)
    act(state, obs, key, deterministic, explore=False) -> action

`state` is a `flax.struct.dataclass`: per-run numbers (learning rates, noise scales, tau, dropout
rate) are pytree leaves so one program can vmap over seeds and over hyperparameters; shape constants
(hidden sizes, ensemble sizes) are static. `explore` selects the explore policy of a dual (BOXD)
learner; single-policy learners ignore it. It may be a traced boolean (it is drawn per step and per
seed), so dual learners select between both actors' outputs with `jnp.where`.

Two optional hooks extend the contract for learners that need the trainer's help; both default to
None, and a trainer skips a hook that is None, so TD3, SAC, REDQ and BOXD run exactly as before:

    end_episode(state, episode_return, ended, key) -> state
        Per seed, once per environment step, after the step's reward is added to the return of the
        episode in progress. `episode_return` is that return ([] float32, the finished episode's where
        `ended`), `ended` a [] bool that is True on the step whose transition ends the episode
        (termination or time limit). Where not `ended` the state comes back unchanged. TOP's bandit
        over optimism arms learns here, from the change of episode return.

    scheduled_reset(state, env_step, key) -> state
        Once per environment step, before that step's update (warm-up steps included). `env_step` is
        the number of environment steps taken so far *including* the current one (1 on the first),
        the same scalar for every seed (leave it unbatched under `vmap`, so its `lax.cond` stays a
        branch and off-schedule steps cost nothing). On a scheduled step every network, target and
        optimiser state is re-initialised from `key` (pass the seed's init key to restore the exact
        initial parameters, as BRO's code does); elsewhere the state comes back unchanged. BRO's resets.

Learners whose exploration needs more than a policy sample (OAC's shifted action) do it inside
their own `act`, and an intrinsic bonus with running statistics (RND in DERL) lives in the learner
state and is updated inside `update`: neither needs a hook.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple

import jax
from flax import struct


@struct.dataclass
class Batch:
    """A minibatch of transitions. A time-limit truncation is *not* terminal: it bootstraps."""

    obs: jax.Array  # [B, obs_size]
    action: jax.Array  # [B, action_size]
    reward: jax.Array  # [B]
    next_obs: jax.Array  # [B, obs_size]
    terminated: jax.Array  # [B] float32, 1.0 where the episode truly ended (no bootstrap)


Metrics = Mapping[str, jax.Array]


class Learner(NamedTuple):
    """An algorithm on the shared contract. `config` is the algorithm's own config dataclass."""

    name: str
    config: Any
    init: Callable[..., Any]  # (key, obs_size, action_size, config) -> state
    update: Callable[..., tuple[Any, Metrics]]  # (state, batch, key) -> (state, metrics)
    act: Callable[..., jax.Array]  # (state, obs, key, deterministic, explore=False) -> action
    dual: bool = False  # True for BOXD and DERL: two policies, chosen per step by the annealing schedule
    end_episode: Callable[..., Any] | None = None  # (state, episode_return, ended, key) -> state; None: none
    scheduled_reset: Callable[..., Any] | None = None  # (state, env_step, key) -> state; None: never
