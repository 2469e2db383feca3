"""BRO (Nauman et al., 2024) and the paper's TOP-like variant of it, as pure functions on a `flax.struct` state.

Read against the official code (naumix/BiggerRegularizedOptimistic, `jaxrl/bro`). One `update`:

    a' ~ pi_c(.|s'),  Z(s') = reduce(Zbar_j(s', a'))                 [B, N] quantiles; the hook (below)
    y  = r + gamma (1 - terminated) (Z(s') - alpha log pi_c(a'|s'))  N target samples per row
    critics  <- AdamW on the sum over critics of the quantile Huber loss (kappa 1) of Z_j(s, a) against y
    target   <- polyak(tau)
    pi_c     <- AdamW on mean [alpha log pi_c(a|s) - mean_i (mean_j Z_ij + beta sd_j Z_ij)],  a ~ pi_c  (new critics)
    pi_o     <- AdamW on mean [-mean_i (mean_j Z_ij + optimism sd_j Z_ij)] + kl_weight mean KL(pi_o || pi_c), a ~ pi_o
    alpha    <- Adam(b1 0.5) on alpha (H - H*)
    optimism <- Adam(b1 0.5) on (optimism - pessimism) (KL/|A| - kl_target)
    kl_weight<- Adam(b1 0.5) on -kl_weight (KL/|A| - kl_target)

with sd_j the population std over the critics (for two critics exactly BRO's |Z_1 - Z_2| / 2) and
beta = -pessimism. pi_o's mean is pi_c's pre-tanh mean plus a learned shift, its std pi_c's times
`std_multiplier` (0.75); optimism and kl_weight are squashed into [e^-10, e^7.5] by BRO's `Adjustment`.
Acting (not deterministic) samples pi_o; evaluation is tanh of pi_c's mean.

- `bro`: BroNet critics (512 wide, 2 residual blocks) and actors (256, 1 block), 100 quantiles,
  pessimism 0, resets at BRO's env steps (`RESET_STEPS`).
- `top` (paper App. C, "TOP-like"): the same with plain MLPs, and beta per episode from TOP's bandit
  over the arms {-1, 0} (`boxd_mjx.agents.bandit`), learning in `observe`, the trainer's per-step hook (types.py).
  The resets of both run in `before_update`, the trainer's pre-update hook.
  With `top_bandit=False` the registry builds it without the bandit (no arms: beta = -pessimism, as in
  BRO's code, which the paper's TOP-like most likely ran).

The hook: `config.target_reduction(q_next [E, K, B, N], key) -> [B, N]` when set (BOXD's explore
learner: max over critics of the mean over dropout samples, per quantile); None is BRO's own rule
above. `config.actor_reduction`, when set, maps the quantile means [E, B] to [B] for pi_c. So
`bro-boxd` is `boxd.make_boxd(bro, ...)`, BOXD's combinator over this module.
"""
from __future__ import annotations

from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import bandit as bandit_lib
from boxd_mjx.agents import networks as nets
from boxd_mjx.agents import sac
from boxd_mjx.agents.types import Batch, Metrics

# BRO's `reset_list` (env steps at which every network and optimiser is re-initialised); its code
# keeps all of them unless updates_per_step == 2, so at UTD 1 all apply.
RESET_STEPS = (15001, 50001, 250001, 500001, 750001, 1000001, 1500001, 2000001)
CRITIC_WIDTH, CRITIC_BLOCKS = 512, 2
ACTOR_WIDTH, ACTOR_BLOCKS = 256, 1
NUM_QUANTILES = 100
KAPPA = 1.0  # the quantile Huber loss's threshold
# BRO's `Adjustment` range for optimism and the KL weight: log value in [-10, 7.5].
LOG_ADJUSTMENT_MIN, LOG_ADJUSTMENT_MAX = -10.0, 7.5


def bronet_sizes(width: int, blocks: int) -> tuple[int, ...]:
    """The hidden sizes of a BroNet of `blocks` residual blocks: the input layer, then two per block."""
    return (width,) * (1 + 2 * blocks)


