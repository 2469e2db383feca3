"""BOXD (paper §4, Algorithm 1): two learners of one base algorithm sharing a replay buffer.

Bases: TD3, SAC, REDQ, and BRO (`bro-boxd`, paper App. E), whose scheduled resets (its `before_update` hook) then
apply to both learners; DERL (`derl.py`) reuses the dual `act` (`dual_act`) and metrics (`dual_metrics`).

- The *task* learner is the base algorithm unchanged (its own critic count: 2 for TD3/SAC, 10 for
  REDQ; its own target and actor rules), with DroQ critics and one dropout mask per critic in the target.
- The *explore* learner is the same base algorithm with `n` DroQ critics whose target is Eq. 7-8,

      y = r + gamma (1 - terminated) [ max_j mean_k Qbar_j(s', a') + base extras ],  a' ~ pi_explore(s'),

  where the k means are over independent dropout masks and the base extras are the base's own: TD3's
  target-policy smoothing of a', SAC/REDQ's -alpha log pi(a'|s') with the explore learner's alpha.
  `explore_target_reduction="mean"` takes mean_j instead of max_j: the paper's ablation of the max
  (Appendix D, Figure 13; the UCB's c = 0).
  Its actor climbs `explore_actor_reduction` of its critics: "base" (TD3: first critic, SAC: min,
  REDQ: mean), "mean" or "max".

Nothing of the base is re-implemented: the explore learner *is* a base-learner state whose static config
has a different ensemble size, `target_samples = k` and `target_reduction = target_max_of_means`,
the hook every base exposes. `update` runs both base updates in one call (one jitted program, two
independent dataflow graphs); `act` runs both actors and picks per seed with `jnp.where`, since the
choice is a traced boolean drawn by the annealing schedule. TD3's delay applies to both learners, each
on its own step counter (they advance together).

Fused (`fuse=True`): where the two learners have the same shapes (n equals the base's critic count,
as for TD3 and SAC with n = 2), both live as one base state stacked on a leading axis of 2
(`FusedBoxdState`, stacked once at init) and `base.update` and `base.act` run once under `jax.vmap` over
it, so every matmul, optimiser step and reduction is one op for both learners instead of two. The
static config of that vmapped base is shared, so what differs between the learners becomes a choice
by `lax.axis_index(LEARNER_AXIS)` inside the hooks (`PerLearnerTarget`, `PerLearnerActor`): each
computes both reductions and keeps its learner's. The
target's dropout masks are drawn for max(k, 1) samples by both learners and the task learner reads the
first: same distribution as unfused, but the task learner's masks are other draws, so fused and
unfused runs agree in distribution and, with dropout 0, to float rounding.
"""
from __future__ import annotations

import dataclasses
import functools
from types import ModuleType
from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents.names import EXPLORE_ACTOR_REDUCTIONS, EXPLORE_TARGET_REDUCTIONS
from boxd_mjx.agents.types import Batch, Learner, Metrics

# BOXD's settings unless given: n = k = 2 (the paper's Fig. 8 setting) and DroQ's dropout rate; the
# explore actor reduces its critics as its base does, and the explore target is Eq. 7's max.
N, K, DROPOUT = 2, 2, 0.001
EXPLORE_ACTOR_REDUCTION, EXPLORE_TARGET_REDUCTION = "base", "max"
# The paper's Table 2 (Appendix C): (n, k) by task and base algorithm; a pair it does not list takes (N, K).
PAPER_NK = {
    ("hopper-hop", "td3"): (10, 2), ("hopper-hop", "sac"): (10, 2),
    ("humanoid-run", "sac"): (2, 3),
    ("humanoid-stand", "td3"): (2, 4), ("humanoid-stand", "sac"): (2, 3),
    ("humanoid-walk", "sac"): (2, 4),
    ("quadruped-run", "td3"): (2, 10), ("quadruped-run", "sac"): (2, 3),
    ("quadruped-walk", "sac"): (2, 3),
}

