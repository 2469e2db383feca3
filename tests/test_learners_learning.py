"""Short learning tests on probe problems whose optimal Q is known (in the spirit of rejax's probes).

Transitions are synthetic and i.i.d. (obs ~ N(0, 1), actions ~ U[-1, 1]), so Q's truth does not depend
on what the policy does:

- terminal probe: every transition terminates with reward 1 - a^2, so Q*(s, a) = 1 - a^2;
- discount probe: reward 1, never terminated, gamma 0.5, so Q*(s, a) = 1 / (1 - 0.5) = 2 for any
  policy (SAC/REDQ run with a negligible, frozen temperature so the soft value equals the plain one).

Both probes run in one program per learner (vmapped over the probe), and every critic of every
learner (BOXD: task and explore) must end near the truth.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx import networks as nets, sac, td3
from boxd_mjx.learners import LEARNERS, make_learner
from boxd_mjx.types import Batch

OBS, ACT, BATCH, UPDATES = 2, 1, 64, 1500
# As in conftest's test_jit: no LLVM optimisation, which cuts CPU compile time severalfold here.
JIT_OPTIONS = {"xla_backend_optimization_level": 0}
TOLERANCE = 0.15  # mean |Q - Q*| over a fresh batch, per critic


def probe_batch(key: jax.Array, terminal_probe: jax.Array) -> Batch:
    obs_key, action_key, next_key = jax.random.split(key, 3)
    action = jax.random.uniform(action_key, (BATCH, ACT), minval=-1.0, maxval=1.0)
    reward = jnp.where(terminal_probe, 1.0 - action[:, 0] ** 2, 1.0)
    return Batch(
        obs=jax.random.normal(obs_key, (BATCH, OBS)),
        action=action,
        reward=reward,
        next_obs=jax.random.normal(next_key, (BATCH, OBS)),
        terminated=jnp.where(terminal_probe, 1.0, 0.0) * jnp.ones(BATCH),
    )


def q_star(batch: Batch, terminal_probe: jax.Array) -> jax.Array:
    return jnp.where(terminal_probe, 1.0 - batch.action[:, 0] ** 2, 2.0)


def critic_errors(learner_state, batch, truth, key):
    base = td3 if isinstance(learner_state, td3.TD3State) else sac
    q = nets.critic_values(base.critic_module(learner_state.config), learner_state.critic.params, batch.obs,
                           batch.action, learner_state.config.hparams.dropout_rate, key)[:, 0]
    return jnp.mean(jnp.abs(q - truth[None]), axis=1)  # [critics]


@pytest.mark.parametrize("name", LEARNERS)
def test_q_approaches_the_truth_on_probe_problems(name):
    extra = {} if "td3" in name else {"init_temperature": 1e-4, "temperature_lr": 0.0}
    learner = make_learner(name, hidden_sizes=(32, 32), lr=1e-3, gamma=0.5, tau=0.05, **extra)

    def run(terminal_probe, key):
        init_key, train_key, eval_key = jax.random.split(key, 3)
        state = learner.init(init_key, OBS, ACT, learner.config)

        def step(state, k):
            batch_key, update_key = jax.random.split(k)
            state, _ = learner.update(state, probe_batch(batch_key, terminal_probe), update_key)
            return state, None

        state, _ = jax.lax.scan(step, state, jax.random.split(train_key, UPDATES))
        batch_key, dropout_key = jax.random.split(eval_key)
        batch = probe_batch(batch_key, terminal_probe)
        truth = q_star(batch, terminal_probe)
        states = [state.task, state.explore] if learner.dual else [state]
        return jnp.concatenate([critic_errors(s, batch, truth, dropout_key) for s in states])

    probes = jnp.array([True, False])
    errors = np.asarray(jax.jit(jax.vmap(run), compiler_options=JIT_OPTIONS)(probes, jax.random.split(jax.random.key(0), 2)))
    assert np.all(np.isfinite(errors))
    assert np.all(errors[0] < TOLERANCE), f"terminal probe, Q* = 1 - a^2: mean |Q - Q*| per critic {errors[0]}"
    assert np.all(errors[1] < TOLERANCE), f"discount probe, Q* = 2: mean |Q - Q*| per critic {errors[1]}"
