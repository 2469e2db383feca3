"""TD3 (Fujimoto et al., 2018) as pure functions on a `flax.struct` state.

One `update(state, batch, key)`:

    a'  = clip(pi_target(s') + clip(N(0, target_noise), -clip, clip), -1, 1)    # target smoothing
    y   = r + gamma * (1 - terminated) * target_reduction(Qbar(s', a'))        # the hook; TD3: min
    critics <- Adam on mean over members and batch of (Q_j(s, a) - y)^2
    every `policy_delay`-th critic step:
        actor   <- Adam on -mean_b actor_reduction(Q(s, pi(s)))                # TD3: first critic
        targets <- polyak(tau), actor target and critic targets both

`act` adds Gaussian noise (`exploration_noise`) to the deterministic action unless `deterministic`.

The target-reduction hook is `config.target_reduction(q_next [E, K, B], key) -> [B]`, applied to the
target critics' values under `config.target_samples` (K) dropout masks each; BOXD's explore learner is
this very module with that field (and the ensemble size, DroQ critics, the actor reduction) swapped.

The delay: the step counter lives in the state, so under vmap over seeds it is a batched value and a
`lax.cond` on it would lower to a select that runs both branches anyway. We therefore compute the
actor step and keep it (and the target update) only where `step % policy_delay == 0`, with `jnp.where`.
Where the caller passes `batch.update_index` (unbatched: the same for every seed, as the trainer knows
it on the CPU), the actor's gradient is computed in a real `lax.cond` on it instead, only on policy
steps (on a GPU a branch would wait for its predicate on the host, so the trainer selects there); the
Adam step and the target update stay selects, whose passes over the parameters fuse. Either way
off-steps leave actor, its Adam moments and both targets bit-for-bit unchanged. `actor/loss` is the
loss of the current actor at every step.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents.types import Batch, Metrics


@struct.dataclass
class TD3Hparams:
    """Per-run numbers: pytree leaves, so one program can vmap over them."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    gamma: float = 0.99
    tau: float = 0.005
    exploration_noise: float = 0.1  # std of the Gaussian added to actions when acting
    target_noise: float = 0.2  # std of the target-policy smoothing noise
    target_noise_clip: float = 0.5
    dropout_rate: float = 0.0  # used only by DroQ critics


@struct.dataclass
class TD3Config:
    """Shapes and structure are static (they are in the treedef); `hparams` holds the leaves."""

    actor_hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=nets.DEFAULT_HIDDEN_SIZES)
    critic_hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=nets.DEFAULT_HIDDEN_SIZES)
    num_critics: int = struct.field(pytree_node=False, default=2)
    droq: bool = struct.field(pytree_node=False, default=False)  # DroQ critics (BOXD) or plain MLPs
    target_samples: int = struct.field(pytree_node=False, default=1)  # dropout masks per critic in y
    target_reduction: Callable[[jax.Array, jax.Array], jax.Array] = struct.field(
        pytree_node=False, default=nets.target_min
    )
    actor_reduction: Callable[[jax.Array], jax.Array] = struct.field(pytree_node=False, default=nets.actor_first)
    policy_delay: int = struct.field(pytree_node=False, default=2)
    hparams: TD3Hparams = struct.field(default_factory=TD3Hparams)


@struct.dataclass
class TD3State:
    actor: nets.Trainable
    critic: nets.Trainable  # stacked ensemble parameters, leading axis num_critics
    target_actor_params: Any
    target_critic_params: Any
    step: jax.Array  # critic updates done so far (int32)
    config: TD3Config  # static fields in the treedef, hparams as float32 leaves
    action_size: int = struct.field(pytree_node=False)


def actor_module(config: TD3Config, action_size: int) -> nets.DeterministicActor:
    return nets.DeterministicActor(action_size=action_size, hidden_sizes=config.actor_hidden_sizes)


def critic_module(config: TD3Config) -> nets.Critic:
    return nets.Critic(hidden_sizes=config.critic_hidden_sizes, droq=config.droq)


def init(key: jax.Array, obs_size: int, action_size: int, config: TD3Config = TD3Config()) -> TD3State:
    actor_key, critic_key = jax.random.split(key)
    actor_params = actor_module(config, action_size).init(actor_key, jnp.zeros((1, obs_size), jnp.float32))
    critic_params = nets.init_critic_ensemble(
        critic_module(config), critic_key, config.num_critics, obs_size, action_size
    )
    return TD3State(
        actor=nets.trainable(actor_params),
        critic=nets.trainable(critic_params),
        target_actor_params=actor_params,
        target_critic_params=critic_params,
        step=jnp.zeros((), jnp.int32),
        config=nets.float32_leaves(config),
        action_size=action_size,
    )


# --- critic target (the hook) ----------------------------------------------------------------------


def next_action(state: TD3State, next_obs: jax.Array, key: jax.Array) -> jax.Array:
    """a' for the target: the target actor's action with clipped Gaussian smoothing noise."""
    hp = state.config.hparams
    action = actor_module(state.config, state.action_size).apply(state.target_actor_params, next_obs)
    noise = hp.target_noise * jax.random.normal(key, action.shape)
    noise = jnp.clip(noise, -hp.target_noise_clip, hp.target_noise_clip)
    return jnp.clip(action + noise, -1.0, 1.0)