_ACTOR_REDUCTION = {"mean": nets.actor_mean, "max": nets.actor_max}
LEARNER_AXIS = "boxd_learner"  # the vmap axis of a fused update: index 0 the task learner, 1 explore


def target_max_of_means(q_next: jax.Array, key: jax.Array) -> jax.Array:
    """Eq. 7: max over critics j of the mean over k dropout samples of Qbar_j(s', a'); [E, K, B] -> [B]."""
    del key  # deterministic given the masks, which were drawn upstream
    return jnp.max(jnp.mean(q_next, axis=1), axis=0)


def target_mean_of_means(q_next: jax.Array, key: jax.Array) -> jax.Array:
    """The max's ablation (App. D, Fig. 13): the mean over critics j of the mean over k dropout samples
    of Qbar_j(s', a'), i.e. no optimism (c = 0); [E, K, B] -> [B]."""
    del key
    return jnp.mean(q_next, axis=(0, 1))


_TARGET_REDUCTION = {"max": target_max_of_means, "mean": target_mean_of_means}


def _is_explore() -> jax.Array:
    return jax.lax.axis_index(LEARNER_AXIS) == 1


@dataclasses.dataclass(frozen=True)
class PerLearnerTarget:
    """A target reduction for the fused update: the task learner's on the first `task_samples`
    dropout samples, the explore learner's on the first `explore_samples`, chosen by the learner axis."""

    task: Callable[[jax.Array, jax.Array], jax.Array]
    explore: Callable[[jax.Array, jax.Array], jax.Array]
    task_samples: int
    explore_samples: int

    def __call__(self, q_next: jax.Array, key: jax.Array) -> jax.Array:
        task = self.task(q_next[:, : self.task_samples], key)
        explore = self.explore(q_next[:, : self.explore_samples], key)
        return jnp.where(_is_explore(), explore, task)


@dataclasses.dataclass(frozen=True)
class PerLearnerActor:
    """An actor reduction for the fused update: the task learner's or the explore learner's."""

    task: Callable[[jax.Array], jax.Array]
    explore: Callable[[jax.Array], jax.Array]

    def __call__(self, q: jax.Array) -> jax.Array:
        return jnp.where(_is_explore(), self.explore(q), self.task(q))


@struct.dataclass
class BoxdConfig:
    task: Any  # the base algorithm's config with DroQ critics
    explore: Any  # the same with n critics, k target samples and the max-of-means target


@struct.dataclass
class BoxdState:
    task: Any  # a base-learner state
    explore: Any  # a base-learner state


@struct.dataclass
class FusedBoxdState:
    """BOXD's state under `fuse=True`: both learners as one base state whose leaves carry a leading
    learner axis (0 task, 1 explore) and whose static config is the shared one of `fused_configs`.
    `task` and `explore` read one learner out, with its own config, as `BoxdState` holds it; they index
    the leading axis, so on a state batched over seeds read them under `jax.vmap`."""

    pair: Any

    @property
    def task(self) -> Any:
        return _member(self.pair, 0)

    @property
    def explore(self) -> Any:
        return _member(self.pair, 1)


def boxd_config(base_config: Any, n: int, k: int, dropout: float, explore_actor_reduction: str,
                explore_target_reduction: str = EXPLORE_TARGET_REDUCTION) -> BoxdConfig:
    """The two base configs BOXD runs; `dropout` becomes both learners' `dropout_rate` leaf. The
    reductions are names of `EXPLORE_ACTOR_REDUCTIONS` / `EXPLORE_TARGET_REDUCTIONS` (the learner
    registry checks them)."""
    task = base_config.replace(droq=True, hparams=base_config.hparams.replace(dropout_rate=dropout))
    explore = task.replace(
        num_critics=n,
        target_samples=k,
        target_reduction=_TARGET_REDUCTION[explore_target_reduction],
        actor_reduction=(base_config.actor_reduction if explore_actor_reduction == "base"
                         else _ACTOR_REDUCTION[explore_actor_reduction]),
    )
    return BoxdConfig(task=task, explore=explore)


