"""Shared data types: the replay batch and the learner contract every algorithm implements.

A learner is a bundle of three pure functions (no hidden state, keys are arguments):

    init(key, obs_size, action_size, config) -> state
    update(state, batch, key) -> (state, metrics)
    act(state, obs, key, deterministic, explore=False) -> action
    observe(state, outcome) -> state          optional (None: not called)

`state` is a `flax.struct.dataclass`: per-run numbers (learning rates, noise scales, tau, dropout
rate) are pytree leaves so one program can vmap over seeds and over hyperparameters; shape constants
(hidden sizes, ensemble sizes) are static. `explore` selects the explore policy of a dual (BOXD)
learner; single-policy learners ignore it. It may be a traced boolean (it is drawn per step and per
seed), so dual learners select between both actors' outputs with `jnp.where`.
"""
from __future__ import annotations

from typing import Any, Callable, Mapping, NamedTuple, Optional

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
    dual: bool = False  # True for BOXD: two policies, chosen per step by the annealing schedule
    observe: Optional[Callable[..., Any]] = None  # (state, StepOutcome) -> state, once per env step
