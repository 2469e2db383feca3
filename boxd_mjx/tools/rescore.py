"""Plays a trained policy in its task's reference suite, next to the run's own evaluation on our port.

The trainer evaluates on our MJX/MuJoCo port of the task; this plays the exported policy in the
suite the port reproduces, so a score can be quoted as a DeepMind Control Suite score (the DMC
tasks) or a gymnasium-robotics score (the PointMazes):

    boxd-rescore RUN_DIR_OR_POLICY [--episodes 20] [--seeds 0-2,5] [--out FILE.json] [--explore]

    from boxd_mjx.tools.rescore import evaluate
    result = evaluate("runs/cheetah-run_td3_.../", episodes=20)   # also writes the JSON
    result["reference"], result["dm_control"]["iqm"], result["port"]["iqm"]

Episode e of policy seed s plays its own environment, seeded with s * 1000 + e: dm_control's
`suite.load(domain, task, task_kwargs={"random": s * 1000 + e})`, or gymnasium-robotics'
`gymnasium.make(id, max_episode_steps=H)` reset once with `reset(seed=s * 1000 + e)`, which seeds
its goal and start draws. So every episode starts from its own initial state (hence at most 1000
episodes) and a call repeated gives identical returns. The episodes of one seed run in lockstep:
the policy acts on the batch [episodes, obs_size] once per control step. (The batch size is
`episodes`, and float32 matmuls of another shape may round differently: the same episode played
with another --episodes agrees to rounding, not bit for bit.) The deterministic task actor plays
(`--explore`: BOXD's explore actor).

A DMC episode lasts until dm_control's time limit (1000 steps). A PointMaze is
`PointMaze_{Large,Medium}-v3` with gymnasium-robotics' defaults, which our port has (sparse reward;
a continuing task: reaching the goal ends nothing and the goal stays), played for H steps, the
horizon of the trainer's evaluation of our port: the run's config.json (eval_horizon, else
its time limit), or gymnasium-robotics' own limit (800, 600) for a policy without its run. Its
return is the sum of the rewards (the steps that end within the goal radius), and it succeeds if
its last step ends there (`info["success"]`), as `boxd_mjx.training.scoring` scores our port.

A seed's score is its mean return (spread: the std, ddof=0, over episodes), aggregated over seeds
with the IQM and IQM-std as in `boxd_mjx.training.scoring`; the port's values are the rows of the run's
eval.csv at the policy's step (the run directory is the one holding policy/). The JSON names the
suite in "reference" and holds its scores under "dm_control" for either suite (a maze's success
rates beside them); it is `dm_control_eval.json` or `gymnasium_eval.json` in the run directory.
"""
from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import os
import sys
import time
from importlib import metadata
from typing import Callable, Iterable, NamedTuple, Optional, Union

os.environ.setdefault("MUJOCO_GL", "disabled")  # nothing is rendered (boxd_mjx.tools.render chooses its own)

import numpy as np

from boxd_mjx.training import config as config_lib
from boxd_mjx.training import files, metrics
from boxd_mjx.training import policy as policy_lib
from boxd_mjx.training import scoring
from envs import quiet
from envs.names import ALL_TASKS, EPISODE_LENGTHS, SPARSE_TASKS

quiet.quiet_absl()  # dm_control's cheetah.xml: MuJoCo's settotalmass deprecation, and nothing else

EPISODE_STRIDE = 1000  # the reference seed of episode e of seed s: s * EPISODE_STRIDE + e
CONFIG_REMEDY = "restore the run's config.json (its summary.json's \"config\" holds a copy of the settings)"


class EvaluateError(ValueError):
    """Bad arguments: a seed the policy lacks, an episode count out of range, a missing actor."""


def episode_seed(seed: int, episode: int) -> int:
    """The reference env's seed of episode `episode` of policy seed `seed` (either suite)."""
    return seed * EPISODE_STRIDE + episode


# ---------------------------------------------------------------------------------------------
# One episode of a reference suite
# ---------------------------------------------------------------------------------------------


