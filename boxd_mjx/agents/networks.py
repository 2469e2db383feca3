"""Function approximators for every learner: actors, critic ensembles, and how their parameters move.

- `DeterministicActor` (TD3): an MLP whose output is squashed by tanh into [-1, 1].
- `TanhGaussianActor` (SAC, REDQ): an MLP giving a Gaussian's mean and clamped log-std; actions are
  tanh of a Gaussian sample, with the change-of-variables correction in the log-probability.
- `Critic`: Q(s, a) as an MLP on [obs, action]. Plain (`droq=False`): Linear -> ReLU per hidden layer.
  DroQ (`droq=True`): Linear -> Dropout(p) -> LayerNorm -> ReLU per hidden layer. The final layer is a
  plain Linear in both.

Critic ensembles are a vmapped init: the parameters of all members carry a leading ensemble axis, so
`critic_values` evaluates every member in one batched matmul per layer. The dropout rate is a traced
argument (a per-run hyperparameter leaf), so dropout masks are drawn here (`dropout_bits`, a
counter-based hash keyed by `jax.random`) instead of by `nn.Dropout`, whose rate is a static module
attribute. The `k` dropout samples of one member
are a vmap over mask noise with the parameters and inputs shared, so they too are one batched pass,
and one random draw serves every member, sample and layer of a pass.

The ensemble reductions at the bottom are the hooks the learners are built on: a *target reduction*
maps the target critics' next-state values `[ensemble, samples, batch]` to a `[batch]` bootstrap value
(TD3/SAC: min; REDQ: min over a random subset; BOXD's explore learner: max over members of the mean
over samples), and an *actor reduction* maps `[ensemble, batch]` to the `[batch]` value an actor
climbs. `Trainable`, `adam_step` and `polyak` are the parameter updates every learner shares; the
learning rate is an argument (a traced leaf) rather than baked into an optax chain, so one program can
vmap over it.
"""
from __future__ import annotations

import functools
from typing import Any, Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

DEFAULT_HIDDEN_SIZES = (256, 256)
# jaxrl's bounds on the log-std: they keep exp(log_std) finite and the policy from collapsing to a point.
LOG_STD_MIN = -10.0
LOG_STD_MAX = 2.0


def orthogonal(scale: float = 1.0) -> Callable[..., jax.Array]:
    """`jax.nn.initializers.orthogonal(scale)`'s matrices, computed without LAPACK.

    The same draw (a Gaussian of shape (max(r, c), min(r, c)) from the same key), orthonormalised
    by Gram-Schmidt with re-orthogonalisation (CGS2) in a loop over the short side. That Q is the
    sign-corrected Householder Q jax returns (both have diag(R) > 0), to float rounding
    (tests/test_networks.py). Why not jax's: on the CPU, jaxlib runs a vmapped QR (critics x seeds)
    as a LAPACK kernel that farms its batch out to XLA's intra-op thread pool and waits; two such
    kernels running at once (BOXD's two learners) hold both threads of a 2-core machine and
    deadlock. Measured with jax 0.10.2 on the 2-core box: a 2-seed BOXD-TD3 init never returned.
    """

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        if len(shape) < 2:
            raise ValueError(f"orthogonal init needs a shape of rank >= 2, got {tuple(shape)}")
        rows, cols = int(np.prod(shape[:-1])), int(shape[-1])
        z = jax.random.normal(key, (max(rows, cols), min(rows, cols)), dtype)
        q = _orthonormal_columns(z)
        q = q.T if rows < cols else q
        return (scale * q).astype(dtype).reshape(shape)

    return init


def _orthonormal_columns(z: jax.Array) -> jax.Array:
    """Q of z = QR (z tall, full column rank) with diag(R) > 0, by CGS2, full float32 matmuls."""
    dot = functools.partial(jnp.dot, precision=jax.lax.Precision.HIGHEST)
    num_cols = z.shape[1]
    columns = jnp.arange(num_cols)

    def add_column(j, q):
        v = jax.lax.dynamic_index_in_dim(z, j, axis=1, keepdims=False)
        earlier = (columns < j).astype(z.dtype)  # q's columns from j on are still zero
        for _ in range(2):  # the second pass removes what rounding left of the first
            v = v - dot(q, earlier * dot(q.T, v))
        return jax.lax.dynamic_update_index_in_dim(q, v / jnp.linalg.norm(v), j, axis=1)

    return jax.lax.fori_loop(0, num_cols, add_column, jnp.zeros_like(z))