@struct.dataclass
class BROHparams:
    """Per-run numbers (BRO's `bro_default` config and `BRO.__init__` defaults): pytree leaves."""

    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4
    adjustment_lr: float = 3e-5  # optimism and KL weight
    gamma: float = 0.99
    tau: float = 0.005
    init_temperature: float = 1.0
    target_entropy_per_action_dim: float = -0.5
    init_optimism: float = 1.0
    init_regularizer: float = 0.25  # the KL weight
    pessimism: float = 0.0  # beta = -pessimism in the critic target and pi_c's objective (no bandit)
    kl_target: float = 0.05  # per action dimension
    std_multiplier: float = 0.75
    weight_decay: float = 1e-4  # AdamW (optax.adamw's default)
    dropout_rate: float = 0.0  # used only with DroQ critics (BOXD over BRO)
    bandit_lr: float = bandit_lib.LR  # TOP only
    bandit_decay: float = bandit_lib.DECAY  # TOP only


@struct.dataclass
class BROConfig:
    """Shapes and structure are static; `hparams` holds the leaves."""

    actor_hidden_sizes: tuple[int, ...] = struct.field(pytree_node=False, default=bronet_sizes(ACTOR_WIDTH, ACTOR_BLOCKS))
    critic_hidden_sizes: tuple[int, ...] = struct.field(
        pytree_node=False, default=bronet_sizes(CRITIC_WIDTH, CRITIC_BLOCKS))
    residual: bool = struct.field(pytree_node=False, default=True)  # BroNet (BRO) or plain MLPs (TOP)
    num_quantiles: int = struct.field(pytree_node=False, default=NUM_QUANTILES)
    num_critics: int = struct.field(pytree_node=False, default=2)
    droq: bool = struct.field(pytree_node=False, default=False)
    target_samples: int = struct.field(pytree_node=False, default=1)
    target_reduction: Optional[Callable[[jax.Array, jax.Array], jax.Array]] = struct.field(
        pytree_node=False, default=None)  # None: mean_j + beta sd_j per quantile
    actor_reduction: Optional[Callable[[jax.Array], jax.Array]] = struct.field(pytree_node=False, default=None)
    reset_steps: tuple[int, ...] = struct.field(pytree_node=False, default=RESET_STEPS)
    bandit_arms: tuple[float, ...] = struct.field(pytree_node=False, default=())  # TOP: (-1.0, 0.0)
    bandit_window: int = struct.field(pytree_node=False, default=bandit_lib.WINDOW)
    hparams: BROHparams = struct.field(default_factory=BROHparams)


@struct.dataclass
class BROState:
    actor: nets.Trainable  # pi_c, the conservative actor (evaluation, targets)
    optimistic_actor: nets.Trainable  # pi_o's shift network (acting)
    critic: nets.Trainable  # stacked quantile critics, leading axis num_critics
    target_critic_params: Any
    log_temperature: nets.Trainable
    optimism: nets.Trainable  # the raw parameter of BRO's Adjustment
    regularizer: nets.Trainable  # the same, for the KL weight
    bandit: Optional[bandit_lib.BanditState]  # TOP's; None for BRO
    step: jax.Array  # updates since the last (re)initialisation
    init_key: jax.Array  # the key `init` was given: a scheduled reset redraws the initial networks
    config: BROConfig
    obs_size: int = struct.field(pytree_node=False)
    action_size: int = struct.field(pytree_node=False)


def actor_module(config: BROConfig, action_size: int) -> nets.BroActor:
    return nets.BroActor(action_size=action_size, hidden_sizes=config.actor_hidden_sizes, residual=config.residual)


def shift_module(config: BROConfig, action_size: int) -> nets.OptimisticShift:
    return nets.OptimisticShift(action_size=action_size, hidden_sizes=config.actor_hidden_sizes, residual=config.residual)


def critic_module(config: BROConfig) -> nets.QuantileCritic:
    return nets.QuantileCritic(hidden_sizes=config.critic_hidden_sizes, residual=config.residual,
                               num_quantiles=config.num_quantiles, droq=config.droq)


