"""Random Network Distillation (Burda et al., 2019) as an intrinsic bonus for off-policy learners.

A fixed, randomly initialised target network f and a predictor f^ trained to match it on the
observations the agent visits; the bonus of a transition is the predictor's error on its next
observation, which falls where the agent has been often:

    x      = clip((s' - mean_obs) / sqrt(var_obs), -5, 5)           RND's observation whitening
    b_raw  = mean_d (f^(x) - f(x))_d^2                               per row
    bonus  = b_raw / sqrt(var_bonus)                                 RND's reward normalisation (no mean shift)
    f^     <- Adam on mean_b b_raw

The running mean and variance (of observations per dimension, and of the raw bonus) are Chan et
al.'s parallel merge of the batch into the running moments, starting from count 1e-4, mean 0,
variance 1, as RND's `RunningMeanStd`. Off-policy there are no rollouts to take them from, so they
are updated from each minibatch's next observations: a uniform sample of the replay buffer, that
is, of the states visited so far. RND divides by the std of the discounted intrinsic *return*;
minibatch transitions are not trajectories, so we divide by the std of the bonus itself.
"""
from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from boxd_mjx.agents import networks as nets

HIDDEN_SIZES = (256, 256)
EMBEDDING_SIZE = 128
OBS_CLIP = 5.0  # RND clips whitened observations to [-5, 5]
INITIAL_COUNT = 1e-4  # RND's RunningMeanStd epsilon
VARIANCE_EPS = 1e-8


class Embedding(nn.Module):
    """The target / predictor network: an MLP from whitened observations to an embedding."""

    hidden_sizes: tuple[int, ...] = HIDDEN_SIZES
    embedding_size: int = EMBEDDING_SIZE

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=nets.orthogonal(float(np.sqrt(2.0))))(x))
        return nn.Dense(self.embedding_size, kernel_init=nets.orthogonal(1.0))(x)


@struct.dataclass
class RunningMoments:
    count: jax.Array  # [] float32
    mean: jax.Array  # [...]
    var: jax.Array  # [...]


def init_moments(shape: tuple[int, ...]) -> RunningMoments:
    return RunningMoments(count=jnp.float32(INITIAL_COUNT), mean=jnp.zeros(shape, jnp.float32),
                          var=jnp.ones(shape, jnp.float32))


def merge(moments: RunningMoments, batch: jax.Array) -> RunningMoments:
    """The moments of everything seen and the rows of `batch` (Chan et al.'s pairwise update)."""
    batch_count = jnp.float32(batch.shape[0])
    batch_mean, batch_var = jnp.mean(batch, axis=0), jnp.var(batch, axis=0)
    total = moments.count + batch_count
    delta = batch_mean - moments.mean
    mean = moments.mean + delta * batch_count / total
    m2 = moments.var * moments.count + batch_var * batch_count + delta**2 * moments.count * batch_count / total
    return RunningMoments(count=total, mean=mean, var=m2 / total)


@struct.dataclass
class RNDHparams:
    lr: float = 3e-4
    coef: float = 1.0  # the bonus's weight in the explore learner's reward


@struct.dataclass
class RNDConfig:
    hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=HIDDEN_SIZES)
    embedding_size: int = struct.field(pytree_node=False, default=EMBEDDING_SIZE)
    hparams: RNDHparams = struct.field(default_factory=RNDHparams)


@struct.dataclass
class RNDState:
    predictor: nets.Trainable
    target_params: Any  # fixed
    obs_moments: RunningMoments
    bonus_moments: RunningMoments
    config: RNDConfig


def module(config: RNDConfig) -> Embedding:
    return Embedding(hidden_sizes=config.hidden_sizes, embedding_size=config.embedding_size)


def init(key: jax.Array, obs_size: int, config: RNDConfig = RNDConfig()) -> RNDState:
    predictor_key, target_key = jax.random.split(key)
    obs = jnp.zeros((1, obs_size), jnp.float32)
    return RNDState(
        predictor=nets.trainable(module(config).init(predictor_key, obs)),
        target_params=module(config).init(target_key, obs),
        obs_moments=init_moments((obs_size,)),
        bonus_moments=init_moments(()),
        config=nets.float32_leaves(config),
    )


def whiten(moments: RunningMoments, obs: jax.Array) -> jax.Array:
    return jnp.clip((obs - moments.mean) / jnp.sqrt(moments.var + VARIANCE_EPS), -OBS_CLIP, OBS_CLIP)


def raw_bonus(predictor_params: Any, state: RNDState, obs: jax.Array) -> jax.Array:
    """mean_d (f^(x) - f(x))^2 of whitened `obs`: [B]."""
    x = whiten(state.obs_moments, obs)
    error = module(state.config).apply(predictor_params, x) - module(state.config).apply(state.target_params, x)
    return jnp.mean(error**2, axis=-1)


def bonus(state: RNDState, obs: jax.Array) -> jax.Array:
    """The normalised bonus of `obs` under the current statistics: [B]."""
    return raw_bonus(state.predictor.params, state, obs) / jnp.sqrt(state.bonus_moments.var + VARIANCE_EPS)


def update(state: RNDState, next_obs: jax.Array) -> tuple[RNDState, jax.Array, dict[str, jax.Array]]:
    """Fold `next_obs` into the observation statistics, compute its bonus, fold that into the bonus
    statistics, and take one predictor step. Returns (state, normalised bonus [B], metrics)."""
    state = state.replace(obs_moments=merge(state.obs_moments, next_obs))
    loss, grads = jax.value_and_grad(lambda p: jnp.mean(raw_bonus(p, state, next_obs)))(state.predictor.params)
    raw = jax.lax.stop_gradient(raw_bonus(state.predictor.params, state, next_obs))
    state = state.replace(bonus_moments=merge(state.bonus_moments, raw))
    normalised = raw / jnp.sqrt(state.bonus_moments.var + VARIANCE_EPS)
    state = state.replace(predictor=nets.adam_step(state.predictor, grads, state.config.hparams.lr))
    return state, normalised, {"rnd/loss": loss, "rnd/bonus_mean": jnp.mean(normalised)}
