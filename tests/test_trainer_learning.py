"""Learning tests: the whole trainer (buffer, gating, schedule, updates, evaluation) must learn.

- Light (every CI run): TD3 on a tiny point-steering task with the real wrappers and learners
  (tests/trainer_fakes.PointEnv): the deterministic policy's return over 25 steps goes from -10 to
  -50 (untrained; about -8 for doing nothing, -0.5 at best) to above -3 within 1,500 env steps, in
  each of 4 seeds (measured: -1.5 to -0.4).
- Slow (BOXD_SLOW=1 / -m slow): TD3 and BOXD-TD3 on MJX cartpole-balance, 2 seeds, 20,000 steps,
  small networks: the mean return of the seeds exceeds 300 (an untrained policy scores 130-270 of
  1000). The bar is low because UTD-1 learners with 32-unit networks learn cartpole slowly; the
  measured curves are in the issue-4 report.
"""
import functools

import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx import trainer
from boxd_mjx.config import TrainConfig


def final_returns(result):
    return np.array(list(result.summary["final"]["returns"].values()))


def test_td3_learns_point_steering_light(tmp_path):
    config = fakes.small_config(
        tmp_path, algo="td3", seeds="0-3", steps=1500, warmup=100, buffer_size=2000, batch_size=32,
        hidden_sizes=(32, 32), eval_every=500, eval_episodes=4, episode_length=50, eval_horizon=25,
        checkpoint_every=10**9,
    )
    result = trainer.run(config, build=fakes.shared_program, log=lambda _: None)
    returns = final_returns(result)
    assert returns.shape == (4,) and np.all(returns > -3.0), returns


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["td3", "boxd-td3"])
def test_learns_cartpole_balance(tmp_path, algo):
    config = TrainConfig(
        task="cartpole-balance", algo=algo, seeds="0-1", steps=20_000, warmup=200, buffer_size=5000,
        batch_size=32, hidden_sizes=(32, 32), eval_every=5000, eval_episodes=2, checkpoint_every=10**9,
        out=str(tmp_path), name=algo, progress=False,
    )
    result = trainer.run(config, log=lambda _: None)
    returns = final_returns(result)
    assert np.mean(returns) > 300, returns
