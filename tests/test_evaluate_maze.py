"""`boxd_mjx.tools.rescore` on a PointMaze: the policy played in gymnasium-robotics' own env.

The policy is built by hand, so its actions are known (tests/maze_policy.py: the controller
a = tanh(gain (goal - position) - velocity) as a TD3 actor; seed 1 has another gain), and reaches
the goal from most starts in the medium maze. It is exported as a run's policy/ beside a
config.json (evaluation horizon 150 steps) and an eval.csv written by the trainer's own evaluation
(`scoring.make_evaluate_episodes`) of that policy on our port.

Checked: a repeated call gives identical returns; each episode is the gymnasium-robotics episode
a direct rollout written here gives (reset(seed=s * 1000 + e), max_episode_steps 150); our port,
started from each episode's initial state (`from_gymnasium`) and driven by the same policy, scores
the same returns and success; the port column is the run's eval.csv (also of a short trainer
run); bad input fails before play.
"""
import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics")

import maze_policy  # noqa: E402
from boxd_mjx.agents import networks  # noqa: E402
from boxd_mjx.tools import rescore
from boxd_mjx.training import files, metrics, policy, scoring
from boxd_mjx.training.config import TrainConfig  # noqa: E402
from maze_policy import HIDDEN, TASK, known_action  # noqa: E402

GYM_ID = "PointMaze_Medium-v3"
SEEDS = (0, 1)
GAINS = {0: 4.0, 1: 2.5}  # the controller's gain per seed
EPISODES = 4
HORIZON = 150  # the run's --eval-horizon: gymnasium plays as many steps
PORT_EPISODES = 4  # the trainer's evaluation episodes per seed, on our port


def _export(run_dir: str) -> dict:
    return maze_policy.export(run_dir, GAINS)


@pytest.fixture(scope="module")
def port_env():
    import envs

    return envs.make(TASK, backend="mujoco")  # MuJoCo C, float64: the port's physics, cheap to compile


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, port_env):
    run_dir = str(tmp_path_factory.mktemp("maze_run"))
    stacked = _export(run_dir)
    config = TrainConfig(task=TASK, algo="td3", seeds="0-1", episode_length=HORIZON, eval_horizon=HORIZON,
                         eval_episodes=PORT_EPISODES)
    files.write_json(os.path.join(run_dir, metrics.CONFIG_FILE), config.to_dict())
    # The trainer's evaluation of this policy on our port (its own reset keys), as eval.csv rows.
    actor = networks.DeterministicActor(action_size=2, hidden_sizes=HIDDEN)
    act = lambda params, obs, key, deterministic, explore=False: actor.apply(params, obs)
    scores = scoring.make_evaluate_episodes(port_env, act, PORT_EPISODES, HORIZON)(
        jax.tree_util.tree_map(jnp.asarray, stacked), jax.random.split(jax.random.PRNGKey(0), len(SEEDS)))
    logger = metrics.RunLogger(run_dir, "maze", success=True)
    logger.log_eval(0, list(SEEDS), np.asarray(scores.returns).mean(axis=1), scoring.success_rate(scores.success))
    return run_dir


@pytest.fixture(scope="module")
def result(run_dir):
    return rescore.evaluate(run_dir, episodes=EPISODES)


def test_the_policy_is_the_known_controller(run_dir):
    loaded = policy.load(run_dir)
    obs = np.random.default_rng(0).uniform(-3, 3, size=(16, 8))
    for seed in SEEDS:
        np.testing.assert_allclose(loaded.act(obs, seed), known_action(obs, GAINS[seed]), atol=1e-6)