class Episode:
    """One reference episode: `reset() -> obs`, `step(action in [-1, 1]) -> (obs, reward, done,
    success)` (success None for a task without one), `frame() -> RGB image` (made with `frame=
    (height, width, camera)`; camera None: 0, or -1, the free camera, in a model without cameras,
    resolved in `camera`), its `model` (an MjModel) and `control_timestep` in seconds."""

    low: np.ndarray
    high: np.ndarray

    def to_env_action(self, action: np.ndarray) -> np.ndarray:
        return self.low + (action + 1.0) * 0.5 * (self.high - self.low)  # [-1, 1] -> the env's range


class DmControlEpisode(Episode):
    """`suite.load(domain, task, task_kwargs={"random": seed})`; its own time limit ends it."""

    def __init__(self, task: str, seed: int, horizon: Optional[int] = None, frame: Optional[tuple] = None):
        from envs.parity import load_dm_control

        del horizon  # dm_control's time limit (1000 steps for the DMC tasks)
        self.env = load_dm_control(task, seed)
        spec = self.env.action_spec()
        self.low, self.high = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
        self.model = self.env.physics.model.ptr
        self.control_timestep = self.env.control_timestep()
        self._frame = frame
        if frame is not None:
            self.camera = frame[2] if frame[2] is not None else (0 if self.model.ncam else -1)

    def reset(self) -> np.ndarray:
        from envs.parity import flat_dm_observation

        return flat_dm_observation(self.env.reset().observation)

    def step(self, action: np.ndarray):
        from envs.parity import flat_dm_observation

        ts = self.env.step(self.to_env_action(action))
        return flat_dm_observation(ts.observation), ts.reward or 0.0, ts.last(), None

    def frame(self) -> np.ndarray:
        height, width, _ = self._frame
        return self.env.physics.render(height, width, camera_id=self.camera)


class GymnasiumEpisode(Episode):
    """A PointMaze: `gymnasium.make(id, max_episode_steps=horizon)` (gymnasium-robotics' other
    defaults, as `envs.parity` loads it), reset with `reset(seed=seed)`; the step limit ends it."""

    def __init__(self, task: str, seed: int, horizon: int, frame: Optional[tuple] = None):
        from envs.parity import load_gymnasium

        kwargs = {"max_episode_steps": horizon}
        if frame is not None:  # gymnasium-robotics' own renderer; the maze has no camera but the free one
            height, width, camera = frame
            kwargs.update(render_mode="rgb_array", height=height, width=width)
            if camera is not None:
                kwargs["camera_name" if isinstance(camera, str) else "camera_id"] = camera
            self.camera = -1 if camera is None else camera
        self.env = load_gymnasium(task, **kwargs)
        self.seed = seed
        space = self.env.action_space
        self.low, self.high = np.asarray(space.low, np.float64), np.asarray(space.high, np.float64)
        self.model = self.env.unwrapped.point_env.model
        self.control_timestep = self.env.unwrapped.point_env.dt

    def reset(self) -> np.ndarray:
        from envs.parity import flat_goal_observation

        obs, _ = self.env.reset(seed=self.seed)
        return flat_goal_observation(obs)

    def step(self, action: np.ndarray):
        from envs.parity import flat_goal_observation

        obs, reward, terminated, truncated, info = self.env.step(self.to_env_action(action))
        return flat_goal_observation(obs), float(reward), terminated or truncated, float(info["success"])

    def frame(self) -> np.ndarray:
        return self.env.render()


# ---------------------------------------------------------------------------------------------
# The reference suite of a task
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Reference:
    """The suite a task's port reproduces, and what the JSON records of it."""

    name: str  # the JSON's "reference"
    episode: Callable[..., Episode]  # (task, seed, horizon, frame=None) -> Episode
    seed_key: str  # the JSON key that says how an episode is seeded
    out_file: str
    packages: tuple[str, ...]  # distributions whose versions the JSON records
    module: str  # what must be importable, and how to get it
    install: str
    max_seed: Optional[int] = None  # the largest seed it takes
    plays_run_horizon: bool = False  # episodes last the run's evaluation horizon, not the suite's own limit

    def check_installed(self) -> None:
        if importlib.util.find_spec(self.module) is None:
            raise EvaluateError(f"{self.name} is not installed; {self.install}")


