"""Shared data types: the replay batch and the learner contract every algorithm implements.

A learner is a bundle of three pure functions (no hidden state, keys are arguments):

    init(key, obs_size, action_size, config) -> state
    update(state, batch, key) -> (state, metrics)
    act(state, obs, key, deterministic, explore=False) -> action
    observe(state, outcome) -> state          optional (None: not called)
    before_update(state, step, active) -> state   optional (None: not called)

`state` is a `flax.struct.dataclass`: per-run numbers (learning rates, noise scales, tau, dropout
rate) are pytree leaves so one program can vmap over seeds and over hyperparameters; shape constants
(hidden sizes, ensemble sizes) are static. `explore` selects the explore policy of a dual (BOXD)
learner; single-policy learners ignore it. It may be a traced boolean (it is drawn per step and per
seed), so dual learners select between both actors' outputs with `jnp.where`.

Two optional hooks extend the contract for learners that need to see the run as it goes; they
default to None, and the trainer skips them then, so TD3, SAC, REDQ and BOXD over them run unchanged:

    observe(state, outcome) -> state
        Per seed, once per environment step, after that step's update (warm-up steps included).
        `outcome` is a `boxd_mjx.training.state.StepOutcome`: the stored transition, whether the step ended an
        episode and that episode's return, the step's index (0 on the first; the same for every
        seed, unbatched under the trainer's `vmap`, so a `lax.cond` on it stays a branch), whether
        warm-up is over, and a key of the seed's own for this step. TOP's bandit learns from each
        finished episode here (`bro.observe`).
    before_update(state, step, active=True) -> state
        Per seed, once per environment step, after that step's action and before its update
        (warm-up steps included); `step` is the step's index, unbatched as above. Where `active`
        (the seed's own bool) is False, the trainer has frozen the seed and the state must come
        back as it is; applied inside the hook's branch, it costs nothing on the steps without one.
        BRO re-initialises its networks at its scheduled steps here (`bro.before_update`), from the
        init key its state keeps: the reset step acts with the old networks and updates the fresh
        ones, as in BRO's loop, and an evaluation at the end of the step before scores the networks
        before the reset.

Learners whose exploration needs more than a policy sample (OAC's shifted action) do it inside
their own `act`, and an intrinsic bonus with running statistics (RND in DERL) lives in the learner
state and is updated inside `update`: neither needs the hook.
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
    # How many updates the learner has applied before this one, when the caller knows it for every
    # seed at once ([] int32, unbatched; the trainer on the CPU): a learner with a delayed step (TD3's
    # actor) then branches on it instead of computing both sides and selecting. None: select.
    update_index: Optional[jax.Array] = None


Metrics = Mapping[str, jax.Array]


class Learner(NamedTuple):
    """An algorithm on the shared contract. `config` is the algorithm's own config dataclass."""

    name: str
    config: Any
    init: Callable[..., Any]  # (key, obs_size, action_size, config) -> state
    update: Callable[..., tuple[Any, Metrics]]  # (state, batch, key) -> (state, metrics)
    act: Callable[..., jax.Array]  # (state, obs, key, deterministic, explore=False) -> action
    dual: bool = False  # True for BOXD and DERL: two policies, chosen per step by the annealing schedule
    observe: Optional[Callable[..., Any]] = None  # (state, StepOutcome) -> state, once per env step
    before_update: Optional[Callable[..., Any]] = None  # (state, step, active) -> state, before each step's update
