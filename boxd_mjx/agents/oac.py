"""OAC, Optimistic Actor-Critic (Ciosek et al., 2019), on SAC.

Training is SAC's, unchanged: the same critic target (min of two critics minus alpha log pi), the same
actor and temperature losses, `sac.update` itself, with the official code's entropy target -|A|
(`TARGET_ENTROPY_PER_ACTION_DIM`; our SAC's is -|A|/2). Only the *acting* action differs. With the
policy's pre-tanh Gaussian N(mu_T, diag(sigma^2)) at the observation:

    Q_UB(a)  = (Q1(s, a) + Q2(s, a)) / 2 + beta_UB * |Q1(s, a) - Q2(s, a)| / 2      (online critics)
    g        = d Q_UB(tanh(u)) / d u  at u = mu_T                                     (pre-tanh gradient)
    mu_C     = sqrt(2 delta) * sigma^2 * g / (sqrt(sum_i g_i^2 sigma_i^2) + 1e-5)
    a        = tanh(mu_T + mu_C + sigma * eps),  eps ~ N(0, I)

mu_C is the maximiser of the linearised Q_UB over means within KL(N(mu, S) || N(mu_T, S)) <= delta,
the official code's `get_optimistic_exploration_action` (microsoft/oac-explore), including its
1e-5 in the denominator. Evaluation (`deterministic`) is SAC's tanh(mu_T). Each row of a batch of
observations gets its own shift: rows are independent, so the gradient of the summed Q_UB is the
per-row gradient.
"""
from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents import sac
from boxd_mjx.agents.types import Batch, Metrics

BETA_UB = 4.66  # the official implementation's value, which the paper uses (App. C)
DELTA = 23.53
# The official SACTrainer's entropy target, -|A| ("heuristic value from Tuomas"; main.py passes none),
# where our SAC's is -|A|/2 (SPEC).
TARGET_ENTROPY_PER_ACTION_DIM = -1.0
# The official code's `10e-6` in the denominator of the shift: it keeps a zero gradient finite.
SHIFT_EPS = 1e-5


@struct.dataclass
class OACHparams:
    """Per-run numbers of the exploration rule: pytree leaves, so they can be swept."""

    beta_ub: float = BETA_UB
    delta: float = DELTA


@struct.dataclass
class OACConfig:
    sac: sac.SACConfig = struct.field(default_factory=sac.SACConfig)
    hparams: OACHparams = struct.field(default_factory=OACHparams)


@struct.dataclass
class OACState:
    """A SAC state and the exploration rule's leaves. `actor` and `critic` read the SAC state's."""

    sac: sac.SACState
    hparams: OACHparams

    @property
    def actor(self) -> nets.Trainable:
        return self.sac.actor

    @property
    def critic(self) -> nets.Trainable:
        return self.sac.critic


def init(key: jax.Array, obs_size: int, action_size: int, config: OACConfig = OACConfig()) -> OACState:
    return OACState(sac=sac.init(key, obs_size, action_size, config.sac), hparams=nets.float32_leaves(config.hparams))


def update(state: OACState, batch: Batch, key: jax.Array) -> tuple[OACState, Metrics]:
    """SAC's update, unchanged."""
    new_sac, metrics = sac.update(state.sac, batch, key)
    return state.replace(sac=new_sac), metrics


def upper_bound(state: OACState, obs: jax.Array, action: jax.Array) -> jax.Array:
    """Q_UB(s, a) = mean(Q1, Q2) + beta_UB |Q1 - Q2| / 2 of the online critics: [...]."""
    s = state.sac
    q = nets.critic_values(sac.critic_module(s.config), s.critic.params, obs, action,
                           s.config.hparams.dropout_rate, jax.random.PRNGKey(0))[:, 0]
    return jnp.mean(q, axis=0) + state.hparams.beta_ub * jnp.abs(q[0] - q[1]) / 2.0


def shifted_mean(state: OACState, obs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(mu_T + mu_C, mu_T, log sigma): the exploration mean in pre-tanh space, the policy's mean and log-std."""
    s = state.sac
    mean, log_std = sac.actor_module(s.config, s.action_size).apply(s.actor.params, obs)
    grad = jax.grad(lambda u: jnp.sum(upper_bound(state, obs, jnp.tanh(u))))(mean)
    variance = jnp.exp(2.0 * log_std)
    norm = jnp.sqrt(jnp.sum(grad**2 * variance, axis=-1, keepdims=True)) + SHIFT_EPS
    shift = jnp.sqrt(2.0 * state.hparams.delta) * variance * grad / norm
    return mean + shift, mean, log_std


def act(
    state: OACState, obs: jax.Array, key: jax.Array, deterministic: bool | jax.Array, explore: bool | jax.Array = False
) -> jax.Array:
    """tanh(mu_T) if `deterministic`, else a sample around the optimistically shifted mean. `explore` is unused."""
    del explore  # single-policy learner
    exploration_mean, mean, log_std = shifted_mean(state, obs)
    sample, _ = nets.tanh_gaussian_sample(exploration_mean, log_std, key)
    return jnp.where(deterministic, jnp.tanh(mean), sample)


def default_config(sac_config: Any = None) -> OACConfig:
    """SAC's defaults (SPEC §2) with the official entropy target -|A|, and the official beta_UB = 4.66,
    delta = 23.53. A given `sac_config` is used as it is."""
    if sac_config is None:
        default = sac.SACConfig()
        sac_config = default.replace(hparams=default.hparams.replace(
            target_entropy_per_action_dim=TARGET_ENTROPY_PER_ACTION_DIM))
    return OACConfig(sac=sac_config)