DM_CONTROL = Reference("dm_control", DmControlEpisode, "dm_control_random", "dm_control_eval.json",
                       ("dm_control", "mujoco"), "dm_control", "pip install dm-control",
                       max_seed=2**32 - 1)  # numpy's RandomState seeds are 32-bit


GYMNASIUM_ROBOTICS = Reference("gymnasium-robotics", GymnasiumEpisode, "gymnasium_seed", "gymnasium_eval.json",
                               ("gymnasium", "gymnasium-robotics", "mujoco"), "gymnasium_robotics",
                               'pip install "gymnasium-robotics==1.4.2" (or pip install -e ".[dev]")',
                               plays_run_horizon=True)


def reference_of(task: str) -> Reference:
    """The PointMazes' gymnasium-robotics, every other task's dm_control; EvaluateError if unknown."""
    if task not in ALL_TASKS:
        raise EvaluateError(f"task {task!r} has no reference suite; known tasks: {', '.join(ALL_TASKS)}")
    return GYMNASIUM_ROBOTICS if task in SPARSE_TASKS else DM_CONTROL


def run_horizon(run_dir: str) -> Optional[int]:
    """The horizon of the trainer's evaluation in the run's config.json, or None without one."""
    path = os.path.join(run_dir, metrics.CONFIG_FILE)
    if not os.path.isfile(path):
        return None
    return files.read_config(path, CONFIG_REMEDY).horizon


def reference_horizon(task: str, run_dir: str) -> Optional[int]:
    """The step limit a maze episode plays (module docstring); None for dm_control's own limit."""
    if not reference_of(task).plays_run_horizon:
        return None
    return run_horizon(run_dir) or EPISODE_LENGTHS[task]  # without its run: the task's own limit


# ---------------------------------------------------------------------------------------------
# Playing and scoring
# ---------------------------------------------------------------------------------------------


class Scores(NamedTuple):
    """One seed's episodes in the reference suite."""

    returns: list[float]
    success: Optional[list[float]]  # 1.0 where the last step ended in success; None without success
    steps: int  # control steps of the longest episode


def play_seed(policy: policy_lib.Policy, seed: int, episodes: int, explore: bool = False,
              horizon: Optional[int] = None) -> Scores:
    """`episodes` reference episodes of `seed`'s policy, played in lockstep (module docstring)."""
    reference = reference_of(policy.task)
    envs = [reference.episode(policy.task, episode_seed(seed, e), horizon) for e in range(episodes)]
    obs = [env.reset() for env in envs]
    returns, success, live = np.zeros(episodes), [None] * episodes, np.ones(episodes, bool)
    steps = 0
    while live.any():
        actions = policy.act(np.stack(obs), seed, explore=explore)
        for i in np.flatnonzero(live):
            obs[i], reward, done, success[i] = envs[i].step(actions[i])
            returns[i] += reward
            live[i] = not done
        steps += 1
    return Scores(returns.tolist(), None if success[0] is None else [float(s) for s in success], steps)


def port_rows(run_dir: str, step: int) -> dict[int, dict]:
    """seed -> the run's eval.csv row at `step` ({} if none): the port's return (and success rate)."""
    rows = metrics.read_log(os.path.join(run_dir, metrics.EVAL_FILE))
    return {int(r["seed"]): r for r in rows if int(r["step"]) == step}


def _aggregate(values: Iterable[float], prefix: str = "") -> dict:
    values = list(values)
    return {f"{prefix}iqm": scoring.iqm(values) if values else None,
            f"{prefix}iqm_std": scoring.iqm_std(values) if values else None}


