"""DERL-like (paper App. C): decoupled exploration and exploitation (Schäfer et al., 2022), adapted
to continuous control with an RND bonus (Burda et al., 2019), over TD3 or SAC.

Two learners of one base algorithm share the replay buffer and BOXD's dual-policy machinery (the
acting schedule of Eq. 9 chooses which actor acts, per step and per seed):

- the *task* learner is the base algorithm unchanged, trained on the extrinsic reward r;
- the *explore* learner is the base algorithm unchanged, trained on r + coef * bonus(s'), the
  normalised RND bonus of the transition's next observation (`boxd_mjx.agents.rnd`), computed and its
  statistics and predictor updated inside `update`, from the minibatch.

Both have the base's plain critics and rules; nothing of the base is re-implemented, and acting is
BOXD's dual `act` over the two base states.
"""
from __future__ import annotations

import functools
from types import ModuleType
from typing import Any, Callable

import jax
from flax import struct

from boxd_mjx.agents import boxd, rnd
from boxd_mjx.agents.types import Batch, Learner, Metrics

COEFS = (0.1, 1.0, 5.0)  # the bonus weights the paper tried (App. C)


@struct.dataclass
class DerlConfig:
    task: Any  # the base algorithm's config
    explore: Any  # the same
    rnd: rnd.RNDConfig


@struct.dataclass
class DerlState:
    task: Any  # a base-learner state
    explore: Any  # a base-learner state
    rnd: rnd.RNDState


def make_derl(base: ModuleType, base_config: Any = None, rnd_config: rnd.RNDConfig = rnd.RNDConfig()) -> Learner:
    """DERL over `base` (a module with `init`, `update`, `act`, `default_config`); settings are
    validated by `learners.make_learner`."""
    base_config = base.default_config() if base_config is None else base_config
    init, update, act = _dual_functions(base)
    return Learner(name=f"derl-{base.__name__.rsplit('.', 1)[-1]}",
                   config=DerlConfig(task=base_config, explore=base_config, rnd=rnd_config),
                   init=init, update=update, act=act, dual=True)


@functools.cache
def _dual_functions(base: ModuleType) -> tuple[Callable, Callable, Callable]:

    def init(key: jax.Array, obs_size: int, action_size: int, config: DerlConfig) -> DerlState:
        task_key, explore_key, rnd_key = jax.random.split(key, 3)
        return DerlState(task=base.init(task_key, obs_size, action_size, config.task),
                         explore=base.init(explore_key, obs_size, action_size, config.explore),
                         rnd=rnd.init(rnd_key, obs_size, config.rnd))

    def update(state: DerlState, batch: Batch, key: jax.Array) -> tuple[DerlState, Metrics]:
        task_key, explore_key = jax.random.split(key)
        rnd_state, bonus, rnd_metrics = rnd.update(state.rnd, batch.next_obs)
        explore_batch = batch.replace(reward=batch.reward + state.rnd.config.hparams.coef * bonus)
        task, task_metrics = base.update(state.task, batch, task_key)
        explore, explore_metrics = base.update(state.explore, explore_batch, explore_key)
        metrics = {**boxd.dual_metrics(task_metrics, explore_metrics), **rnd_metrics}
        return DerlState(task=task, explore=explore, rnd=rnd_state), metrics

    return init, update, boxd.dual_act(base)
