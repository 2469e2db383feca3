"""SAC (Haarnoja et al., 2018) with a learned temperature, as pure functions on a `flax.struct` state.

One `update(state, batch, key)`, with alpha = exp(log_alpha) read at the start of the step:

    a' ~ pi(.|s'),  V(s') = target_reduction(Qbar(s', a')) - alpha * log pi(a'|s')   # the hook; SAC: min
    y  = r + gamma * (1 - terminated) * V(s')
    critics <- Adam on mean over members and batch of (Q_j(s, a) - y)^2
    actor   <- Adam on mean_b [alpha * log pi(a|s) - actor_reduction(Q(s, a))], a ~ pi(.|s)  (new critics)
    alpha   <- Adam on log_alpha for alpha * (H - H_target), H = -mean log pi(a|s) of the actor step
    targets <- polyak(tau), every step (SAC has no target actor)

The entropy term sits inside the bootstrap, so a terminated transition's target is its reward alone.
H_target = `target_entropy_per_action_dim` * |A|, -|A|/2 by default. The temperature gradient is
alpha * (H - H_target): entropy above target lowers alpha, below raises it.

REDQ is this module with a 10-critic ensemble, a random-subset-min target reduction and a mean actor
reduction (`boxd_mjx.agents.redq`); BOXD's explore learner is this module with the target reduction swapped.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents.types import Batch, Metrics


@struct.dataclass
class SACHparams:
    """Per-run numbers: pytree leaves, so one program can vmap over them."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    init_temperature: float = 1.0
    target_entropy_per_action_dim: float = -0.5  # H_target = this * |A|
    dropout_rate: float = 0.0  # used only by DroQ critics


@struct.dataclass
class SACConfig:
    """Shapes and structure are static (they are in the treedef); `hparams` holds the leaves."""

    actor_hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=nets.DEFAULT_HIDDEN_SIZES)
    critic_hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=nets.DEFAULT_HIDDEN_SIZES)
    num_critics: int = struct.field(pytree_node=False, default=2)
    droq: bool = struct.field(pytree_node=False, default=False)
    target_samples: int = struct.field(pytree_node=False, default=1)
    target_reduction: Callable[[jax.Array, jax.Array], jax.Array] = struct.field(
        pytree_node=False, default=nets.target_min
    )
    actor_reduction: Callable[[jax.Array], jax.Array] = struct.field(pytree_node=False, default=nets.actor_min)
    hparams: SACHparams = struct.field(default_factory=SACHparams)


@struct.dataclass
class SACState:
    actor: nets.Trainable
    critic: nets.Trainable  # stacked ensemble parameters, leading axis num_critics
    target_critic_params: Any
    log_temperature: nets.Trainable  # params: a scalar, log alpha
    step: jax.Array  # updates done so far (int32)
    config: SACConfig
    action_size: int = struct.field(pytree_node=False)


def actor_module(config: SACConfig, action_size: int) -> nets.TanhGaussianActor:
    return nets.TanhGaussianActor(action_size=action_size, hidden_sizes=config.actor_hidden_sizes)


def critic_module(config: SACConfig) -> nets.Critic:
    return nets.Critic(hidden_sizes=config.critic_hidden_sizes, droq=config.droq)


def init(key: jax.Array, obs_size: int, action_size: int, config: SACConfig = SACConfig()) -> SACState:
    actor_key, critic_key = jax.random.split(key)
    config = nets.float32_leaves(config)
    actor_params = actor_module(config, action_size).init(actor_key, jnp.zeros((1, obs_size), jnp.float32))
    critic_params = nets.init_critic_ensemble(
        critic_module(config), critic_key, config.num_critics, obs_size, action_size
    )
    return SACState(
        actor=nets.trainable(actor_params),
        critic=nets.trainable(critic_params),
        target_critic_params=critic_params,
        log_temperature=nets.trainable(jnp.log(config.hparams.init_temperature)),
        step=jnp.zeros((), jnp.int32),
        config=config,
        action_size=action_size,
    )


def temperature(state: SACState) -> jax.Array:
    return jnp.exp(state.log_temperature.params)


def target_entropy(state: SACState) -> jax.Array:
    return state.config.hparams.target_entropy_per_action_dim * state.action_size


