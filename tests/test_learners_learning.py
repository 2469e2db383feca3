"""Short learning tests on probe problems whose optimal Q is known (in the spirit of rejax's probes).

Transitions are synthetic and i.i.d. (obs ~ N(0, 1), actions ~ U[-1, 1]), so Q's truth does not depend
on what the policy does:

- terminal probe: every transition terminates with reward 1 - a_0^2, so Q*(s, a) = 1 - a_0^2;
- discount probe: reward 1, never terminated, gamma 0.5, so Q*(s, a) = 1 / (1 - 0.5) = 2 for any
  policy (SAC/REDQ run with a negligible, frozen temperature so the soft value equals the plain one).

Every critic of every learner (BOXD: task and explore) must end near the truth. The shapes are those
of test_learners.py and all settings here are hyperparameter leaves, so in one pytest process the
jitted `update` compiled there is reused here: the loop is in Python on purpose.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import networks as nets, sac, td3
from boxd_mjx.agents.registry import LEARNERS, make_learner
from boxd_mjx.agents.types import Batch
import xla_codegen

OBS, ACT, HIDDEN, BATCH = 3, 2, (16, 16), 8  # as in test_learners.py
JIT_OPTIONS = xla_codegen.JIT_OPTIONS
UPDATES = 1500
TOLERANCE = 0.15  # mean |Q - Q*| over 256 fresh transitions, per critic


@functools.cache
def jit(fn, static_argnums=()):
    return jax.jit(fn, static_argnums=static_argnums, compiler_options=JIT_OPTIONS)


def probe_batch(key: jax.Array, terminal_probe: jax.Array, size: int = BATCH) -> Batch:
    obs_key, action_key, next_key = jax.random.split(key, 3)
    action = jax.random.uniform(action_key, (size, ACT), minval=-1.0, maxval=1.0)
    return Batch(
        obs=jax.random.normal(obs_key, (size, OBS)),
        action=action,
        reward=jnp.where(terminal_probe, 1.0 - action[:, 0] ** 2, 1.0),
        next_obs=jax.random.normal(next_key, (size, OBS)),
        terminated=jnp.where(terminal_probe, 1.0, 0.0) * jnp.ones(size),
    )


probe_batches = jax.vmap(probe_batch, (0, None))  # [updates] keys -> a Batch of [updates, BATCH, ...]


def critic_errors(state, terminal_probe, key):
    """Mean |Q_j - Q*| per critic on fresh transitions: [critics]."""
    batch_key, dropout_key = jax.random.split(key)
    batch = probe_batch(batch_key, terminal_probe, size=256)
    truth = jnp.where(terminal_probe, 1.0 - batch.action[:, 0] ** 2, 2.0)
    base = td3 if isinstance(state, td3.TD3State) else sac
    q = nets.critic_values(base.critic_module(state.config), state.critic.params, batch.obs, batch.action,
                           state.config.hparams.dropout_rate, dropout_key)[:, 0]
    return jnp.mean(jnp.abs(q - truth[None]), axis=1)


@pytest.mark.parametrize("name", [
    # Slow: boxd-redq is the BOXD combinator (learning here over td3 and sac) over redq (learning
    # here alone); its own update compiles, at 10 critics a learner, the largest program of the file.
    pytest.param(name, marks=pytest.mark.slow) if name == "boxd-redq" else name
    for name in LEARNERS
])
@pytest.mark.parametrize("terminal_probe", [True, False], ids=["terminal", "discount"])
def test_q_approaches_the_truth_on_probe_problems(name, terminal_probe):
    extra = {} if "td3" in name else {"init_temperature": 1e-4, "temperature_lr": 0.0}
    learner = make_learner(name, hidden_sizes=HIDDEN, lr=1e-3, gamma=0.5, tau=0.05, **extra)
    init_key, train_key, eval_key = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jit(learner.init, (1, 2))(init_key, OBS, ACT, learner.config)
    flag = jnp.asarray(terminal_probe)
    # Every batch and key up front, as host arrays: the loop then only dispatches the compiled update.
    batch_keys, update_keys = np.asarray(jax.random.split(train_key, (2 * UPDATES))).reshape(2, UPDATES, 2)
    batches = jax.tree.map(np.asarray, jit(probe_batches)(batch_keys, flag))
    update = jit(learner.update)
    for i in range(UPDATES):
        state, _ = update(state, jax.tree.map(lambda x: x[i], batches), update_keys[i])

    states = [state.task, state.explore] if learner.dual else [state]
    errors = np.concatenate([np.asarray(jit(critic_errors)(s, flag, eval_key)) for s in states])
    assert np.all(np.isfinite(errors))
    truth = "1 - a^2" if terminal_probe else "2"
    assert np.all(errors < TOLERANCE), f"Q* = {truth}: mean |Q - Q*| per critic {errors}"