def fused_configs(task: Any, explore: Any) -> tuple[Any, Any] | None:
    """The task and explore base configs with one static part, so both states stack and one vmapped
    base update serves them; None where their shapes differ (n != the base's critic count)."""
    shared = {
        "target_samples": max(task.target_samples, explore.target_samples),
        "target_reduction": PerLearnerTarget(
            task.target_reduction, explore.target_reduction, task.target_samples, explore.target_samples
        ),
    }
    if task.actor_reduction != explore.actor_reduction:
        shared["actor_reduction"] = PerLearnerActor(task.actor_reduction, explore.actor_reduction)
    task, explore = task.replace(**shared), explore.replace(**shared)
    shapes = lambda c: jax.tree.map(jnp.shape, c)
    same = jax.tree_util.tree_structure(task) == jax.tree_util.tree_structure(explore)
    return (task, explore) if same and shapes(task) == shapes(explore) else None


def make_boxd(
    base: ModuleType,
    n: int = N,
    k: int = K,
    dropout: float = DROPOUT,
    explore_actor_reduction: str = EXPLORE_ACTOR_REDUCTION,
    base_config: Any = None,
    fuse: bool = False,
    explore_target_reduction: str = EXPLORE_TARGET_REDUCTION,
) -> Learner:
    """BOXD over `base` (a module with `init`, `update`, `act`, `default_config`), on the Learner contract.

    `base_config` defaults to `base.default_config()`; settings are validated by `registry.make_learner`.
    `fuse`: one vmapped base update and act for both learners (module docstring); it needs n to equal
    the base's critic count.
    """
    config = boxd_config(
        base.default_config() if base_config is None else base_config, n, k, dropout, explore_actor_reduction,
        explore_target_reduction,
    )
    if fuse and fused_configs(config.task, config.explore) is None:
        raise ValueError(
            f"fuse=True needs both BOXD learners to have the same shapes: the explore learner's n={n} critics "
            f"and the task learner's num_critics={config.task.num_critics} differ; set n={config.task.num_critics} "
            "or fuse=False"
        )
    init, update, act = _dual_functions(base, fuse)
    return Learner(
        name=f"boxd-{base.__name__.rsplit('.', 1)[-1]}",
        config=config,
        init=init,
        update=update,
        act=act,
        dual=True,
        observe=_dual_observe(base) if hasattr(base, "observe") and not fuse else None,
        before_update=_dual_before_update(base) if hasattr(base, "before_update") and not fuse else None,
    )


def dual_act(base: ModuleType) -> Callable:
    """BOXD's unfused dual `act` over `base`: it reads only a state's `task` and `explore`, so any
    two-learner state of that base (DERL's too) acts through it."""
    return _dual_functions(base, False)[2]


@functools.cache
def _dual_observe(base: ModuleType) -> Callable:
    """The base's `observe` hook (types.py) applied to both learners with the same outcome, each
    with its own half of the outcome's key."""

    def observe(state: BoxdState, outcome: Any) -> BoxdState:
        task_key, explore_key = jax.random.split(outcome.key)
        return BoxdState(task=base.observe(state.task, outcome.replace(key=task_key)),
                         explore=base.observe(state.explore, outcome.replace(key=explore_key)))

    return observe


@functools.cache
def _dual_before_update(base: ModuleType) -> Callable:
    """The base's `before_update` hook (types.py) applied to both learners at the same step (BRO's
    resets then re-initialise both at once)."""

    def before_update(state: BoxdState, step: jax.Array, active: jax.Array = True) -> BoxdState:
        return BoxdState(task=base.before_update(state.task, step, active),
                         explore=base.before_update(state.explore, step, active))

    return before_update