def sample_action(state: SACState, actor_params: Any, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """a ~ pi(.|obs) (reparameterised) and log pi(a|obs)."""
    mean, log_std = actor_module(state.config, state.action_size).apply(actor_params, obs)
    return nets.tanh_gaussian_sample(mean, log_std, key)


# --- critic target (the hook) ----------------------------------------------------------------------


def next_action(state: SACState, next_obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """a' ~ pi(.|s') from the current actor, and its log-probability."""
    return sample_action(state, state.actor.params, next_obs, key)


def bootstrap_value(
    state: SACState, next_obs: jax.Array, next_action: jax.Array, next_log_prob: jax.Array, key: jax.Array
) -> jax.Array:
    """target_reduction(Qbar(s', a')) - alpha * log pi(a'|s'): [B]. `key`: (dropout_key, reduction_key)."""
    value = nets.reduced_target_value(
        critic_module(state.config), state.config, state.target_critic_params, next_obs, next_action, key
    )
    return value - temperature(state) * next_log_prob


def critic_target(state: SACState, batch: Batch, key: jax.Array) -> jax.Array:
    """y = r + gamma (1 - terminated) V(s'). `key` splits into (action_key, value_key), in that order."""
    action_key, value_key = jax.random.split(key)
    action, log_prob = next_action(state, batch.next_obs, action_key)
    value = bootstrap_value(state, batch.next_obs, action, log_prob, value_key)
    return nets.bellman_target(batch, state.config.hparams.gamma, value)


# --- losses ----------------------------------------------------------------------------------------


def critic_loss(
    critic_params: Any, state: SACState, batch: Batch, target: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`networks.td_loss` of this learner's critics: the mean squared TD error, and Q."""
    return nets.td_loss(critic_module(state.config), critic_params, batch, target, state.config.hparams.dropout_rate, key)


def actor_loss(
    actor_params: Any, critic_params: Any, state: SACState, obs: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """mean_b [alpha log pi(a|s) - actor_reduction(Q(s, a))], a ~ pi; alpha held fixed. Aux: log pi."""
    action_key, dropout_key = jax.random.split(key)
    action, log_prob = sample_action(state, actor_params, obs, action_key)
    q = nets.critic_values(
        critic_module(state.config), critic_params, obs, action, state.config.hparams.dropout_rate, dropout_key
    )[:, 0]
    alpha = jax.lax.stop_gradient(temperature(state))
    return jnp.mean(alpha * log_prob - state.config.actor_reduction(q)), log_prob


def temperature_loss(log_alpha: jax.Array, entropy: jax.Array, target: jax.Array) -> jax.Array:
    """alpha * (H - H_target) with H held fixed: its log_alpha-gradient has the sign of H - H_target."""
    return jnp.exp(log_alpha) * jax.lax.stop_gradient(entropy - target)


# --- update and act --------------------------------------------------------------------------------


def update(state: SACState, batch: Batch, key: jax.Array) -> tuple[SACState, Metrics]:
    hp = state.config.hparams
    target_key, critic_key, actor_key = jax.random.split(key, 3)

    target = critic_target(state, batch, target_key)
    (loss, q), critic_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic.params, state, batch, target, critic_key
    )
    critic = nets.adam_step(state.critic, critic_grads, hp.critic_lr)

    (policy_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor.params, critic.params, state, batch.obs, actor_key
    )
    actor = nets.adam_step(state.actor, actor_grads, hp.actor_lr)

    entropy = -jnp.mean(log_prob)
    alpha_loss, alpha_grad = jax.value_and_grad(temperature_loss)(
        state.log_temperature.params, entropy, target_entropy(state)
    )
    log_temperature = nets.adam_step(state.log_temperature, alpha_grad, hp.temperature_lr)

    new_state = state.replace(
        actor=actor,
        critic=critic,
        target_critic_params=nets.polyak(state.target_critic_params, critic.params, hp.tau),
        log_temperature=log_temperature,
        step=state.step + 1,
    )
    metrics = {
        "critic/loss": loss,
        "critic/q_mean": jnp.mean(q),
        "critic/target_mean": jnp.mean(target),
        "actor/loss": policy_loss,
        "actor/entropy": entropy,
        "alpha/value": temperature(state),
        "alpha/loss": alpha_loss,
    }
    return new_state, metrics


def act(
    state: SACState, obs: jax.Array, key: jax.Array, deterministic: bool | jax.Array, explore: bool | jax.Array = False
) -> jax.Array:
    """tanh(mean) if `deterministic`, else a sample of the policy. `explore` is unused."""
    del explore  # single-policy learner
    mean, log_std = actor_module(state.config, state.action_size).apply(state.actor.params, obs)
    sample, _ = nets.tanh_gaussian_sample(mean, log_std, key)
    return jnp.where(deterministic, jnp.tanh(mean), sample)


def default_config() -> SACConfig:
    """SPEC §2 defaults: 2 plain critics, 2x256, lr 3e-4, gamma 0.99, tau 0.005, alpha_0 1, H* -|A|/2."""
    return SACConfig()