def test_scores_per_seed_and_episode_and_writes_json(run_dir, result):
    assert result["reference"] == "gymnasium-robotics" and result["horizon"] == HORIZON
    assert result["gymnasium_seed"] == "seed * 1000 + episode" and "dm_control_random" not in result
    ref = result["dm_control"]  # the reference suite's scores, under the key DMC runs use
    assert sorted(ref["returns"]) == ["0", "1"] and all(len(r) == EPISODES for r in ref["returns"].values())
    assert all(0 <= x <= HORIZON and x == int(x) for r in ref["returns"].values() for x in r)  # steps at the goal
    for s in map(str, SEEDS):
        flags = ref["success"][s]
        assert set(flags) <= {0.0, 1.0} and ref["success_rate"][s] == np.mean(flags)
        assert ref["mean"][s] == pytest.approx(np.mean(ref["returns"][s]))
        # A success ends the episode at the goal, so it was rewarded; a return of 0 never got there.
        assert all(r > 0 for r, f in zip(ref["returns"][s], flags) if f)
    every = [x for r in ref["returns"].values() for x in r]
    assert max(every) > 0 and len(set(every)) > 2, "the controller should reach some goals, from different starts"
    assert ref["success_iqm"] == pytest.approx(np.mean(list(ref["success_rate"].values())))  # IQM of 2 = mean

    assert result["out"] == os.path.join(run_dir, "gymnasium_eval.json")
    written = json.load(open(result["out"]))
    assert written["dm_control"]["returns"] == ref["returns"] and written["reference"] == "gymnasium-robotics"
    assert written["versions"]["gymnasium-robotics"] == "1.4.2" and written["versions"]["gymnasium"]


def test_same_call_gives_identical_returns(run_dir, result):
    again = rescore.evaluate(run_dir, episodes=EPISODES, out=os.path.join(run_dir, "again.json"))
    assert again["dm_control"]["returns"] == result["dm_control"]["returns"]
    assert again["dm_control"]["success"] == result["dm_control"]["success"]


def test_episodes_are_gymnasium_robotics_own(result):
    # A direct rollout: gymnasium.make with the registered id and the step limit, reset with the
    # episode's seed, the known controller in float64 acting on single observations.
    import gymnasium
    import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    for seed in SEEDS:
        for episode in range(EPISODES):
            env = gymnasium.make(GYM_ID, max_episode_steps=HORIZON)
            obs, _ = env.reset(seed=seed * 1000 + episode)
            total, done, steps = 0.0, False, 0
            while not done:
                flat = np.concatenate([obs["observation"], obs["achieved_goal"], obs["desired_goal"]])
                obs, reward, terminated, truncated, info = env.step(known_action(flat, GAINS[seed]))
                total, done, steps = total + reward, terminated or truncated, steps + 1
            assert steps == HORIZON and not terminated  # continuing: only the limit ends it
            # float32 actor against float64 controller: a step at the goal's edge may fall either way
            assert abs(result["dm_control"]["returns"][str(seed)][episode] - total) <= 2, (seed, episode)
            assert result["dm_control"]["success"][str(seed)][episode] == float(info["success"])


def test_our_port_scores_the_same_from_the_same_states(run_dir, result, port_env):
    import envs
    from envs import parity

    loaded = policy.load(run_dir)
    step = jax.jit(port_env.step)
    for seed in SEEDS:
        for episode in range(EPISODES):
            gym_env = parity.load_gymnasium(TASK, max_episode_steps=HORIZON)
            gym_env.reset(seed=rescore.episode_seed(seed, episode))
            state = envs.from_gymnasium(port_env, gym_env)  # the episode's initial state, in our port
            total = 0.0
            for _ in range(HORIZON):
                state = step(state, jnp.asarray(loaded.act(np.asarray(state.obs), seed), jnp.float32))
                total += float(state.reward)
            assert abs(result["dm_control"]["returns"][str(seed)][episode] - total) <= 2, (seed, episode)
            assert result["dm_control"]["success"][str(seed)][episode] == float(state.info["success"])


def test_port_column_is_the_runs_eval_csv(run_dir, result, capsys):
    rows = {int(r["seed"]): r for r in metrics.read_csv(os.path.join(run_dir, metrics.EVAL_FILE))}
    port = result["port"]
    assert port["horizon"] == HORIZON and port["step"] == 0
    for seed in SEEDS:
        assert port["mean"][str(seed)] == float(rows[seed]["return"])
        assert port["success_rate"][str(seed)] == float(rows[seed]["success"])
    assert port["success_iqm"] == pytest.approx(np.mean([float(rows[s]["success"]) for s in SEEDS]))

    assert rescore.main([run_dir, "--episodes", "1", "--seeds", "1", "--out", os.path.join(run_dir, "one.json")]) == 0
    out = capsys.readouterr().out
    assert "1 gymnasium-robotics episodes of 150 steps per seed" in out and "success" in out and "IQM" in out
    assert json.load(open(os.path.join(run_dir, "one.json")))["dm_control"]["returns"]["1"] == pytest.approx(
        result["dm_control"]["returns"]["1"][:1], abs=2)