def _success(rates: dict[int, float]) -> dict:
    return {"success_rate": {str(s): r for s, r in rates.items()}, **_aggregate(rates.values(), "success_")}


def evaluate(path: str, episodes: int = 20, seeds: Union[None, str, Iterable[int]] = None,
             explore: bool = False, out: Optional[str] = None, log: Callable[[str], None] = lambda _: None) -> dict:
    """Plays the policy in `path` (a run or policy directory) in its task's reference suite and writes
    the result as JSON to `out` (default `<run_dir>/dm_control_eval.json`, a maze's
    `<run_dir>/gymnasium_eval.json`). `seeds`: "0-2,5", ints or None (all the policy's). Raises
    PolicyError for a path without a policy, EvaluateError/ConfigError for bad arguments, before
    anything is played; `log` is given a note for a policy written without array hashes."""
    start = time.perf_counter()
    if not os.path.exists(path):
        raise policy_lib.PolicyError(f"{path!r} does not exist")
    policy = policy_lib.load(path)
    if not policy.verified:
        log(unverified_note(policy_lib.policy_dir(path)))
    policy_dir = policy_lib.policy_dir(path)
    run_dir = os.path.dirname(os.path.abspath(policy_dir))  # eval.csv and config.json live beside policy/
    reference = reference_of(policy.task)

    if seeds is None:
        seeds = list(policy.seeds)
    elif isinstance(seeds, str):
        seeds = config_lib.parse_seeds(seeds)
    seeds = [int(s) for s in seeds]
    missing = [s for s in seeds if s not in policy.seeds]
    if not seeds:
        raise EvaluateError("no seeds to play")
    if missing:
        raise EvaluateError(f"seeds {missing} are not in the policy at {policy_dir}; its seeds are {list(policy.seeds)}")
    if not 1 <= episodes <= EPISODE_STRIDE:
        raise EvaluateError(f"episodes={episodes}: give 1 to {EPISODE_STRIDE} (each needs its own {reference.name} seed)")
    if reference.max_seed is not None and episode_seed(max(seeds), episodes - 1) > reference.max_seed:
        raise EvaluateError(f"seed {max(seeds)} is too large: {reference.name}'s seed would pass {reference.max_seed}")
    if explore and not policy.has_explore:
        raise EvaluateError(f"this {policy.algo} policy has no explore actor (only BOXD policies do)")
    reference.check_installed()
    port_horizon = run_horizon(run_dir)  # a bad config.json or eval.csv is refused here, before any play
    horizon = reference_horizon(policy.task, run_dir)
    port = port_rows(run_dir, policy.step) if not explore else {}  # the port evaluates the task actor

    scores = {s: play_seed(policy, s, episodes, explore, horizon) for s in seeds}
    means = {s: float(np.mean(r.returns)) for s, r in scores.items()}
    port = {s: port[s] for s in seeds if s in port}
    port_means = {s: float(row["return"]) for s, row in port.items()}
    scored = {
        "returns": {str(s): r.returns for s, r in scores.items()},
        "mean": {str(s): m for s, m in means.items()},
        "std": {str(s): float(np.std(r.returns)) for s, r in scores.items()},
        **_aggregate(means.values()),
    }
    port_scores = {"step": policy.step, "horizon": port_horizon, "mean": {str(s): r for s, r in port_means.items()},
                   **_aggregate(port_means.values())}
    if scores[seeds[0]].success is not None:  # a goal task: success rates, the trainer's other score
        scored["success"] = {str(s): r.success for s, r in scores.items()}
        scored.update(_success({s: float(np.mean(r.success)) for s, r in scores.items()}))
        port_scores.update(_success({s: float(row[metrics.SUCCESS_COLUMN]) for s, row in port.items()
                                     if metrics.SUCCESS_COLUMN in row}))
    result = {
        "task": policy.task, "algo": policy.algo, "step": policy.step, "episodes": episodes,
        "explore": explore, "seeds": seeds, "policy_dir": os.path.abspath(policy_dir), "run_dir": run_dir,
        "policy_verified": policy.verified,  # False: written before policies recorded array hashes
        "reference": reference.name, "horizon": max(r.steps for r in scores.values()),
        reference.seed_key: f"seed * {EPISODE_STRIDE} + episode",
        "dm_control": scored,  # the reference suite's scores, whichever it is
        "port": port_scores,
        "versions": {name: metadata.version(name) for name in reference.packages},
    }
    result["wall_s"] = time.perf_counter() - start
    out = out or os.path.join(run_dir, reference.out_file)
    files.make_dir(os.path.dirname(os.path.abspath(out)), link_ok=True)
    files.write_json(out, result)
    result["out"] = os.path.abspath(out)
    return result