def _hidden_init() -> Callable[..., jax.Array]:
    # Orthogonal with gain sqrt(2), the ReLU-preserving init the jaxrl learners the paper follows use.
    return orthogonal(float(np.sqrt(2.0)))


def _output_init() -> Callable[..., jax.Array]:
    return orthogonal(1.0)


def dropout(x: jax.Array, rate: jax.Array, bits: jax.Array) -> jax.Array:
    """Inverted dropout with a traced `rate` in [0, 1): keep a unit iff its uniform uint32 draw
    (`dropout_bits`) is at least rate * 2^32 (probability 1 - rate, to 2^-32) and rescale the kept
    ones by 1 / (1 - rate)."""
    threshold = jnp.floor(jnp.asarray(rate, jnp.float32) * 2.0**32)  # below 2^32 for rate < 1
    keep = bits >= threshold.astype(jnp.uint32)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


def _mix32(x: jax.Array) -> jax.Array:
    """A 32-bit integer hash with full avalanche (Wellons' "lowbias32": xorshift-multiply, 3 rounds)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def dropout_bits(key: jax.Array, shape: Sequence[int]) -> jax.Array:
    """Uniform uint32 draws of `shape` for dropout masks: a counter-based hash of each element's
    index under two 32-bit words drawn from `key` (a key's draws depend on it alone, as with
    `jax.random`). About 30x cheaper than `jax.random`'s threefry on the CPU, which made a fifth to
    a third of BOXD's CPU update (docs/performance.md); the masks' statistics are tested."""
    words = jax.random.bits(key, (2,), jnp.uint32)
    index = jax.lax.iota(jnp.uint32, int(np.prod(shape))).reshape(shape)
    return _mix32(_mix32(index ^ words[0]) + words[1])


class DeterministicActor(nn.Module):
    """a = tanh(MLP(obs)); the TD3 policy."""

    action_size: int
    hidden_sizes: Sequence[int] = DEFAULT_HIDDEN_SIZES

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        x = obs
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=_hidden_init())(x))
        return jnp.tanh(nn.Dense(self.action_size, kernel_init=_output_init())(x))


class TanhGaussianActor(nn.Module):
    """Mean and clamped log-std of the pre-tanh Gaussian; the SAC/REDQ policy."""

    action_size: int
    hidden_sizes: Sequence[int] = DEFAULT_HIDDEN_SIZES

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = obs
        for size in self.hidden_sizes:
            x = nn.relu(nn.Dense(size, kernel_init=_hidden_init())(x))
        mean = nn.Dense(self.action_size, kernel_init=_output_init(), name="mean")(x)
        log_std = nn.Dense(self.action_size, kernel_init=_output_init(), name="log_std")(x)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


def tanh_gaussian_sample(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """A reparameterised sample a = tanh(mean + std * eps) and its log-density (summed over the last axis).

    log pi(a) = log N(u; mean, std) - sum log(1 - tanh(u)^2), with the correction written as
    2 (log 2 - u - softplus(-2u)), which is exact and stays finite where tanh saturates.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    pre_tanh = mean + jnp.exp(log_std) * eps
    gaussian_log_prob = -0.5 * eps**2 - log_std - 0.5 * jnp.log(2.0 * jnp.pi)
    log_det_jacobian = 2.0 * (jnp.log(2.0) - pre_tanh - jax.nn.softplus(-2.0 * pre_tanh))
    return jnp.tanh(pre_tanh), jnp.sum(gaussian_log_prob - log_det_jacobian, axis=-1)


class Critic(nn.Module):
    """Q(s, a) -> [...]; with `droq`, Linear -> Dropout -> LayerNorm -> ReLU per hidden layer.

    `dropout_noise` holds uniform uint32 draws (`dropout_bits`) of shape [..., sum(hidden_sizes)], one per hidden unit and
    row; layer l reads its own slice, so one random call serves every layer. `None` turns dropout off
    (only for inspection: every training pass, target included, passes noise).
    """

    hidden_sizes: Sequence[int] = DEFAULT_HIDDEN_SIZES
    droq: bool = False

    @nn.compact
    def __call__(
        self,
        obs: jax.Array,
        action: jax.Array,
        dropout_rate: jax.Array | float = 0.0,
        dropout_noise: jax.Array | None = None,
    ) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        offset = 0
        for size in self.hidden_sizes:
            x = nn.Dense(size, kernel_init=_hidden_init())(x)
            if self.droq:
                if dropout_noise is not None:
                    x = dropout(x, dropout_rate, dropout_noise[..., offset : offset + size])
                x = nn.LayerNorm()(x)
            offset += size
            x = nn.relu(x)
        return nn.Dense(1, kernel_init=_output_init())(x)[..., 0]


