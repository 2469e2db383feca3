"""BOXD (paper §4, Algorithm 1): two learners of one base algorithm sharing a replay buffer.

- The *task* learner is the base algorithm unchanged (its own critic count: 2 for TD3/SAC, 10 for
  REDQ; its own target and actor rules), with DroQ critics and one dropout mask per critic in the target.
- The *explore* learner is the same base algorithm with `n` DroQ critics whose target is Eq. 7-8,

      y = r + gamma (1 - terminated) [ max_j mean_k Qbar_j(s', a') + base extras ],  a' ~ pi_explore(s'),

  where the k means are over independent dropout masks and the base extras are the base's own: TD3's
  target-policy smoothing of a', SAC/REDQ's -alpha log pi(a'|s') with the explore learner's alpha.
  Its actor climbs `explore_actor_reduction` of its critics: "base" (TD3: first critic, SAC: min,
  REDQ: mean), "mean" or "max".

Nothing of the base is re-implemented: the explore learner *is* a base-learner state whose static config
has a different ensemble size, `target_samples = k` and `target_reduction = target_max_of_means`,
the hook every base exposes. `update` runs both base updates in one call (one jitted program, two
independent dataflow graphs XLA may overlap); `act` runs both actors and picks per seed with
`jnp.where`, since the choice is a traced boolean drawn by the annealing schedule. TD3's delay applies
to both learners, each on its own step counter (they advance together).
"""
from __future__ import annotations

import functools
from types import ModuleType
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx import networks as nets
from boxd_mjx.types import Batch, Learner, Metrics

EXPLORE_ACTOR_REDUCTIONS = ("base", "mean", "max")
_ACTOR_REDUCTION = {"mean": nets.actor_mean, "max": nets.actor_max}


def target_max_of_means(q_next: jax.Array, key: jax.Array) -> jax.Array:
    """Eq. 7: max over critics j of the mean over k dropout samples of Qbar_j(s', a'); [E, K, B] -> [B]."""
    del key  # deterministic given the masks, which were drawn upstream
    return jnp.max(jnp.mean(q_next, axis=1), axis=0)


@struct.dataclass
class BoxdConfig:
    task: Any  # the base algorithm's config with DroQ critics
    explore: Any  # the same with n critics, k target samples and the max-of-means target


@struct.dataclass
class BoxdState:
    task: Any  # a base-learner state
    explore: Any  # a base-learner state


def boxd_config(base_config: Any, n: int, k: int, dropout: float, explore_actor_reduction: str) -> BoxdConfig:
    """The two base configs BOXD runs; `dropout` becomes both learners' `dropout_rate` leaf."""
    if explore_actor_reduction not in EXPLORE_ACTOR_REDUCTIONS:
        raise ValueError(
            f"explore_actor_reduction={explore_actor_reduction!r} is not one of {EXPLORE_ACTOR_REDUCTIONS}"
        )
    task = base_config.replace(droq=True, hparams=base_config.hparams.replace(dropout_rate=dropout))
    explore = task.replace(
        num_critics=n,
        target_samples=k,
        target_reduction=target_max_of_means,
        actor_reduction=_ACTOR_REDUCTION.get(explore_actor_reduction, base_config.actor_reduction),
    )
    return BoxdConfig(task=task, explore=explore)


def make_boxd(
    base: ModuleType,
    n: int = 2,
    k: int = 2,
    dropout: float = 0.001,
    explore_actor_reduction: str = "base",
    base_config: Any = None,
) -> Learner:
    """BOXD over `base` (a module with `init`, `update`, `act`, `default_config`), on the Learner contract.

    `base_config` defaults to `base.default_config()`; settings are validated by `learners.make_learner`.
    """
    config = boxd_config(
        base.default_config() if base_config is None else base_config, n, k, dropout, explore_actor_reduction
    )
    init, update, act = _dual_functions(base)
    return Learner(
        name=f"boxd-{base.__name__.rsplit('.', 1)[-1]}",
        config=config,
        init=init,
        update=update,
        act=act,
        dual=True,
    )


@functools.cache
def _dual_functions(base: ModuleType) -> tuple[Callable, Callable, Callable]:
    """BOXD's init, update and act over `base`. Built once per base module, so every BOXD learner of
    that base shares the same function objects and jit reuses compiled programs across them (n, k and
    the reductions live in the state's static config, dropout in its leaves)."""

    def init(key: jax.Array, obs_size: int, action_size: int, config: BoxdConfig) -> BoxdState:
        task_key, explore_key = jax.random.split(key)
        return BoxdState(
            task=base.init(task_key, obs_size, action_size, config.task),
            explore=base.init(explore_key, obs_size, action_size, config.explore),
        )

    def update(state: BoxdState, batch: Batch, key: jax.Array) -> tuple[BoxdState, Metrics]:
        task_key, explore_key = jax.random.split(key)
        task, task_metrics = base.update(state.task, batch, task_key)
        explore, explore_metrics = base.update(state.explore, batch, explore_key)
        metrics = dict(task_metrics)
        metrics.update({f"explore/{name}": value for name, value in explore_metrics.items()})
        metrics["boxd/task_q_mean"] = task_metrics["critic/q_mean"]
        metrics["boxd/explore_q_mean"] = explore_metrics["critic/q_mean"]
        # How much more optimistic the explore target is than the task target on the same batch.
        metrics["boxd/target_gap"] = explore_metrics["critic/target_mean"] - task_metrics["critic/target_mean"]
        return BoxdState(task=task, explore=explore), metrics

    def act(
        state: BoxdState,
        obs: jax.Array,
        key: jax.Array,
        deterministic: bool | jax.Array,
        explore: bool | jax.Array = False,
    ) -> jax.Array:
        """The explore actor's action where `explore`, else the task actor's (each with its base noise)."""
        task_key, explore_key = jax.random.split(key)
        task_action = base.act(state.task, obs, task_key, deterministic)
        explore_action = base.act(state.explore, obs, explore_key, deterministic)
        # A trailing axis so a scalar or per-row choice broadcasts against [..., action_size].
        return jnp.where(jnp.expand_dims(jnp.asarray(explore), -1), explore_action, task_action)

    return init, update, act
