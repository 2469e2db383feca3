"""TOP's bandit over optimism arms (Moskovitz et al., 2021), as pure functions on a small pytree.

The official code's `ExpWeights` (tedmoskovitz/TOP, `mujoco/top.py`: arms [-1, 0], lr 0.1, window 5,
decay 0.9, weights initialised at 0, feedback normalised by the window's std). Per episode:

    arm ~ softmax(w)                                      drawn at the episode's start
    f   = R_episode - R_previous_episode                  the feedback, at the episode's end (R_0 = 0)
    f~  = (f - mean(F)) / std(F),  F = the last `window` feedbacks, f included (std only once |F| > 1)
    w[arm] <- decay * w[arm];  w[arm] += lr * f~ / max(exp(w[arm]), 1e-4)      only the pulled arm

Where the window's std is 0 (all feedbacks equal, so f - mean = 0) we divide by 1 instead of by 0,
which the official code would turn into NaN. Everything is a traced array: the bandit runs inside
the compiled training program, one per seed under `vmap`.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

ARMS = (-1.0, 0.0)  # TOP's optimism values beta: -1 pessimistic, 0 neutral
LR = 0.1
WINDOW = 5
DECAY = 0.9
# The official code's floor under exp(w) in the weight step.
MIN_SCALE = 1e-4


@struct.dataclass
class BanditState:
    weights: jax.Array  # [arms] float32, log-weights: P(arm) = softmax(weights)
    arm: jax.Array  # [] int32, the arm of the episode in progress
    recent_feedback: jax.Array  # [window] float32, the newest last
    filled: jax.Array  # [] int32, how many of `recent_feedback` are real feedbacks (<= window)
    previous_return: jax.Array  # [] float32, the last finished episode's return (0 before the first)


def init(key: jax.Array, num_arms: int, window: int = WINDOW) -> BanditState:
    """Weights 0 and the first episode's arm drawn from them (uniformly)."""
    weights = jnp.zeros((num_arms,), jnp.float32)
    return BanditState(
        weights=weights,
        arm=sample_arm(weights, key),
        recent_feedback=jnp.zeros((window,), jnp.float32),
        filled=jnp.zeros((), jnp.int32),
        previous_return=jnp.zeros((), jnp.float32),
    )


def probabilities(state: BanditState) -> jax.Array:
    return jax.nn.softmax(state.weights)


def sample_arm(weights: jax.Array, key: jax.Array) -> jax.Array:
    return jax.random.categorical(key, weights).astype(jnp.int32)


def learn(state: BanditState, feedback: jax.Array, lr: jax.Array, decay: jax.Array) -> BanditState:
    """The weight step of the pulled arm for one feedback (module docstring)."""
    window = state.recent_feedback.shape[0]
    recent = jnp.concatenate([state.recent_feedback[1:], jnp.reshape(feedback, (1,)).astype(jnp.float32)])
    filled = jnp.minimum(state.filled + 1, window)
    real = jnp.arange(window) >= window - filled
    count = filled.astype(jnp.float32)
    mean = jnp.sum(jnp.where(real, recent, 0.0)) / count
    std = jnp.sqrt(jnp.sum(jnp.where(real, (recent - mean) ** 2, 0.0)) / count)
    norm = jnp.where((filled > 1) & (std > 0), std, 1.0)
    normalised = (feedback - mean) / norm
    decayed = state.weights[state.arm] * decay
    new_weight = decayed + lr * normalised / jnp.maximum(jnp.exp(decayed), MIN_SCALE)
    return state.replace(weights=state.weights.at[state.arm].set(new_weight), recent_feedback=recent, filled=filled)


def end_episode(state: BanditState, episode_return: jax.Array, ended: jax.Array, key: jax.Array,
                lr: jax.Array, decay: jax.Array) -> BanditState:
    """Where `ended`: learn from the change of episode return and draw the next episode's arm;
    elsewhere `state` unchanged."""
    episode_return = jnp.asarray(episode_return, jnp.float32)
    learned = learn(state, episode_return - state.previous_return, lr, decay)
    learned = learned.replace(arm=sample_arm(learned.weights, key), previous_return=episode_return)
    return jax.tree.map(lambda new, old: jnp.where(ended, new, old), learned, state)