def init_critic_ensemble(
    critic: Critic, key: jax.Array, num_critics: int, obs_size: int, action_size: int
) -> Any:
    """Parameters of `num_critics` independently initialised critics, stacked on a leading axis."""
    obs = jnp.zeros((1, obs_size), jnp.float32)
    action = jnp.zeros((1, action_size), jnp.float32)
    return jax.vmap(lambda k: critic.init(k, obs, action))(jax.random.split(key, num_critics))


def td_loss(
    critic: Critic, params: Any, batch: Any, target: jax.Array, dropout_rate: jax.Array | float, key: jax.Array,
) -> tuple[jax.Array, jax.Array]:
    """Mean over members and batch of (Q_j(s, a) - y)^2, one fresh dropout mask per member; and Q
    [ensemble, batch]. The critic loss of every base learner (TD3, SAC, REDQ)."""
    q = critic_values(critic, params, batch.obs, batch.action, dropout_rate, key)[:, 0]
    return jnp.mean((q - target[None]) ** 2), q


def reduced_target_value(
    critic: Critic, config: Any, target_params: Any, next_obs: jax.Array, next_action: jax.Array, key: jax.Array
) -> jax.Array:
    """`config.target_reduction` of the target critics at (s', a'), each under `config.target_samples`
    dropout masks: [B]. `key` splits into (dropout_key, reduction_key), in that order."""
    dropout_key, reduction_key = jax.random.split(key)
    q_next = critic_values(
        critic, target_params, next_obs, next_action, config.hparams.dropout_rate, dropout_key, config.target_samples
    )
    return config.target_reduction(q_next, reduction_key)


def bellman_target(batch: Any, gamma: jax.Array, value: jax.Array) -> jax.Array:
    """y = r + gamma (1 - terminated) V(s'), held constant; `value` is [B] or [B, samples]."""
    def per_row(x: jax.Array) -> jax.Array:
        return x.reshape(x.shape + (1,) * (value.ndim - 1))

    target = per_row(batch.reward) + gamma * per_row(1.0 - batch.terminated) * value
    return jax.lax.stop_gradient(target)


def ensemble_size(params: Any) -> int:
    """The leading (ensemble) axis length of stacked critic parameters."""
    return jax.tree_util.tree_leaves(params)[0].shape[0]


def critic_values(
    critic: Critic,
    params: Any,
    obs: jax.Array,
    action: jax.Array,
    dropout_rate: jax.Array | float,
    key: jax.Array,
    num_samples: int = 1,
) -> jax.Array:
    """Q of every member under `num_samples` independent dropout masks each: [ensemble, samples, batch].

    The ensemble is a vmap over stacked parameters (one batched matmul per layer); the samples are a
    vmap over mask noise with parameters and inputs shared, so the first matmul is computed once and
    the rest are batched over samples. All masks of the call (every member, sample, row and layer) come
    from one `dropout_bits` draw. A plain critic has no randomness: its value is computed once per member
    and repeated over samples.
    """
    if not critic.droq:
        q = jax.vmap(lambda p: critic.apply(p, obs, action))(params)
        return jnp.broadcast_to(q[:, None], (q.shape[0], num_samples) + q.shape[1:])
    rows = jnp.broadcast_shapes(obs.shape[:-1], action.shape[:-1])
    noise = dropout_bits(key, (ensemble_size(params), num_samples) + rows + (sum(critic.hidden_sizes),))

    def member(member_params, member_noise):
        return jax.vmap(lambda n: critic.apply(member_params, obs, action, dropout_rate, n))(member_noise)

    return jax.vmap(member)(params, noise)


# ---------------------------------------------------------------------------------------------------
# Ensemble reductions: the hooks. Target reductions take (q_next [E, K, B], key) -> [B]; actor
# reductions take q [E, B] -> [B]. Module-level functions (or frozen dataclasses) so that configs
# holding them compare equal and never trigger a recompile.


def target_min(q_next: jax.Array, key: jax.Array) -> jax.Array:
    """TD3/SAC target: min over members of each member's mean over dropout samples (K = 1: its value)."""
    del key  # deterministic reduction; the key is part of the hook signature for REDQ's subset
    return jnp.min(jnp.mean(q_next, axis=1), axis=0)


def actor_first(q: jax.Array) -> jax.Array:
    """TD3's actor objective: the first critic only (Fujimoto et al.)."""
    return q[0]