def bootstrap_value(state: TD3State, next_obs: jax.Array, next_action: jax.Array, key: jax.Array) -> jax.Array:
    """target_reduction of the target critics at (s', a'), each under `target_samples` masks: [B]."""
    return nets.reduced_target_value(
        critic_module(state.config), state.config, state.target_critic_params, next_obs, next_action, key
    )


def critic_target(state: TD3State, batch: Batch, key: jax.Array) -> jax.Array:
    """y = r + gamma (1 - terminated) V(s'). `key` splits into (action_key, value_key), in that order."""
    action_key, value_key = jax.random.split(key)
    value = bootstrap_value(state, batch.next_obs, next_action(state, batch.next_obs, action_key), value_key)
    return nets.bellman_target(batch, state.config.hparams.gamma, value)


# --- losses ----------------------------------------------------------------------------------------


def critic_loss(
    critic_params: Any, state: TD3State, batch: Batch, target: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """`networks.td_loss` of this learner's critics: the mean squared TD error, and Q."""
    return nets.td_loss(critic_module(state.config), critic_params, batch, target, state.config.hparams.dropout_rate, key)


def actor_loss(actor_params: Any, critic_params: Any, state: TD3State, obs: jax.Array, key: jax.Array) -> jax.Array:
    """-mean_b actor_reduction(Q(s, pi(s))), critics under one dropout mask each."""
    action = actor_module(state.config, state.action_size).apply(actor_params, obs)
    if state.config.actor_reduction is nets.actor_first:
        # Only the first member is read: don't pay for the others.
        critic_params = jax.tree.map(lambda x: x[:1], critic_params)
    q = nets.critic_values(
        critic_module(state.config), critic_params, obs, action, state.config.hparams.dropout_rate, key
    )[:, 0]
    return -jnp.mean(state.config.actor_reduction(q))


# --- update and act --------------------------------------------------------------------------------


def update(state: TD3State, batch: Batch, key: jax.Array) -> tuple[TD3State, Metrics]:
    hp = state.config.hparams
    target_key, critic_key, actor_key = jax.random.split(key, 3)

    target = critic_target(state, batch, target_key)
    (loss, q), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic.params, state, batch, target, critic_key
    )
    critic = nets.adam_step(state.critic, grads, hp.critic_lr)
    step = state.step + 1

    # Delayed policy and target update, selected; with the update index known, the actor's gradient
    # is only computed on policy steps (see the module docstring).
    def actor_gradient():
        return jax.value_and_grad(actor_loss)(state.actor.params, critic.params, state, batch.obs, actor_key)

    def loss_only():
        zeros = jax.tree.map(jnp.zeros_like, state.actor.params)
        return actor_loss(state.actor.params, critic.params, state, batch.obs, actor_key), zeros

    if batch.update_index is None:
        policy_step = step % state.config.policy_delay == 0
        policy_loss, actor_grads = actor_gradient()
    else:
        policy_step = (batch.update_index + 1) % state.config.policy_delay == 0
        policy_loss, actor_grads = jax.lax.cond(policy_step, actor_gradient, loss_only)
    stepped_actor = nets.adam_step(state.actor, actor_grads, hp.actor_lr)
    actor, target_actor_params, target_critic_params = nets.select(
        policy_step,
        (
            stepped_actor,
            nets.polyak(state.target_actor_params, stepped_actor.params, hp.tau),
            nets.polyak(state.target_critic_params, critic.params, hp.tau),
        ),
        (state.actor, state.target_actor_params, state.target_critic_params),
    )

    new_state = state.replace(
        actor=actor,
        critic=critic,
        target_actor_params=target_actor_params,
        target_critic_params=target_critic_params,
        step=step,
    )
    metrics = {
        "critic/loss": loss,
        "critic/q_mean": jnp.mean(q),
        "critic/target_mean": jnp.mean(target),
        "actor/loss": policy_loss,
        "actor/updated": policy_step.astype(jnp.float32),
    }
    return new_state, metrics


def act(
    state: TD3State, obs: jax.Array, key: jax.Array, deterministic: bool | jax.Array, explore: bool | jax.Array = False
) -> jax.Array:
    """pi(obs), plus N(0, exploration_noise) clipped to [-1, 1] unless `deterministic`. `explore` is unused."""
    del explore  # single-policy learner
    action = actor_module(state.config, state.action_size).apply(state.actor.params, obs)
    noisy = jnp.clip(action + state.config.hparams.exploration_noise * jax.random.normal(key, action.shape), -1.0, 1.0)
    return jnp.where(deterministic, action, noisy)


def default_config() -> TD3Config:
    """SPEC §2 defaults: 2 plain critics, 2x256, lr 3e-4, gamma 0.99, tau 0.005, noise 0.1/0.2/0.5, delay 2."""
    return TD3Config()
