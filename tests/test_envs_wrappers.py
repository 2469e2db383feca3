"""envs.wrappers on a tiny pure-JAX env (fast), so every wrapper rule is checked exactly.

The real tasks go through the same wrappers in test_envs_smoke.py.
"""

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from envs import wrappers

OBS_DIM = 3
LIMIT = 5


class CounterEnv(Env):
    """obs = a random initial draw plus the number of steps taken; terminates when told to."""

    def reset(self, rng):
        obs = jax.random.uniform(rng, (OBS_DIM,))
        zero = jnp.zeros(())
        return State(pipeline_state={"t": zero}, obs=obs, reward=zero, done=zero,
                     info={"target": obs[0]})

    def step(self, state, action):
        t = state.pipeline_state["t"] + 1
        return state.replace(pipeline_state={"t": t}, obs=state.obs + 1, reward=jnp.ones(()),
                             done=jnp.asarray(action[0] > 0.5, jnp.float32))

    observation_size = OBS_DIM
    action_size = 1
    backend = "none"


def _rollout(env, state, n, action=0.0):
    step = jax.jit(env.step)
    states = []
    for _ in range(n):
        state = step(state, jnp.full(state.obs.shape[:-1] + (1,), action))
        states.append(state)
    return states


def test_time_limit_truncates_exactly_at_limit():
    env = wrappers.TimeLimit(CounterEnv(), LIMIT)
    states = _rollout(env, jax.jit(env.reset)(jax.random.PRNGKey(0)), LIMIT)
    assert [int(s.info["steps"]) for s in states] == list(range(1, LIMIT + 1))
    assert [float(s.done) for s in states] == [0.0] * (LIMIT - 1) + [1.0]
    assert [float(s.info["truncation"]) for s in states] == [0.0] * (LIMIT - 1) + [1.0]


def test_time_limit_termination_is_not_truncation():
    env = wrappers.TimeLimit(CounterEnv(), 1)
    state = jax.jit(env.step)(env.reset(jax.random.PRNGKey(0)), jnp.ones(1))
    assert float(state.done) == 1.0 and float(state.info["truncation"]) == 0.0


def test_auto_reset_draws_fresh_states_and_keeps_final_obs():
    env = wrappers.wrap(CounterEnv(), episode_length=LIMIT)
    first = jax.jit(env.reset)(jax.random.PRNGKey(0))
    start, starts = first.obs, [first.obs]
    for s in _rollout(env, first, 3 * LIMIT):
        if float(s.done):
            assert int(s.info["steps"]) == 0 and float(s.info["truncation"]) == 1.0
            # The pre-reset observation is the episode's start plus LIMIT steps.
            np.testing.assert_allclose(s.info["final_obs"], start + LIMIT, rtol=1e-6)
            np.testing.assert_allclose(s.info["target"], s.obs[0])  # task variables reset too
            start = s.obs
            starts.append(start)
        else:
            np.testing.assert_array_equal(s.info["final_obs"], s.obs)
    # Every episode starts from a new draw (Brax's AutoResetWrapper would repeat first.obs).
    assert len(starts) == 4
    assert len({tuple(np.asarray(o).round(6)) for o in starts}) == 4


def test_auto_reset_batched_resets_only_done_envs():
    batch = 4
    env = wrappers.wrap(CounterEnv(), episode_length=LIMIT, batched=True)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(1), batch))
    assert state.obs.shape == (batch, OBS_DIM) and state.info["reset_key"].shape == (batch, 2)
    # Envs 0 and 2 are one step from the limit.
    steps = jnp.array([LIMIT - 1, 0, LIMIT - 1, 2], jnp.int32)
    state = state.replace(info=dict(state.info, steps=steps))
    before = state
    after = jax.jit(env.step)(state, jnp.zeros((batch, 1)))
    np.testing.assert_array_equal(after.done, [1, 0, 1, 0])
    np.testing.assert_array_equal(after.info["truncation"], [1, 0, 1, 0])
    np.testing.assert_array_equal(after.info["steps"], [0, 1, 0, 3])
    np.testing.assert_allclose(after.info["final_obs"], before.obs + 1)
    after_obs, before_obs = np.asarray(after.obs), np.asarray(before.obs)
    np.testing.assert_allclose(after_obs[[1, 3]], before_obs[[1, 3]] + 1)
    assert np.all(np.abs(after_obs[[0, 2]] - (before_obs[[0, 2]] + 1)) > 1e-3)
    keys_changed = np.any(after.info["reset_key"] != before.info["reset_key"], axis=-1)
    np.testing.assert_array_equal(keys_changed, [True, False, True, False])


def test_auto_reset_under_outer_vmap():
    """Vmapping the unbatched wrapped env (cond becomes select) gives the same semantics."""
    env = wrappers.wrap(CounterEnv(), episode_length=2)
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    state = jax.vmap(env.reset)(keys)
    step = jax.jit(jax.vmap(env.step))
    s1 = step(state, jnp.zeros((3, 1)))
    s2 = step(s1, jnp.zeros((3, 1)))
    np.testing.assert_array_equal(s2.done, [1, 1, 1])
    assert np.all(np.abs(s2.obs - (state.obs + 2)) > 1e-3)
    np.testing.assert_allclose(s2.info["final_obs"], state.obs + 2)


def test_typed_keys_accepted():
    env = wrappers.wrap(CounterEnv(), episode_length=2)
    state = env.reset(jax.random.key(0))
    assert state.info["reset_key"].dtype == jnp.uint32
