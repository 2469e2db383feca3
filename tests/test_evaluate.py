"""`boxd_mjx.tools.rescore`: a trained policy played in the real dm_control suite, next to the port's eval.csv.

The policy is the session's short BOXD-TD3 run on cartpole-balance (conftest's `cartpole_run`, host
MuJoCo physics, the run test_trainer_e2e checks), played once for the module in dm_control.
"""
import json

import numpy as np
import pytest

from boxd_mjx.tools import rescore
from boxd_mjx.training import policy

SEEDS = (0, 1)
EPISODES = 5  # dm_control episodes per seed
PORT_EPISODES = 8  # the trainer's own evaluation episodes per seed, on our port (the run's --eval-episodes)
STEP = 600  # the run's last step, whose policy is played
OUT = "dm_control_eval.json"


@pytest.fixture(scope="module")
def run_dir(cartpole_run):
    # Full-length evaluation episodes (--eval-horizon 1000 = dm_control's time limit), so both sides
    # play the same episode.
    run_dir = str(cartpole_run[0])
    assert json.load(open(f"{run_dir}/config.json"))["eval_episodes"] == PORT_EPISODES
    return run_dir


@pytest.fixture(scope="module")
def result(run_dir):
    return rescore.evaluate(run_dir, episodes=EPISODES)


def test_returns_per_seed_and_episode_and_writes_json(run_dir, result):
    assert result["task"] == "cartpole-balance" and result["algo"] == "boxd-td3" and result["step"] == STEP
    assert result["seeds"] == list(SEEDS) and result["episodes"] == EPISODES
    returns = result["dm_control"]["returns"]
    assert sorted(returns) == ["0", "1"] and all(len(r) == EPISODES for r in returns.values())
    assert all(0.0 <= x <= 1000.0 for r in returns.values() for x in r)
    assert all(len(set(r)) > 1 for r in returns.values()), "episodes should start from different states"
    assert result["dm_control"]["mean"]["0"] == pytest.approx(np.mean(returns["0"]))
    assert sorted(result["port"]["mean"]) == ["0", "1"]

    written = json.load(open(f"{run_dir}/{OUT}"))
    assert result["out"] == f"{run_dir}/{OUT}"
    for key in ("task", "algo", "step", "episodes", "seeds", "dm_control", "port", "versions", "wall_s"):
        assert key in written, key
    for key in ("returns", "mean", "std", "iqm", "iqm_std"):
        assert key in written["dm_control"], key
    assert written["dm_control"]["returns"] == returns
    assert written["port"]["iqm"] == pytest.approx(np.mean(list(result["port"]["mean"].values())))  # IQM of 2
    assert written["versions"]["dm_control"] and written["versions"]["mujoco"]


def test_dm_control_agrees_with_the_port(result):
    # Both sides play the same deterministic actor from initial states of one distribution (the
    # port's resets and physics are tested equal to dm_control's), so a seed's two means differ by
    # sampling alone: std of the difference = sigma * sqrt(1/EPISODES + 1/PORT_EPISODES), sigma the
    # per-episode spread (estimated from the dm_control episodes). We allow 4 of those, plus 2 return
    # units (0.2% of the maximum 1000) for a sigma underestimated from 5 episodes.
    dm, port = result["dm_control"], result["port"]
    for s in map(str, SEEDS):
        tolerance = 4 * dm["std"][s] * np.sqrt(1 / EPISODES + 1 / PORT_EPISODES) + 2.0
        assert abs(dm["mean"][s] - port["mean"][s]) <= tolerance, (s, dm["mean"][s], port["mean"][s], tolerance)
    assert abs(dm["iqm"] - port["iqm"]) <= max(dm["iqm_std"], 2.0)


def test_same_call_gives_identical_returns(run_dir, result):
    # Seed 1's first episode, twice: bit for bit the same. The 5-episode call played that episode
    # from the same state, with the policy on a batch of 5: float32 matmuls of another shape round
    # differently, so there it agrees to rounding only (measured: 7e-9 relative).
    first = rescore.evaluate(run_dir, episodes=1, seeds="1", out=f"{run_dir}/again.json")
    second = rescore.evaluate(run_dir, episodes=1, seeds=[1], out=f"{run_dir}/again.json")
    assert first["dm_control"]["returns"] == second["dm_control"]["returns"]
    assert first["dm_control"]["returns"]["1"] == pytest.approx(result["dm_control"]["returns"]["1"][:1], rel=1e-5)


def test_bad_seeds_and_paths_are_clear_errors(run_dir, tmp_path, capsys):
    with pytest.raises(rescore.EvaluateError, match=r"seeds \[7\] are not in the policy.*\[0, 1\]"):
        rescore.evaluate(run_dir, seeds="0,7")
    with pytest.raises(policy.PolicyError, match="holds no policy"):
        rescore.evaluate(str(tmp_path))
    with pytest.raises(policy.PolicyError, match="does not exist"):
        rescore.evaluate(str(tmp_path / "missing"))

    assert rescore.main([run_dir, "--seeds", "0-2"]) == 2
    assert "seeds [2] are not in the policy" in capsys.readouterr().err
    assert rescore.main([str(tmp_path), "--episodes", "1"]) == 2
    assert "holds no policy" in capsys.readouterr().err
    assert rescore.main([run_dir, "--seeds", "x"]) == 2
    assert "--seeds 'x'" in capsys.readouterr().err
    # (A policy without an explore actor refusing --explore: tests/test_policy.py.)


def test_cli_prints_the_table(run_dir, result, capsys):
    assert rescore.main([f"{run_dir}/policy", "--episodes", "1", "--seeds", "0", "--out", f"{run_dir}/one.json"]) == 0
    out = capsys.readouterr().out
    assert "cartpole-balance boxd-td3 at step 600" in out and "IQM" in out and "one.json" in out
    assert json.load(open(f"{run_dir}/one.json"))["dm_control"]["returns"]["0"] == pytest.approx(
        result["dm_control"]["returns"]["0"][:1], rel=1e-5)


def test_explore_plays_boxds_explore_actor(run_dir, result):
    # The same dm_control episode as the task actor's first, played by the other actor; the port's
    # evaluation (task actor only) is not compared.
    explore = rescore.evaluate(run_dir, episodes=1, seeds="0", explore=True, out=f"{run_dir}/explore.json")
    assert explore["explore"] is True and explore["port"]["mean"] == {}
    assert explore["dm_control"]["returns"]["0"] != pytest.approx(result["dm_control"]["returns"]["0"][:1], rel=1e-5)