def unverified_note(policy_dir: str) -> str:
    return (f"note: {policy_dir} was written by an older version, without array hashes: its arrays cannot be "
            "verified (their shapes and the run they belong to were checked)")


def format_table(result: dict) -> str:
    """Per seed the reference's mean +- std over episodes and the port's return (a maze's success
    rates beside them), then the IQMs."""
    ref, port, name = result["dm_control"], result["port"], result["reference"]
    success = "success_rate" in ref
    width = max(18, len(name) + 6)

    def cell(value, spread=None, w=width):
        if value is None:
            return f"{'-':>{w}}"
        return f"{f'{value:9.1f} +- {spread:5.1f}':>{w}}" if spread is not None else f"{value:{w}.1f}"

    def rate(value):
        return f"{'-':>8}" if value is None else f"{value:8.2f}"

    horizon = f" of {result['horizon']:,} steps"
    if port["horizon"] is not None and port["horizon"] != result["horizon"] and port["mean"]:
        horizon += f" (the port's eval.csv: {port['horizon']:,} steps)"
    lines = [f"{result['task']} {result['algo']} at step {result['step']:,}, {result['episodes']} {name} "
             f"episodes{horizon} per seed{' (explore actor)' if result['explore'] else ''}",
             f"{'seed':>6}  {name + ' (std)':>{width}}  {'port eval.csv':>{width}}"
             + (f"  {'success':>8}  {'port':>8}" if success else "")]
    for s in map(str, result["seeds"]):
        line = f"{s:>6}  {cell(ref['mean'][s], ref['std'][s])}  {cell(port['mean'].get(s))}"
        if success:
            line += f"  {rate(ref['success_rate'][s])}  {rate(port['success_rate'].get(s))}"
        lines.append(line)
    line = f"{'IQM':>6}  {cell(ref['iqm'], ref['iqm_std'])}  {cell(port['iqm'], port['iqm_std']) if port['iqm'] is not None else cell(None)}"
    if success:
        line += f"  {rate(ref['success_iqm'])}  {rate(port['success_iqm'])}"
    lines.append(line)
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="boxd-rescore", description=__doc__.split("\n\n")[0])
    parser.add_argument("path", help="a run directory or its policy/ directory")
    parser.add_argument("--episodes", type=int, default=20, help="reference episodes per seed (default 20)")
    parser.add_argument("--seeds", default=None, help="seeds to play, e.g. 0-2,5 (default: all the policy's)")
    parser.add_argument("--out", default=None, help=f"JSON output (default RUN_DIR/{DM_CONTROL.out_file}, "
                                                    f"a maze's RUN_DIR/{GYMNASIUM_ROBOTICS.out_file})")
    parser.add_argument("--explore", action="store_true", help="play BOXD's explore actor instead of the task actor")
    args = parser.parse_args(argv)
    try:
        result = evaluate(args.path, episodes=args.episodes, seeds=args.seeds, explore=args.explore, out=args.out,
                          log=lambda line: print(line, file=sys.stderr))
    except (policy_lib.PolicyError, files.RunFileError, EvaluateError, config_lib.ConfigError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_table(result))
    print(f"wrote {result['out']} ({result['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