def adjustment(raw: jax.Array) -> jax.Array:
    """BRO's `Adjustment`: exp of a tanh-squashed log value in [LOG_ADJUSTMENT_MIN, LOG_ADJUSTMENT_MAX]."""
    span = LOG_ADJUSTMENT_MAX - LOG_ADJUSTMENT_MIN
    return jnp.exp(LOG_ADJUSTMENT_MIN + span * 0.5 * (1.0 + jnp.tanh(raw)))


def adjustment_raw(value: jax.Array) -> jax.Array:
    """The raw parameter whose `adjustment` is `value` (BRO's `calculate_init_values`)."""
    span = LOG_ADJUSTMENT_MAX - LOG_ADJUSTMENT_MIN
    return jnp.arctanh((jnp.log(value) - LOG_ADJUSTMENT_MIN) / (span * 0.5) - 1.0)


def init(key: jax.Array, obs_size: int, action_size: int, config: BROConfig = BROConfig()) -> BROState:
    actor_key, shift_key, critic_key, bandit_key = jax.random.split(key, 4)
    config = nets.float32_leaves(config)
    hp = config.hparams
    obs = jnp.zeros((1, obs_size), jnp.float32)
    actor_params = actor_module(config, action_size).init(actor_key, obs)
    shift_params = shift_module(config, action_size).init(shift_key, obs, jnp.zeros((1, action_size), jnp.float32))
    critic_params = nets.init_critic_ensemble(critic_module(config), critic_key, config.num_critics, obs_size, action_size)
    return BROState(
        actor=nets.trainable(actor_params),
        optimistic_actor=nets.trainable(shift_params),
        critic=nets.trainable(critic_params),
        target_critic_params=critic_params,
        log_temperature=nets.trainable_half(jnp.log(hp.init_temperature)),
        optimism=nets.trainable_half(adjustment_raw(hp.init_optimism)),
        regularizer=nets.trainable_half(adjustment_raw(hp.init_regularizer)),
        bandit=bandit_lib.init(bandit_key, len(config.bandit_arms), config.bandit_window) if config.bandit_arms else None,
        step=jnp.zeros((), jnp.int32),
        init_key=key,
        config=config,
        obs_size=obs_size,
        action_size=action_size,
    )


# --- the pieces ------------------------------------------------------------------------------------


def temperature(state: BROState) -> jax.Array:
    return jnp.exp(state.log_temperature.params)


def target_entropy(state: BROState) -> jax.Array:
    return state.config.hparams.target_entropy_per_action_dim * state.action_size


def pessimism(state: BROState) -> jax.Array:
    """BRO: the `pessimism` leaf. TOP: minus the value of the bandit's arm of this episode."""
    if state.bandit is None:
        return state.config.hparams.pessimism
    return -jnp.asarray(state.config.bandit_arms, jnp.float32)[state.bandit.arm]


def critic_spread(z: jax.Array) -> jax.Array:
    """sd_j Z_j, the population std over the leading critic axis (|Z_1 - Z_2| / 2 for two), with
    gradient 0 where the critics agree exactly, as |Z_1 - Z_2|'s is. `jnp.std`'s gradient there is
    0/0 = NaN, and exact float ties occur by chance among the batch x quantile entries."""
    variance = jnp.var(z, axis=0)
    tied = variance == 0.0
    return jnp.where(tied, 0.0, jnp.sqrt(jnp.where(tied, 1.0, variance)))


def mean_plus_spread(z: jax.Array, beta: jax.Array) -> jax.Array:
    """mean_j Z_j + beta sd_j Z_j over the leading critic axis (`critic_spread`)."""
    return jnp.mean(z, axis=0) + beta * critic_spread(z)