def test_without_its_run_the_registered_limit_plays(tmp_path):
    # A policy/ carried away from its run: no config.json, so gymnasium-robotics' own 600 steps.
    _export(str(tmp_path))
    alone = rescore.evaluate(os.path.join(tmp_path, "policy"), episodes=1, seeds="0")
    assert alone["horizon"] == 600 and alone["port"] == {
        "step": 0, "horizon": None, "mean": {}, "iqm": None, "iqm_std": None,
        "success_rate": {}, "success_iqm": None, "success_iqm_std": None}


def test_bad_input_fails_before_anything_plays(run_dir, tmp_path, monkeypatch, capsys):
    def no_play(*args, **kwargs):
        raise AssertionError("played before the arguments were checked")

    monkeypatch.setattr(rescore, "play_seed", no_play)
    with pytest.raises(rescore.EvaluateError, match=r"seeds \[5\] are not in the policy"):
        rescore.evaluate(run_dir, seeds="5")
    with pytest.raises(rescore.EvaluateError, match="episodes=0: give 1 to 1000"):
        rescore.evaluate(run_dir, episodes=0)
    with pytest.raises(rescore.EvaluateError, match="no explore actor"):
        rescore.evaluate(run_dir, explore=True)

    broken = tmp_path / "broken"
    _export(str(broken))
    (broken / metrics.CONFIG_FILE).write_text("{not json")
    with pytest.raises(files.RunFileError, match="config.json line 1 column 2: not valid JSON"):
        rescore.evaluate(str(broken))

    unknown = tmp_path / "unknown"  # as a newer version might export it: a task this one does not know
    _export(str(unknown))
    meta_path = unknown / "policy" / policy.META_FILE
    meta = json.loads(meta_path.read_text()) | {"task": "pointmaze-huge"}
    meta["meta_hash"] = files.record_hash({k: v for k, v in meta.items() if k != "meta_hash"})
    meta_path.write_text(json.dumps(meta))
    assert rescore.main([str(unknown)]) == 2
    assert "task 'pointmaze-huge' has no reference suite; known tasks:" in capsys.readouterr().err

    missing = dataclasses.replace(rescore.GYMNASIUM_ROBOTICS, module="gymnasium_robotics_not_installed")
    monkeypatch.setattr(rescore, "GYMNASIUM_ROBOTICS", missing)
    assert rescore.main([run_dir]) == 2
    assert "gymnasium-robotics is not installed; pip install" in capsys.readouterr().err


def test_a_trained_maze_run(tmp_path):
    # A short TD3 run through the trainer (tests/test_trainer_maze.py's; host physics, 8 s cold on a
    # 2-core CPU), then its policy in gymnasium-robotics beside its eval.csv.
    import functools

    import xla_codegen
    from boxd_mjx.training import program, trainer

    config = TrainConfig(task=TASK, algo="td3", seeds="0-1", steps=60, warmup=20, eval_every=30,
                         checkpoint_every=60, buffer_size=100, batch_size=8, hidden_sizes=(8,), eval_episodes=4,
                         episode_length=30, eval_horizon=30, out=str(tmp_path), name="maze", progress=False)
    build = functools.partial(program.make_train, compiler_options=xla_codegen.JIT_OPTIONS)
    run = trainer.run(config, build=build, log=lambda _: None)
    first = rescore.evaluate(run.run_dir, episodes=2)
    again = rescore.evaluate(run.run_dir, episodes=2, out=os.path.join(run.run_dir, "again.json"))
    assert first["dm_control"]["returns"] == again["dm_control"]["returns"]
    assert first["step"] == 60 and first["horizon"] == 30 and first["port"]["horizon"] == 30
    rows = [r for r in metrics.read_csv(os.path.join(run.run_dir, metrics.EVAL_FILE)) if int(r["step"]) == 60]
    assert first["port"]["mean"] == {r["seed"]: float(r["return"]) for r in rows}
    assert first["port"]["success_rate"] == {r["seed"]: float(r["success"]) for r in rows}
