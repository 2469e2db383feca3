"""Time limit and fresh auto-reset for the DMC ports, batched or not.

- `TimeLimit`: counts control steps in `info["steps"]`; at `episode_length` (1000 for every DMC
  task) it sets `done = 1` and `info["truncation"] = 1`. DMC episodes never terminate, so a done
  from the limit is always a truncation: learners must still bootstrap through it.
- `AutoReset`: when an episode is done it draws a *fresh* initial state from a key carried in
  `info["reset_key"]` (split on every reset), unlike Brax's AutoResetWrapper, which replays the
  first state it cached. The observation before the reset is kept in `info["final_obs"]`, so a
  replay buffer stores the true next observation. The returned state has the new episode's
  pipeline state, obs and task variables, and the finished step's reward, done and the flags in
  `STEP_FLAGS` (`truncation`, and a goal task's `success`).

Both work on a single env and on a batch (inner `Batched`, a `VmapWrapper`; use `wrap(env, batched=True)`).
All three also pass through the env's two-phase step (`step_begin` / `step_end`, below), which lets
the trainer overlap host physics with its update.
On a batch, the reset runs under `lax.cond(any(done))`, so its cost (e.g. cheetah's 200 settling
steps) is only paid on the steps where some episode ends — once every 1000 steps when the batch
runs in lockstep. If the whole wrapped env is itself `vmap`ped from outside, JAX turns that cond
into a select and the reset is computed every step: fold outer batch axes into the env batch instead.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import VmapWrapper
from flax import struct

from envs.base import DEFAULT_EPISODE_LENGTH
from envs.tasksets import TASK_KEY

# Per-step flags in `info` that describe the finished step: after an auto-reset they keep that
# step's value, not the fresh episode's.
STEP_FLAGS: tuple[str, ...] = ("truncation", "success")


@struct.dataclass
class _Stepped:
    """The pending step of an env without a two-phase step: it already ran."""

    state: State


def step_begin(env: Env, state: State, action: jax.Array) -> Any:
    """The first half of `env.step`: `step_end(env, step_begin(env, s, a)) == env.step(s, a)`.

    With the host physics backend the physics of the step runs on host threads between the two
    halves, so the caller can order device work in between (`lax.optimization_barrier`) to overlap
    it. An env with no `step_begin` of its own (every non-DMC env) steps here entirely.

    The lookup is on the class: a Brax `Wrapper` forwards unknown attributes to the env it wraps,
    which would skip the wrapper's own step logic."""
    if _two_phase(env):
        return env.step_begin(state, action)
    return _Stepped(env.step(state, action))


def step_end(env: Env, pending: Any) -> State:
    """The second half of `env.step` (see `step_begin`)."""
    if _two_phase(env):
        return env.step_end(pending)
    return pending.state


def _two_phase(env: Env) -> bool:
    return callable(getattr(type(env), "step_begin", None)) and callable(getattr(type(env), "step_end", None))


class TwoPhase(Wrapper):
    """A wrapper whose step is `_after(inner step)`, so its two halves pass through the inner env's."""

    def step(self, state: State, action: jax.Array) -> State:
        return self._after(self.env.step(state, action))

    def step_begin(self, state: State, action: jax.Array) -> Any:
        return step_begin(self.env, state, action)

    def step_end(self, pending: Any) -> State:
        return self._after(step_end(self.env, pending))

    def _after(self, state: State) -> State:
        raise NotImplementedError


class Batched(VmapWrapper):
    """Brax's VmapWrapper, with the two halves of the step vmapped as well (and a task set's
    `reset_task`, one task per row)."""

    def reset_task(self, rng: jax.Array, task: jax.Array) -> State:
        return jax.vmap(self.env.reset_task)(rng, task)

    def step_begin(self, state: State, action: jax.Array) -> Any:
        return jax.vmap(lambda s, a: step_begin(self.env, s, a))(state, action)

    def step_end(self, pending: Any) -> State:
        return jax.vmap(lambda p: step_end(self.env, p))(pending)