def actor_min(q: jax.Array) -> jax.Array:
    """SAC's actor objective: min over members."""
    return jnp.min(q, axis=0)


def actor_mean(q: jax.Array) -> jax.Array:
    """REDQ's actor objective: mean over all members."""
    return jnp.mean(q, axis=0)


def actor_max(q: jax.Array) -> jax.Array:
    """An optimistic actor objective (BOXD ablation): max over members."""
    return jnp.max(q, axis=0)


# ---------------------------------------------------------------------------------------------------
# Parameter updates shared by every learner.


@struct.dataclass
class Trainable:
    """Parameters and their Adam moments."""

    params: Any
    opt_state: optax.ScaleByAdamState


_ADAM = optax.scale_by_adam()  # b1 0.9, b2 0.999, eps 1e-8: Adam's (and jaxrl's) defaults


def trainable(params: Any) -> Trainable:
    return Trainable(params=params, opt_state=_ADAM.init(params))


def adam_step(state: Trainable, grads: Any, learning_rate: jax.Array) -> Trainable:
    """One Adam step with a traced learning rate (so runs may differ in it under vmap)."""
    return _descend(_ADAM, state, grads, learning_rate)


def _descend(adam: optax.GradientTransformation, state: Trainable, grads: Any, learning_rate: jax.Array) -> Trainable:
    """p <- p - learning_rate * `adam`'s direction, its moments advanced."""
    direction, opt_state = adam.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, d: p - learning_rate * d, state.params, direction)
    return Trainable(params=params, opt_state=opt_state)


def polyak(target: Any, online: Any, tau: jax.Array) -> Any:
    """target <- tau * online + (1 - tau) * target."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)


def select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Leafwise `where(mask, on_true, on_false)` over two pytrees of one structure. `mask` covers the
    leading axes of `on_false`'s leaves (a scalar: all of a leaf; [S]: its rows, e.g. seeds), which
    may have trailing axes; `on_true`'s leaves may lack the masked axes (they broadcast)."""
    expand = lambda leaf: jnp.reshape(mask, jnp.shape(mask) + (1,) * (jnp.ndim(leaf) - jnp.ndim(mask)))
    return jax.tree.map(lambda a, b: jnp.where(expand(b), a, b), on_true, on_false)


def float32_leaves(tree: Any) -> Any:
    """Every leaf as a float32 array, so hyperparameter leaves have one dtype whether or not traced."""
    return jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), tree)


# ---------------------------------------------------------------------------------------------------
# BRO's networks (Nauman et al., 2024; naumix/BiggerRegularizedOptimistic), also TOP's with plain MLPs.
# Every kernel is orthogonal with gain sqrt(2) (BRO's `default_init`) except the log-std head's (gain 1)
# and the optimistic shift's (gain 0.01, no bias); biases start at zero.


def _trunk(x: jax.Array, hidden_sizes: Sequence[int], residual: bool, droq: bool,
           dropout_rate: jax.Array | float, dropout_noise: jax.Array | None) -> jax.Array:
    """The body of a BRO network, called inside a compact module.

    residual (BroNet): Dense -> LayerNorm -> ReLU, then one residual block per following pair of sizes,
    x + LN(Dense(ReLU(LN(Dense(x))))); `hidden_sizes` is (width,) * (1 + 2 * blocks).
    plain (TOP): Dense -> ReLU per size. With `droq`, dropout follows every Dense (before its LayerNorm;
    plain layers then gain DroQ's LayerNorm), reading its slice of `dropout_noise` as `Critic` does.
    """
    offset = 0

    def dense(x, size):
        nonlocal offset
        x = nn.Dense(size, kernel_init=_hidden_init())(x)
        if droq and dropout_noise is not None:
            x = dropout(x, dropout_rate, dropout_noise[..., offset : offset + size])
        offset += size
        return x

    if not residual:
        for size in hidden_sizes:
            x = dense(x, size)
            x = nn.LayerNorm()(x) if droq else x
            x = nn.relu(x)
        return x
    x = nn.relu(nn.LayerNorm()(dense(x, hidden_sizes[0])))
    for first, second in zip(hidden_sizes[1::2], hidden_sizes[2::2]):
        branch = nn.relu(nn.LayerNorm()(dense(x, first)))
        x = x + nn.LayerNorm()(dense(branch, second))
    return x


