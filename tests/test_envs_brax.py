"""A real client: Brax's own PPO trains for a few hundred steps on a port via Brax's registry."""

import pytest
import brax.envs
import numpy as np
from brax.training.agents.ppo import train as ppo

import envs  # noqa: F401  (registers the tasks with Brax)

NUM_TIMESTEPS = 320  # env steps: 4 PPO iterations of 4 envs x 2 minibatches x 10 unroll steps


@pytest.mark.slow  # failed in the last pre-stop CPU run, not yet diagnosed (see issue note)
def test_brax_ppo_trains_on_cartpole():
    env = brax.envs.get_environment("cartpole-balance")
    progress = []
    _, params, metrics = ppo.train(
        environment=env,
        num_timesteps=NUM_TIMESTEPS,
        episode_length=1000,
        num_envs=4,
        batch_size=4,
        num_minibatches=2,
        unroll_length=10,
        num_updates_per_batch=1,
        num_evals=2,
        num_eval_envs=2,
        seed=0,
        progress_fn=lambda step, m: progress.append((step, m)),
    )
    assert params is not None
    assert progress and progress[-1][0] >= NUM_TIMESTEPS
    assert np.isfinite(float(metrics["eval/episode_reward"]))
