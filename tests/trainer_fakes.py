"""Test doubles for the trainer tests: a tiny pure-jnp env (so tests compile in seconds, not the
minutes an MJX step takes on this CPU), a learner wrapper that turns one seed non-finite and a
program that signals this process before a given piece; `run` and `tree_equal` for the tests that
stop, resume and compare runs.

The env goes through the real `envs.wrappers` (time limit, fresh auto-reset, batched), and the
learners are the real registry's, so only the physics is fake.
"""
from __future__ import annotations

import signal

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State
from flax import struct

import envs
from boxd_mjx.agents.types import Learner
from boxd_mjx.training import build, program, trainer
from boxd_mjx.training.config import TrainConfig

import xla_codegen

TEST_JIT_OPTIONS = xla_codegen.JIT_OPTIONS


class PointEnv(Env):
    """A point starting in [-1, 1]^2, pushed by the action (x' = clip(x + STEP a, -2, 2)), with
    reward -mean(x'^2): steer to the origin. Never terminates. Like envs.base.DMCEnv, `step` carries
    `done` through unchanged (the time-limit wrapper sets it)."""

    STEP = 0.2
    LIMIT = 2.0

    def reset(self, rng: jax.Array) -> State:
        position = jax.random.uniform(rng, (2,), minval=-1.0, maxval=1.0)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=position, obs=position, reward=zero, done=zero, metrics={}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        position = jnp.clip(state.pipeline_state + self.STEP * action, -self.LIMIT, self.LIMIT)
        reward = -jnp.mean(position**2)
        return state.replace(pipeline_state=position, obs=position, reward=reward, info=dict(state.info))

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jnp"


def small_config(tmp_path, **overrides) -> TrainConfig:
    values = dict(
        task="point_mass-easy",  # a registered name; the program is built with PointEnv
        algo="td3",
        seeds="0-2",
        steps=120,
        warmup=40,
        buffer_size=64,
        batch_size=8,
        hidden_sizes=(8,),
        eval_every=40,
        eval_episodes=2,
        episode_length=25,
        eval_horizon=10,
        checkpoint_every=40,
        out=str(tmp_path),
        name="run",
        progress=False,
    )
    values.update(overrides)
    return TrainConfig(**values)


def make_parts(config: TrainConfig, learner: Learner | None = None) -> build.Parts:
    """The parts of `config` with PointEnv for the env (the learner is the registry's unless given)."""
    raw = PointEnv()
    env = envs.wrappers.wrap(raw, episode_length=config.episode_length, batched=True)
    return build.build(config, env=env, eval_env=raw, learner=learner)


def make_program(config: TrainConfig, learner: Learner | None = None, as_train_py: bool = False):
    """A fresh TrainProgram for `config` on PointEnv (compiled lazily); with `as_train_py`, with XLA:CPU's
    code generation as train.py has it, for tests that compare bits across programs (tests/xla_codegen.py)."""
    return program.make_train(make_parts(config, learner), compiler_options=xla_codegen.jit_options(as_train_py))


def fresh_state(program, config: TrainConfig):
    """`program`'s initial state with `config`'s warm-up and schedule horizon, as trainer.run sets them
    (a shared program may have been built for a config with other values of these leaves)."""
    return program.initial_state(config)


_PROGRAMS: dict = {}


def shared_program(config: TrainConfig, poison_after: int | None = None, as_train_py: bool = False):
    """One TrainProgram (and its compiled executables) per computation-defining config in this test
    session: tests that differ only in output paths, step budget or resume reuse it.

    With `poison_after`, the learner is `poisoned(...)` and `init` marks no seed; tests set the
    per-seed `poison` leaves themselves."""
    import json

    identity = build.settle(config).identity()
    for name in ("steps", "schedule_steps", "warmup", "checkpoint_every", "keep_checkpoints"):  # leaves or host-side
        identity.pop(name)
    checked = identity.pop("nonfinite") != "off"  # freeze and stop act on the host; off compiles no check
    key = (json.dumps(identity, sort_keys=True), config.devices, poison_after, as_train_py, checked)  # devices: the mesh
    if key not in _PROGRAMS:
        learner = None if poison_after is None else poisoned(real_learner(config), poison_after)
        _PROGRAMS[key] = make_program(config, learner, as_train_py)
    return _PROGRAMS[key]


@struct.dataclass
class PoisonState:
    inner: object
    poison: jax.Array  # [] bool: this seed's updates turn non-finite once inner.step >= poison_after

    @property
    def actor(self):  # what the policy export reads
        return self.inner.actor


def poisoned(learner: Learner, poison_after: int) -> Learner:
    """`learner`, except that seeds whose state has `poison` set produce a NaN loss and NaN critic
    parameters on their update number `poison_after` (counting from 0) and later."""

    def init(key, obs_size, action_size, config):
        return PoisonState(inner=learner.init(key, obs_size, action_size, config), poison=jnp.asarray(False))

    def update(state, batch, key):
        inner, metrics = learner.update(state.inner, batch, key)
        bad = state.poison & (state.inner.step >= poison_after)
        nan_if_bad = lambda x: jnp.where(bad, jnp.nan, x) if jnp.issubdtype(x.dtype, jnp.floating) else x
        inner = inner.replace(critic=jax.tree_util.tree_map(nan_if_bad, inner.critic))
        metrics = dict(metrics, **{"critic/loss": nan_if_bad(metrics["critic/loss"])})
        return state.replace(inner=inner), metrics

    def act(state, obs, key, deterministic, explore=False):
        return learner.act(state.inner, obs, key, deterministic, explore=explore)

    return Learner(name=learner.name, config=learner.config, init=init, update=update, act=act, dual=learner.dual)


def real_learner(config: TrainConfig) -> Learner:
    return build.make_learner(build.settle(config))


def run(config: TrainConfig, logs: list | None = None, fresh: bool = False, **kwargs) -> trainer.RunResult:
    """`trainer.run(config, **kwargs)` on `shared_program` (`fresh`: a program built and compiled anew),
    its log lines appended to `logs` (dropped without)."""
    return trainer.run(config, build=make_program if fresh else shared_program,
                       log=(logs.append if logs is not None else lambda _: None), **kwargs)


def tree_equal(a, b) -> bool:
    """Whether two pytrees have the same structure and bitwise-equal leaves (read back to the host)."""
    la, ta = jax.tree_util.tree_flatten(jax.device_get(a))
    lb, tb = jax.tree_util.tree_flatten(jax.device_get(b))
    return ta == tb and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(la, lb))


class SignalOnPiece:
    """A program whose n-th dispatched piece is preceded by the signal `signum` to this process."""

    def __init__(self, program, n, signum):
        self._program, self._n, self._signum, self.calls = program, n, signum, 0

    def __getattr__(self, name):
        return getattr(self._program, name)

    def compiled(self):
        run_chunk, evaluate = self._program.compiled()

        def counted(state, steps):
            self.calls += 1
            if self.calls == self._n:
                signal.raise_signal(self._signum)
            return run_chunk(state, steps)

        return counted, evaluate