class QuantileCritic(nn.Module):
    """`num_quantiles` quantiles of Z(s, a) -> [..., num_quantiles]; BroNet (`residual`) or a plain MLP.
    Same call signature as `Critic`, so `critic_values` and `init_critic_ensemble` serve it."""

    hidden_sizes: Sequence[int] = (512,) * 5
    residual: bool = True
    num_quantiles: int = 100
    droq: bool = False

    @nn.compact
    def __call__(self, obs, action, dropout_rate=0.0, dropout_noise=None) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        x = _trunk(x, self.hidden_sizes, self.residual, self.droq, dropout_rate, dropout_noise)
        return nn.Dense(self.num_quantiles, kernel_init=_hidden_init())(x)


class BroActor(nn.Module):
    """BRO's conservative actor: the pre-tanh Gaussian's mean and log-std, the log-std squashed
    smoothly into [LOG_STD_MIN, LOG_STD_MAX] by a tanh (BRO's `NormalTanhPolicy`)."""

    action_size: int
    hidden_sizes: Sequence[int] = (256,) * 3
    residual: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = _trunk(obs, self.hidden_sizes, self.residual, False, 0.0, None)
        mean = nn.Dense(self.action_size, kernel_init=_hidden_init(), name="mean")(x)
        raw = nn.Dense(self.action_size, kernel_init=orthogonal(1.0), name="log_std")(x)
        return mean, LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * 0.5 * (1.0 + jnp.tanh(raw))


class OptimisticShift(nn.Module):
    """BRO's optimistic actor: a shift of the conservative mean from [obs, conservative mean]
    (BRO's `DualTanhPolicy`); its std is the conservative std times a fixed multiplier."""

    action_size: int
    hidden_sizes: Sequence[int] = (256,) * 3
    residual: bool = True

    @nn.compact
    def __call__(self, obs: jax.Array, conservative_mean: jax.Array) -> jax.Array:
        x = _trunk(jnp.concatenate([obs, conservative_mean], axis=-1), self.hidden_sizes, self.residual, False, 0.0, None)
        return nn.Dense(self.action_size, kernel_init=orthogonal(0.01), use_bias=False)(x)


def quantile_midpoints(num_quantiles: int) -> jax.Array:
    """tau_i = (2i + 1) / (2N), i = 0..N-1: the quantile fractions the N outputs estimate."""
    return (jnp.arange(num_quantiles, dtype=jnp.float32) + 0.5) / num_quantiles


def quantile_huber_loss(quantiles: jax.Array, target: jax.Array, kappa: float = 1.0) -> jax.Array:
    """The quantile Huber loss of predicted quantiles [B, N] against target samples [B, M] (QR-DQN):
    mean over rows and targets j of sum over quantiles i of |tau_i - 1{u_ij < 0}| Huber_kappa(u_ij) / kappa,
    u_ij = target_j - quantile_i. BRO's `calculate_quantile_huber_loss` (sum over i, mean over the rest)."""
    td = target[:, None, :] - quantiles[:, :, None]  # [B, N, M]
    huber = jnp.where(jnp.abs(td) <= kappa, 0.5 * td**2, kappa * (jnp.abs(td) - 0.5 * kappa))
    taus = quantile_midpoints(quantiles.shape[-1])[None, :, None]
    weight = jnp.abs(taus - jax.lax.stop_gradient((td < 0).astype(td.dtype)))
    return jnp.mean(jnp.sum(weight * huber / kappa, axis=1))


_ADAM_HALF = optax.scale_by_adam(b1=0.5)  # BRO's temperature and adjustment optimisers: Adam, b1 0.5


def trainable_half(params: Any) -> Trainable:
    """`trainable` for `adam_half_step` (the same moments; the b1 lives in the step)."""
    return Trainable(params=params, opt_state=_ADAM_HALF.init(params))


def adam_half_step(state: Trainable, grads: Any, learning_rate: jax.Array) -> Trainable:
    """One Adam step with b1 = 0.5 (b2 0.999, eps 1e-8) and a traced learning rate."""
    return _descend(_ADAM_HALF, state, grads, learning_rate)


def adamw_step(state: Trainable, grads: Any, learning_rate: jax.Array, weight_decay: jax.Array) -> Trainable:
    """One AdamW step, optax.adamw's: p <- p - lr (adam_direction + weight_decay p), every parameter decayed."""
    direction, opt_state = _ADAM.update(grads, state.opt_state, state.params)
    params = jax.tree.map(lambda p, d: p - learning_rate * (d + weight_decay * p), state.params, direction)
    return Trainable(params=params, opt_state=opt_state)