def conservative_policy(state: BROState, actor_params: Any, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
    """pi_c's pre-tanh mean and log-std."""
    return actor_module(state.config, state.action_size).apply(actor_params, obs)


def optimistic_policy(state: BROState, shift_params: Any, actor_params: Any, obs: jax.Array):
    """(pi_o's mean, pi_o's log-std, pi_c's mean, pi_c's log-std), all pre-tanh; pi_c held constant."""
    mean_c, log_std_c = jax.lax.stop_gradient(conservative_policy(state, actor_params, obs))
    mean_o = mean_c + shift_module(state.config, state.action_size).apply(shift_params, obs, mean_c)
    return mean_o, log_std_c + jnp.log(state.config.hparams.std_multiplier), mean_c, log_std_c


def bootstrap_value(state: BROState, next_obs: jax.Array, next_action: jax.Array, next_log_prob: jax.Array,
                    key: jax.Array) -> jax.Array:
    """reduce(Zbar(s', a')) - alpha log pi_c(a'|s'): [B, N]. `key`: (dropout_key, reduction_key)."""
    dropout_key, reduction_key = jax.random.split(key)
    q_next = nets.critic_values(critic_module(state.config), state.target_critic_params, next_obs, next_action,
                                state.config.hparams.dropout_rate, dropout_key, state.config.target_samples)
    if state.config.target_reduction is None:
        value = mean_plus_spread(jnp.mean(q_next, axis=1), -pessimism(state))
    else:
        value = state.config.target_reduction(q_next, reduction_key)
    return value - temperature(state) * next_log_prob[:, None]


def critic_target(state: BROState, batch: Batch, key: jax.Array) -> jax.Array:
    """y = r + gamma (1 - terminated) V(s'): [B, N] target samples. `key`: (action_key, value_key)."""
    action_key, value_key = jax.random.split(key)
    mean, log_std = conservative_policy(state, state.actor.params, batch.next_obs)
    action, log_prob = nets.tanh_gaussian_sample(mean, log_std, action_key)
    value = bootstrap_value(state, batch.next_obs, action, log_prob, value_key)
    return nets.bellman_target(batch, state.config.hparams.gamma, value)


def critic_loss(critic_params: Any, state: BROState, batch: Batch, target: jax.Array,
                key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Sum over critics of the quantile Huber loss against `target` [B, N]; and Z [E, B, N]."""
    z = nets.critic_values(critic_module(state.config), critic_params, batch.obs, batch.action,
                           state.config.hparams.dropout_rate, key)[:, 0]
    losses = jax.vmap(lambda member: nets.quantile_huber_loss(member, target, KAPPA))(z)
    return jnp.sum(losses), z


def _objective(state: BROState, z: jax.Array, beta: jax.Array) -> jax.Array:
    """[B]: mean over quantiles of mean_j + beta sd_j, or the configured actor reduction of the quantile means."""
    if state.config.actor_reduction is None:
        return jnp.mean(mean_plus_spread(z, beta), axis=-1)
    return state.config.actor_reduction(jnp.mean(z, axis=-1))


def actor_loss(actor_params: Any, critic_params: Any, state: BROState, obs: jax.Array,
               key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """pi_c: mean_b [alpha log pi_c(a|s) - objective(Z(s, a))], a ~ pi_c; alpha fixed. Aux: log pi_c."""
    action_key, dropout_key = jax.random.split(key)
    mean, log_std = conservative_policy(state, actor_params, obs)
    action, log_prob = nets.tanh_gaussian_sample(mean, log_std, action_key)
    z = nets.critic_values(critic_module(state.config), critic_params, obs, action,
                           state.config.hparams.dropout_rate, dropout_key)[:, 0]
    alpha = jax.lax.stop_gradient(temperature(state))
    return jnp.mean(alpha * log_prob - _objective(state, z, -pessimism(state))), log_prob


def optimistic_actor_loss(shift_params: Any, actor_params: Any, critic_params: Any, state: BROState, obs: jax.Array,
                          key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """pi_o: -mean_b mean_i (mean_j + optimism sd_j) Z(s, a) + kl_weight mean_b KL, a ~ pi_o. Aux: KL [B].

    KL(pi_o || pi_c) of the two pre-tanh diagonal Gaussians in BRO's form, with pi_o's std divided by
    the multiplier (so it is pi_c's, and only the mean shift counts): sum_d (mu_o - mu_c)^2 / (2 sigma_c^2)."""
    action_key, dropout_key = jax.random.split(key)
    hp = state.config.hparams
    mean_o, log_std_o, mean_c, log_std_c = optimistic_policy(state, shift_params, actor_params, obs)
    action, _ = nets.tanh_gaussian_sample(mean_o, log_std_o, action_key)
    z = nets.critic_values(critic_module(state.config), critic_params, obs, action, hp.dropout_rate, dropout_key)[:, 0]
    std_c, std_o = jnp.exp(log_std_c), jnp.exp(log_std_o) / hp.std_multiplier
    kl = jnp.sum(jnp.log(std_c / std_o) + (std_o**2 + (mean_o - mean_c) ** 2) / (2.0 * std_c**2) - 0.5, axis=-1)
    optimism = jax.lax.stop_gradient(adjustment(state.optimism.params))
    kl_weight = jax.lax.stop_gradient(adjustment(state.regularizer.params))
    q_ub = jnp.mean(mean_plus_spread(z, optimism), axis=-1)
    return -jnp.mean(q_ub) + kl_weight * jnp.mean(kl), kl


def optimism_loss(raw: jax.Array, kl_per_dim: jax.Array, kl_target: jax.Array, pessimism_value: jax.Array) -> jax.Array:
    """(optimism - pessimism)(KL/|A| - kl_target): optimism falls while pi_o strays further than the target."""
    return (adjustment(raw) - pessimism_value) * jax.lax.stop_gradient(kl_per_dim - kl_target)


def regularizer_loss(raw: jax.Array, kl_per_dim: jax.Array, kl_target: jax.Array) -> jax.Array:
    """-kl_weight (KL/|A| - kl_target): the weight rises while pi_o strays further than the target."""
    return -adjustment(raw) * jax.lax.stop_gradient(kl_per_dim - kl_target)


# --- update, act and the hooks ---------------------------------------------------------------------


def update(state: BROState, batch: Batch, key: jax.Array) -> tuple[BROState, Metrics]:
    hp = state.config.hparams
    target_key, critic_key, actor_key, optimistic_key = jax.random.split(key, 4)

    target = critic_target(state, batch, target_key)
    (loss, z), critic_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic.params, state, batch, target, critic_key)
    critic = nets.adamw_step(state.critic, critic_grads, hp.critic_lr, hp.weight_decay)

    (policy_loss, log_prob), actor_grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor.params, critic.params, state, batch.obs, actor_key)
    actor = nets.adamw_step(state.actor, actor_grads, hp.actor_lr, hp.weight_decay)

    # pi_o climbs the updated critics around the updated pi_c, as in BRO's `_update`.
    (optimistic_loss, kl), shift_grads = jax.value_and_grad(optimistic_actor_loss, has_aux=True)(
        state.optimistic_actor.params, actor.params, critic.params, state, batch.obs, optimistic_key)
    optimistic_actor = nets.adamw_step(state.optimistic_actor, shift_grads, hp.actor_lr, hp.weight_decay)

    entropy = -jnp.mean(log_prob)
    alpha_loss, alpha_grad = jax.value_and_grad(sac.temperature_loss)(
        state.log_temperature.params, entropy, target_entropy(state))
    kl_per_dim = jnp.mean(kl) / state.action_size
    optimism_grad = jax.grad(optimism_loss)(state.optimism.params, kl_per_dim, hp.kl_target, pessimism(state))
    regularizer_grad = jax.grad(regularizer_loss)(state.regularizer.params, kl_per_dim, hp.kl_target)

    new_state = state.replace(
        actor=actor,
        optimistic_actor=optimistic_actor,
        critic=critic,
        target_critic_params=nets.polyak(state.target_critic_params, critic.params, hp.tau),
        log_temperature=nets.adam_half_step(state.log_temperature, alpha_grad, hp.temperature_lr),
        optimism=nets.adam_half_step(state.optimism, optimism_grad, hp.adjustment_lr),
        regularizer=nets.adam_half_step(state.regularizer, regularizer_grad, hp.adjustment_lr),
        step=state.step + 1,
    )
    metrics = {
        "critic/loss": loss,
        "critic/q_mean": jnp.mean(z),
        "critic/target_mean": jnp.mean(target),
        "actor/loss": policy_loss,
        "actor/entropy": entropy,
        "alpha/value": temperature(state),
        "alpha/loss": alpha_loss,
        "optimistic_actor/loss": optimistic_loss,
        "optimistic_actor/kl_per_dim": kl_per_dim,
        "bro/optimism": adjustment(state.optimism.params),
        "bro/kl_weight": adjustment(state.regularizer.params),
        "bro/pessimism": jnp.asarray(pessimism(state), jnp.float32),
    }
    return new_state, metrics


def act(state: BROState, obs: jax.Array, key: jax.Array, deterministic: bool | jax.Array,
        explore: bool | jax.Array = False) -> jax.Array:
    """tanh of pi_c's mean if `deterministic`, else a sample of pi_o. `explore` is unused."""
    del explore  # BRO's two actors are not a dual learner's: pi_o always acts in training
    mean_o, log_std_o, mean_c, _ = optimistic_policy(state, state.optimistic_actor.params, state.actor.params, obs)
    sample, _ = nets.tanh_gaussian_sample(mean_o, log_std_o, key)
    return jnp.where(deterministic, jnp.tanh(mean_c), sample)


def reset(state: BROState) -> BROState:
    """Every network, target, optimiser moment, temperature, optimism and KL weight re-initialised
    from the state's init key (the same draws as at the start; under a `vmap` the orthogonal
    init's QR may round differently in the last bits), and the update counter zeroed; TOP's bandit
    (an episode-level controller) is kept."""
    fresh = init(state.init_key, state.obs_size, state.action_size, state.config)
    return fresh.replace(bandit=state.bandit)


def reset_due(state: BROState, step: jax.Array) -> jax.Array:
    """[] bool: whether the env step `step` (0-based) is one of BRO's reset steps (1-based)."""
    return jnp.any(jnp.asarray(step) + 1 == jnp.asarray(state.config.reset_steps))


def before_update(state: BROState, step: jax.Array, active: jax.Array = True) -> BROState:
    """The trainer's pre-update hook (types.py): BRO's scheduled reset where due and `active`. As in
    BRO's loop, it lands after the reset step's action and before its update, so that step acts with
    the old actor, its update is the first on the fresh networks, and the evaluation logged at the
    step before scores the networks before the reset. `step` is unbatched, so this stays a branch."""
    return jax.lax.cond(reset_due(state, step), lambda s: nets.select(active, reset(s), s), lambda s: s, state)


def observe(state: BROState, outcome: Any) -> BROState:
    """The trainer's per-step hook (types.py): TOP's bandit learns from a finished episode and draws
    the next arm. `outcome` is a StepOutcome."""
    hp = state.config.hparams
    return state.replace(bandit=bandit_lib.end_episode(state.bandit, outcome.episode_return, outcome.episode_done,
                                                       outcome.key, hp.bandit_lr, hp.bandit_decay))


def needs_observe(config: BROConfig) -> bool:
    """Whether a learner of `config` has a bandit to feed in `observe`."""
    return bool(config.bandit_arms)


def needs_before_update(config: BROConfig) -> bool:
    """Whether a learner of `config` has scheduled resets (`before_update`)."""
    return bool(config.reset_steps)


def default_config() -> BROConfig:
    """BRO's defaults: BroNet 512 x 2 blocks critics, 256 x 1 block actors, 100 quantiles, pessimism 0,
    kl_target 0.05, std multiplier 0.75, AdamW 3e-4 (weight decay 1e-4), resets at `RESET_STEPS`."""
    return BROConfig()


def top_config() -> BROConfig:
    """The paper's TOP-like: BRO without BroNet (plain 2 x 256 MLPs) and beta from TOP's bandit."""
    return BROConfig(actor_hidden_sizes=nets.DEFAULT_HIDDEN_SIZES, critic_hidden_sizes=nets.DEFAULT_HIDDEN_SIZES,
                     residual=False, bandit_arms=bandit_lib.ARMS)