class TimeLimit(TwoPhase):
    """Ends episodes after `episode_length` control steps as a truncation, never a termination."""

    def __init__(self, env: Env, episode_length: int = DEFAULT_EPISODE_LENGTH):
        super().__init__(env)
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.episode_length = int(episode_length)

    def reset(self, rng: jax.Array) -> State:
        return self._started(self.env.reset(rng))

    def reset_task(self, rng: jax.Array, task: jax.Array) -> State:
        return self._started(self.env.reset_task(rng, task))

    @staticmethod
    def _started(state: State) -> State:
        info = dict(state.info)
        info["steps"] = jnp.zeros(state.done.shape, jnp.int32)
        info["truncation"] = jnp.zeros(state.done.shape, jnp.float32)
        return state.replace(info=info)

    def _after(self, state: State) -> State:
        steps = state.info["steps"] + 1
        at_limit = steps >= self.episode_length
        # Brax's rule: a step that both terminates and hits the limit is a termination.
        truncation = jnp.where(at_limit, 1.0 - state.done, 0.0).astype(jnp.float32)
        done = jnp.where(at_limit, 1.0, state.done).astype(jnp.float32)
        info = dict(state.info, steps=steps, truncation=truncation)
        return state.replace(done=done, info=info)


class AutoReset(TwoPhase):
    """Resets done episodes to a freshly sampled initial state (see the module docstring)."""

    def reset(self, rng: jax.Array) -> State:
        return self._first(rng, self.env.reset)

    def reset_task(self, rng: jax.Array, task: jax.Array) -> State:
        """A task set's reset (envs.tasksets): the row keeps `task` over its auto-resets."""
        return self._first(rng, lambda keys: self.env.reset_task(keys, task))

    @staticmethod
    def _first(rng: jax.Array, reset) -> State:
        pairs = _split(_raw_keys(rng))  # (..., 2, 2): one key for this reset, one carried for the next
        state = reset(pairs[..., 0, :])
        info = dict(state.info, reset_key=pairs[..., 1, :], final_obs=state.obs)
        return state.replace(info=info)

    def _after(self, state: State) -> State:
        done = state.done > 0

        def reset_done(state: State) -> State:
            pairs = _split(state.info["reset_key"])
            if TASK_KEY in state.info:  # a task set's row starts its own task again
                fresh = self.env.reset_task(pairs[..., 0, :], state.info[TASK_KEY])
            else:
                fresh = self.env.reset(pairs[..., 0, :])
            info = dict(state.info)
            for key, value in fresh.info.items():
                if key not in STEP_FLAGS:  # the finished step's flags stay visible to the learner
                    info[key] = _select(done, value, info[key])
            info["reset_key"] = _select(done, pairs[..., 1, :], state.info["reset_key"])
            return state.replace(
                pipeline_state=jax.tree.map(
                    lambda a, b: _select(done, a, b), fresh.pipeline_state, state.pipeline_state
                ),
                obs=_select(done, fresh.obs, state.obs),
                info=info,
            )

        final_obs = state.obs
        state = jax.lax.cond(jnp.any(done), reset_done, lambda s: s, state)
        return state.replace(info=dict(state.info, final_obs=final_obs))


def wrap(env: Env, episode_length: int | None = None, batched: bool = False) -> Env:
    """`AutoReset(TimeLimit(env))`, with an inner `VmapWrapper` if `batched`.

    `episode_length` defaults to the task's own (`env.episode_length`: 1000 for every DMC task,
    800 for pointmaze-large), or 1000 for an env without one.
    A batched env takes a batch of keys in `reset` (shape (B, 2)) and actions of shape (B, A).
    """
    if episode_length is None:
        episode_length = getattr(env.unwrapped, "episode_length", DEFAULT_EPISODE_LENGTH)
    if batched:
        env = Batched(env)
    return AutoReset(TimeLimit(env, episode_length))


def _raw_keys(rng: jax.Array) -> jax.Array:
    """uint32 key data, so keys can go through `jnp.where` like any other leaf."""
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        return jax.random.key_data(rng)
    return rng


def _split(keys: jax.Array) -> jax.Array:
    """`jax.random.split(k)` for every raw key in a (..., 2) array: returns (..., 2, 2)."""
    batch_shape = keys.shape[:-1]
    flat = keys.reshape((-1, keys.shape[-1]))
    return jax.vmap(jax.random.split)(flat).reshape(batch_shape + (2, keys.shape[-1]))


def _select(done: jax.Array, if_done: jax.Array, otherwise: jax.Array) -> jax.Array:
    """Per-env choice; `done` has the batch shape, the leaves may have trailing dims."""
    mask = jnp.reshape(done, done.shape + (1,) * (jnp.ndim(otherwise) - done.ndim))
    return jnp.where(mask, if_done, otherwise)