def _fuse(task: Any, explore: Any) -> FusedBoxdState:
    """The two learners' base states as one, stacked on a leading learner axis."""
    task_config, explore_config = fused_configs(task.config, explore.config)
    task, explore = task.replace(config=task_config), explore.replace(config=explore_config)
    return FusedBoxdState(pair=jax.tree.map(lambda a, b: jnp.stack([a, b]), task, explore))


def _member(pair: Any, index: int) -> Any:
    """Learner `index` of a fused pair, its config's hooks back to that learner's own (the inverse of `_fuse`)."""
    member = jax.tree.map(lambda x: x[index], pair)
    config, target = member.config, member.config.target_reduction
    changes = {
        "target_samples": (target.task_samples, target.explore_samples)[index],
        "target_reduction": (target.task, target.explore)[index],
    }
    if isinstance(config.actor_reduction, PerLearnerActor):
        changes["actor_reduction"] = (config.actor_reduction.task, config.actor_reduction.explore)[index]
    return member.replace(config=config.replace(**changes))


def dual_metrics(task_metrics: Metrics, explore_metrics: Metrics) -> dict[str, jax.Array]:
    """The task learner's metrics, the explore learner's under `explore/`, and the two compared."""
    metrics = dict(task_metrics)
    metrics.update({f"explore/{name}": value for name, value in explore_metrics.items()})
    metrics["boxd/task_q_mean"] = task_metrics["critic/q_mean"]
    metrics["boxd/explore_q_mean"] = explore_metrics["critic/q_mean"]
    # How much more optimistic the explore target is than the task target on the same batch.
    metrics["boxd/target_gap"] = explore_metrics["critic/target_mean"] - task_metrics["critic/target_mean"]
    return metrics


def _choose(explore: bool | jax.Array, explore_action: jax.Array, task_action: jax.Array) -> jax.Array:
    # A trailing axis so a scalar or per-row choice broadcasts against [..., action_size].
    return jnp.where(jnp.expand_dims(jnp.asarray(explore), -1), explore_action, task_action)


@functools.cache
def _dual_functions(base: ModuleType, fuse: bool = False) -> tuple[Callable, Callable, Callable]:
    """BOXD's init, update and act over `base`. Built once per base module (and `fuse`), so every BOXD
    learner of that base shares the same function objects and jit reuses compiled programs across them
    (n, k and the reductions live in the state's static config, dropout in its leaves)."""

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
        return BoxdState(task=task, explore=explore), dual_metrics(task_metrics, explore_metrics)

    def fused_init(key: jax.Array, obs_size: int, action_size: int, config: BoxdConfig) -> FusedBoxdState:
        """`init`'s two states (same keys, same values), fused."""
        state = init(key, obs_size, action_size, config)
        return _fuse(state.task, state.explore)

    def fused_update(state: FusedBoxdState, batch: Batch, key: jax.Array) -> tuple[FusedBoxdState, Metrics]:
        """`update` as one base update vmapped over both learners, with the same keys."""
        run = jax.vmap(lambda s, k: base.update(s, batch, k), axis_name=LEARNER_AXIS)
        pair, metrics = run(state.pair, jax.random.split(key))
        return FusedBoxdState(pair=pair), dual_metrics(*({n: v[i] for n, v in metrics.items()} for i in (0, 1)))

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
        return _choose(explore, explore_action, task_action)

    def fused_act(
        state: FusedBoxdState,
        obs: jax.Array,
        key: jax.Array,
        deterministic: bool | jax.Array,
        explore: bool | jax.Array = False,
    ) -> jax.Array:
        """`act` as one base act vmapped over both actors, with the same keys."""
        run = jax.vmap(lambda s, k: base.act(s, obs, k, deterministic), axis_name=LEARNER_AXIS)
        actions = run(state.pair, jax.random.split(key))
        return _choose(explore, actions[1], actions[0])

    return (fused_init, fused_update, fused_act) if fuse else (init, update, act)
