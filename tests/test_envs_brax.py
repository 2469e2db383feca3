"""A real client: Brax's own PPO trains for a few hundred steps on a port via Brax's registry."""

import brax.envs
import jax
import numpy as np
import pytest
from brax.training.agents.ppo import train as ppo

import envs.registry  # noqa: F401  (registers the tasks with Brax)

NUM_TIMESTEPS = 320  # env steps: 4 PPO iterations of 4 envs x 2 minibatches x 10 unroll steps


@pytest.mark.parametrize("backend", [
    "mujoco",
    # Slow: Brax's PPO compiles the MJX step into several programs of its own (minutes on 2 CPU
    # cores). The same Env API and registry run fast here on host physics; MJX under jit/vmap is
    # covered by test_envs_smoke (wrapped batched rollout) and test_trainer_e2e (--backend mjx).
    pytest.param("mjx", marks=pytest.mark.slow),
])
def test_brax_ppo_trains_on_cartpole(monkeypatch, backend):
    # brax 0.14.2's trainers call jax.device_put_replicated, which jax 0.10 removed from the public
    # namespace (the implementation is still in jax._src.api). Put it back for this test only.
    if not hasattr(jax, "device_put_replicated"):
        from jax._src import api as jax_api

        replicate = getattr(jax_api, "device_put_replicated", None)
        if replicate is None:
            pytest.skip("this jax has no device_put_replicated, which brax 0.14.2's PPO calls")
        monkeypatch.setattr(jax, "device_put_replicated", replicate, raising=False)
    env = brax.envs.get_environment("cartpole-balance", backend=backend)  # kwargs reach envs.make
    assert env.backend == backend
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
