"""Shared pieces of the comparison algorithms' tests (OAC, BRO, TOP, DERL): the tiny shapes and jit
options of test_learners.py, its random batches, and the probe problems of test_learners_learning.py
(whose optimal Q is known), so these learners are checked on the same cases as TD3/SAC/REDQ/BOXD."""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from boxd_mjx.agents.registry import make_learner
from boxd_mjx.agents.types import Batch
from boxd_mjx.training.state import StepOutcome

import xla_codegen

OBS, ACT, HIDDEN, BATCH = 3, 2, (16, 16), 8  # as in test_learners.py
JIT_OPTIONS = xla_codegen.JIT_OPTIONS


@functools.cache
def jit(fn, static_argnums=(), as_train_py=False):
    """One jitted wrapper per function: settings that are leaves never recompile. `as_train_py`: XLA:CPU's
    code generation as train.py has it, for bits compared across programs (tests/xla_codegen.py)."""
    return jax.jit(fn, static_argnums=static_argnums,
                   compiler_options=xla_codegen.jit_options(as_train_py))


def init_state(name, key=0, **settings):
    learner = make_learner(name, **settings)
    return learner, jit(learner.init, (1, 2))(jax.random.PRNGKey(key), OBS, ACT, learner.config)


def make_batch(key, size=BATCH, terminated=None):
    obs_key, action_key, reward_key, next_key = jax.random.split(key, 4)
    return Batch(
        obs=jax.random.normal(obs_key, (size, OBS)),
        action=jax.random.uniform(action_key, (size, ACT), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(reward_key, (size,)),
        next_obs=jax.random.normal(next_key, (size, OBS)),
        terminated=jnp.zeros(size) if terminated is None else jnp.asarray(terminated, jnp.float32),
    )


def outcome(step, done=False, episode_return=0.0, key=0):
    """A StepOutcome for calling a learner's `observe` hook directly (no transition: BRO and TOP
    read only the episode, the step and the key)."""
    return StepOutcome(transition=None, episode_done=jnp.asarray(done), episode_return=jnp.float32(episode_return),
                       step=jnp.int32(step), learning=jnp.asarray(True), key=jax.random.PRNGKey(key))


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def flat(tree):
    return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(tree)])


def constant_quantile_critics(params, values):
    """Quantile-critic params for which member j outputs the vector values[j] everywhere: with every
    kernel zero, each LayerNorm sees zeros and gives zeros, so only the final bias is left."""
    zeroed = jax.tree.map(jnp.zeros_like, params)["params"]
    final = max((k for k in zeroed if k.startswith("Dense_")), key=lambda k: int(k.split("_")[1]))
    inner = {k: dict(v) for k, v in zeroed.items()}
    inner[final]["bias"] = jnp.asarray(values, jnp.float32)
    return {"params": inner}


# --- the probe problems (see test_learners_learning.py) -------------------------------------------


def probe_batch(key, terminal_probe, size=BATCH):
    """Terminal probe: reward 1 - a_0^2, always terminated, Q* = 1 - a_0^2. Discount probe: reward 1,
    never terminated, gamma 0.5, Q* = 2 for any policy."""
    obs_key, action_key, next_key = jax.random.split(key, 3)
    action = jax.random.uniform(action_key, (size, ACT), minval=-1.0, maxval=1.0)
    return Batch(
        obs=jax.random.normal(obs_key, (size, OBS)),
        action=action,
        reward=jnp.where(terminal_probe, 1.0 - action[:, 0] ** 2, 1.0),
        next_obs=jax.random.normal(next_key, (size, OBS)),
        terminated=jnp.where(terminal_probe, 1.0, 0.0) * jnp.ones(size),
    )


def probe_truth(batch, terminal_probe):
    return jnp.where(terminal_probe, 1.0 - batch.action[:, 0] ** 2, 2.0)


def train_on_probe(learner, terminal_probe, updates, seed=0):
    """`updates` learner updates on fresh probe batches; returns (state, fresh eval batch)."""
    init_key, train_key, eval_key = jax.random.split(jax.random.PRNGKey(seed), 3)
    state = jit(learner.init, (1, 2))(init_key, OBS, ACT, learner.config)
    flag = jnp.asarray(terminal_probe)
    batch_keys, update_keys = np.asarray(jax.random.split(train_key, 2 * updates)).reshape(2, updates, 2)
    batches = jax.tree.map(np.asarray, jit(jax.vmap(probe_batch, (0, None)))(batch_keys, flag))
    update = jit(learner.update)
    for i in range(updates):
        state, _ = update(state, jax.tree.map(lambda x: x[i], batches), update_keys[i])
    return state, probe_batch(eval_key, flag, size=256)
