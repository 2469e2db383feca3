"""Smoke test over every available task, through the shipped wrappers on a batch of envs.

Jitted reset and step, shapes and dtypes, no NaN over a random-action rollout, truncation at step
1000, and a fresh initial state on auto-reset. New domains are covered as soon as their file exists.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import parity

AVAILABLE = envs.available_tasks()  # the full-episode check needs point_mass ported
ROLLOUT_STEPS = 20  # random-action steps in the smoke rollout
CHEAPEST_TASK = "point_mass-easy"  # the one task run for a real full 1000-step episode
# CI resets the cheapest task and cheetah (its reset lets the random pose settle for 200 MJX physics
# steps) and runs the wrapped step (rollout, truncation, auto-reset) on the cheapest task. Cheetah's
# wrapped step, whose auto-reset holds that settling reset, is another MJX compile of minutes: -m slow;
# its contacts are checked step by step against dm_control in test_envs_parity.
FAST_DMC_TASKS = (CHEAPEST_TASK, "cheetah-run")


def _random_actions(key, batch, action_size):
    return jax.random.uniform(key, (batch, action_size), minval=-1.0, maxval=1.0)


@pytest.fixture(scope="module")
def reset_states(env_handle):
    cache = {}

    def get(name):
        if name not in cache:
            handle = env_handle(name)
            cache[name] = handle.wrapped_reset(handle.batch_keys(seed=0))
        return cache[name]

    return get


def test_reset(dmc_task, env_handle, reset_states):
    env = env_handle(dmc_task).env
    state = reset_states(dmc_task)
    batch = state.obs.shape[0]
    assert state.obs.shape == (batch, env.observation_size) and state.obs.dtype == jnp.float32
    assert state.reward.shape == state.done.shape == (batch,)
    assert np.all(np.isfinite(state.obs))


@pytest.mark.fast_dmc_tasks(CHEAPEST_TASK)
def test_rollout(dmc_task, env_handle, reset_states):
    handle = env_handle(dmc_task)
    env = handle.env
    state = reset_states(dmc_task)
    batch = state.obs.shape[0]
    keys = jax.random.split(jax.random.PRNGKey(1), ROLLOUT_STEPS)
    for i, key in enumerate(keys):
        state = handle.wrapped_step(state, _random_actions(key, batch, env.action_size))
        assert state.obs.dtype == state.reward.dtype == jnp.float32
        assert np.all(np.isfinite(state.obs)), f"NaN/inf obs at step {i + 1}"
        # Every Control Suite reward lies in [0, 1].
        assert np.all((state.reward >= 0) & (state.reward <= 1 + 1e-6)), f"reward at step {i + 1}"
        assert not np.any(state.done)
    np.testing.assert_array_equal(state.info["steps"], ROLLOUT_STEPS)


@pytest.mark.fast_dmc_tasks(CHEAPEST_TASK)
def test_truncation_at_1000_and_fresh_auto_reset(dmc_task, env_handle, reset_states):
    """Half of the batch is moved to step 998; two steps later exactly those envs truncate and
    restart from fresh initial states, the rest carry on untouched."""
    handle = env_handle(dmc_task)
    first = reset_states(dmc_task)
    batch = first.obs.shape[0]
    near_end = np.arange(batch) % 2 == 0
    steps = jnp.where(near_end, handle.env.episode_length - 2, 0).astype(jnp.int32)
    state = first.replace(info=dict(first.info, steps=steps))
    zeros = jnp.zeros((batch, handle.env.action_size))
    state = handle.wrapped_step(state, zeros)
    assert not np.any(state.done)
    np.testing.assert_array_equal(state.info["steps"], np.where(near_end, 999, 1))
    before = state
    state = handle.wrapped_step(state, zeros)
    np.testing.assert_array_equal(state.done, near_end.astype(np.float32))
    np.testing.assert_array_equal(state.info["truncation"], near_end.astype(np.float32))
    np.testing.assert_array_equal(state.info["steps"], np.where(near_end, 0, 2))
    obs, final_obs = np.asarray(state.obs), np.asarray(state.info["final_obs"])
    np.testing.assert_array_equal(obs[~near_end], final_obs[~near_end])
    # The restarted envs hold new initial states: neither the last obs nor the first reset's.
    assert np.all(np.any(obs[near_end] != final_obs[near_end], axis=-1))
    assert np.all(np.any(obs[near_end] != np.asarray(first.obs)[near_end], axis=-1))
    np.testing.assert_array_equal(state.info["reset_key"][~near_end], before.info["reset_key"][~near_end])


@pytest.mark.skipif(CHEAPEST_TASK not in AVAILABLE, reason="needs point_mass")
def test_full_episode_is_1000_steps(env_handle, reset_states):
    handle = env_handle(CHEAPEST_TASK)
    state = reset_states(CHEAPEST_TASK)
    zeros = jnp.zeros((state.obs.shape[0], handle.env.action_size))
    first_done = None
    for t in range(1, handle.env.episode_length + 1):
        state = handle.wrapped_step(state, zeros)
        if first_done is None and np.any(state.done):
            first_done = t
    assert first_done == 1000 == handle.env.episode_length
    assert np.all(state.done) and np.all(state.info["truncation"] == 1)


# MJX clamps every limited actuator by one rule, so CI checks it on the cheapest task (its step is the
# one test_envs_parity compiles); the other tasks, quadruped's uneven ranges among them, with -m slow.
@pytest.mark.fast_dmc_tasks(CHEAPEST_TASK)
def test_raw_env_actions_are_clipped(dmc_task, env_handle):
    """Out-of-range actions act like the clipped ones (MuJoCo clamps ctrl the same way)."""
    handle = env_handle(dmc_task)
    env = handle.env
    # A dm_control reset as the state (any state shows the clamp): no reset program of its own to
    # compile, and the step is the one test_envs_parity compiles for the same structure of state.
    dm_env = parity.load_dm_control(dmc_task, seed=3)
    dm_env.reset()
    state = envs.from_dm_control(env, dm_env.physics, dm_env.task)
    action = jnp.linspace(-3.0, 3.0, env.action_size)
    # The ctrlrange, not [-1, 1]: quadruped's lift actuators go to 1.1, its yaw ones to 0.8.
    limited = env.mj_model.actuator_ctrllimited.astype(bool)
    low, high = np.where(limited[:, None], env.mj_model.actuator_ctrlrange, [-np.inf, np.inf]).T
    in_range = jnp.clip(action, low, high)
    wild, clipped = handle.step(state, action), handle.step(state, in_range)
    np.testing.assert_array_equal(wild.obs, clipped.obs)
    np.testing.assert_array_equal(wild.pipeline_state.ctrl, in_range)
