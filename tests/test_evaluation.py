"""`boxd_mjx.training.scoring`: per-episode success flags and per-seed success rates, on hand-computed cases.

A toy goal task on a line: x starts at 0, each step adds the action, the goal is x = 3 (radius 0.5),
reward 1 and `info["success"]` = 1 while |x - 3| <= 0.5. The "policy" of seed s moves at a fixed
speed, so every episode of a seed is the same and its outcome can be written down.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State

from boxd_mjx.training import scoring


class LineGoal(Env):
    def __init__(self, terminate: bool = False, with_success: bool = True):
        self.terminate = terminate
        self.with_success = with_success

    def reset(self, rng):
        del rng
        zero = jnp.zeros((), jnp.float32)
        info = {"success": zero} if self.with_success else {}
        return State(pipeline_state=None, obs=jnp.zeros((1,)), reward=zero, done=zero, metrics={}, info=info)

    def step(self, state, action):
        obs = state.obs + action
        reached = (jnp.abs(obs[0] - 3.0) <= 0.5).astype(jnp.float32)
        info = {"success": reached} if self.with_success else {}
        done = reached if self.terminate else jnp.zeros(())
        return state.replace(obs=obs, reward=reached, done=done, info=info)

    @property
    def observation_size(self):
        return 1

    @property
    def action_size(self):
        return 1

    @property
    def backend(self):
        return "toy"


def act(learner_state, obs, key, deterministic, explore=False):
    del key, explore
    assert deterministic
    return jnp.broadcast_to(learner_state, obs.shape)


SPEEDS = jnp.array([1.0, 0.4, 0.75])  # three seeds
EPISODES = 4


def _scores(env, horizon):
    evaluate = scoring.make_evaluate_episodes(env, act, EPISODES, horizon)
    keys = jax.random.split(jax.random.PRNGKey(0), SPEEDS.shape[0])
    return evaluate(SPEEDS, keys)


@pytest.mark.parametrize(
    "horizon, terminate, returns, success",
    [
        # speed 1: x = 1, 2, 3, 4, 5; speed 0.4: x never past 2; speed 0.75: x = .75, 1.5, 2.25, 3, 3.75.
        (3, False, [1, 0, 0], [1, 0, 0]),  # seed 0 ends on the goal at step 3
        (4, False, [1, 0, 1], [0, 0, 1]),  # seed 0 passed it (x = 4): the last step decides
        (5, False, [1, 0, 1], [0, 0, 0]),  # seed 2 ends at x = 3.75
        (5, True, [1, 0, 1], [1, 0, 1]),  # episodic: the terminating step is the last live step
    ],
)
def test_success_is_the_last_live_step_flag(horizon, terminate, returns, success):
    scores = _scores(LineGoal(terminate=terminate), horizon)
    assert scores.returns.shape == scores.success.shape == (3, EPISODES)
    np.testing.assert_array_equal(scores.returns, np.repeat(np.array(returns, np.float32)[:, None], EPISODES, 1))
    np.testing.assert_array_equal(scores.success, np.repeat(np.array(success, np.float32)[:, None], EPISODES, 1))
    np.testing.assert_array_equal(scoring.success_rate(scores.success), success)


def test_tasks_without_success_keep_the_returns_contract():
    scores = _scores(LineGoal(with_success=False), 4)
    assert scores.success is None
    returns = scoring.make_evaluate(LineGoal(with_success=False), act, EPISODES, 4)(
        SPEEDS, jax.random.split(jax.random.PRNGKey(0), 3))
    np.testing.assert_array_equal(returns, scores.returns)


def test_success_rate_hand_computed():
    flags = np.array([[1, 0, 1, 1], [0, 0, 0, 0], [1, 1, 1, 1]], np.float32)
    np.testing.assert_allclose(scoring.success_rate(flags), [0.75, 0.0, 1.0])
    with pytest.raises(ValueError, match=r"\[seeds, episodes\]"):
        scoring.success_rate(flags[0])
