"""Plays a trained policy in the real dm_control suite, next to the run's own evaluation on our port.

The trainer evaluates on our MJX/MuJoCo port of the task; this checks the exported policy against
dm_control itself, so a score can be quoted as a DeepMind Control Suite score:

    python -m boxd_mjx.evaluate RUN_DIR_OR_POLICY [--episodes 20] [--seeds 0-2,5] [--out FILE.json] [--explore]

    from boxd_mjx.evaluate import evaluate
    result = evaluate("runs/cheetah-run_td3_.../", episodes=20)   # also writes the JSON
    result["dm_control"]["iqm"], result["port"]["iqm"]

Episode e of policy seed s plays its own environment, `suite.load(domain, task,
task_kwargs={"random": s * 1000 + e})`, so every episode starts from its own initial state (hence
at most 1000 episodes) and a call repeated gives identical returns. The episodes of one seed run in
lockstep: the policy acts on the batch [episodes, obs_size] once per control step. (The batch size
is `episodes`, and float32 matmuls of another shape may round differently: the same episode played
with another --episodes agrees to rounding, not bit for bit.) Each episode lasts until
dm_control's time limit (1000 steps for the DMC tasks). The deterministic task actor plays
(`--explore`: BOXD's explore actor). A seed's score is its mean return (spread: the std, ddof=0,
over episodes), aggregated over seeds with the IQM and IQM-std as in `boxd_mjx.evaluation`; the
port's values are the rows of the run's eval.csv at the policy's step (the run directory is the
one holding policy/).
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from importlib import metadata
from typing import Iterable, Optional, Union

os.environ.setdefault("MUJOCO_GL", "disabled")  # nothing is rendered

import numpy as np

from boxd_mjx import config as config_lib
from boxd_mjx import evaluation, metrics
from boxd_mjx import policy as policy_lib

OUT_FILE = "dm_control_eval.json"
EPISODE_STRIDE = 1000  # dm_control random of episode e of seed s: s * EPISODE_STRIDE + e
MAX_RANDOM = 2**32 - 1  # numpy's RandomState seeds are 32-bit


class EvaluateError(ValueError):
    """Bad arguments: a seed the policy lacks, an episode count out of range, a missing actor."""


def dm_control_random(seed: int, episode: int) -> int:
    return seed * EPISODE_STRIDE + episode


def play_seed(policy: policy_lib.Policy, seed: int, episodes: int, explore: bool = False) -> list[float]:
    """The returns of `episodes` dm_control episodes of `seed`'s policy, played in lockstep."""
    from envs.parity import flat_dm_observation, load_dm_control

    envs = [load_dm_control(policy.task, dm_control_random(seed, e)) for e in range(episodes)]
    spec = envs[0].action_spec()
    low, high = np.asarray(spec.minimum, np.float64), np.asarray(spec.maximum, np.float64)
    steps = [env.reset() for env in envs]
    returns = np.zeros(episodes)
    while not all(ts.last() for ts in steps):
        obs = np.stack([flat_dm_observation(ts.observation) for ts in steps])
        actions = policy.act(obs, seed, explore=explore)
        actions = low + (actions + 1.0) * 0.5 * (high - low)  # [-1, 1] -> the spec (identity for DMC)
        for i, env in enumerate(envs):
            if not steps[i].last():  # DMC episodes all end together, at the time limit
                steps[i] = env.step(actions[i])
                returns[i] += steps[i].reward or 0.0
    return returns.tolist()


def port_returns(run_dir: str, step: int) -> dict[int, float]:
    """seed -> the port's evaluation return in the run's eval.csv at `step` ({} if none)."""
    rows = metrics.read_csv(os.path.join(run_dir, metrics.EVAL_FILE))
    return {int(r["seed"]): float(r["return"]) for r in rows if int(r["step"]) == step}


def _aggregate(values: Iterable[float]) -> dict:
    values = list(values)
    return {"iqm": evaluation.iqm(values), "iqm_std": evaluation.iqm_std(values)} if values else \
        {"iqm": None, "iqm_std": None}


def evaluate(path: str, episodes: int = 20, seeds: Union[None, str, Iterable[int]] = None,
             explore: bool = False, out: Optional[str] = None) -> dict:
    """Plays the policy in `path` (a run or policy directory) in dm_control and writes the result
    as JSON to `out` (default `<run_dir>/dm_control_eval.json`). `seeds`: "0-2,5", ints or None
    (all the policy's). Raises PolicyError for a path without a policy, EvaluateError/ConfigError
    for bad arguments, before anything is played."""
    start = time.perf_counter()
    if not os.path.exists(path):
        raise policy_lib.PolicyError(f"{path!r} does not exist")
    policy = policy_lib.load(path)
    policy_dir = policy_lib.policy_dir(path)
    run_dir = os.path.dirname(os.path.abspath(policy_dir))  # eval.csv lives beside policy/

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
        raise EvaluateError(f"episodes={episodes}: give 1 to {EPISODE_STRIDE} (each needs its own dm_control seed)")
    if dm_control_random(max(seeds), episodes - 1) > MAX_RANDOM:
        raise EvaluateError(f"seed {max(seeds)} is too large: dm_control's random would pass 2**32")
    if explore and not policy.has_explore:
        raise EvaluateError(f"this {policy.algo} policy has no explore actor (only BOXD policies do)")

    dm_returns = {s: play_seed(policy, s, episodes, explore) for s in seeds}
    dm_means = {s: float(np.mean(r)) for s, r in dm_returns.items()}
    port = port_returns(run_dir, policy.step) if not explore else {}  # the port evaluates the task actor
    port = {s: port[s] for s in seeds if s in port}
    result = {
        "task": policy.task, "algo": policy.algo, "step": policy.step, "episodes": episodes,
        "explore": explore, "seeds": seeds, "policy_dir": os.path.abspath(policy_dir), "run_dir": run_dir,
        "dm_control_random": f"seed * {EPISODE_STRIDE} + episode",
        "dm_control": {
            "returns": {str(s): r for s, r in dm_returns.items()},
            "mean": {str(s): m for s, m in dm_means.items()},
            "std": {str(s): float(np.std(r)) for s, r in dm_returns.items()},
            **_aggregate(dm_means.values()),
        },
        "port": {"step": policy.step, "mean": {str(s): r for s, r in port.items()}, **_aggregate(port.values())},
        "versions": {name: metadata.version(name) for name in ("dm_control", "mujoco")},
    }
    result["wall_s"] = time.perf_counter() - start
    out = out or os.path.join(run_dir, OUT_FILE)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    metrics.write_json(out, result)
    result["out"] = os.path.abspath(out)
    return result


def format_table(result: dict) -> str:
    """Per seed the dm_control mean +- std over episodes and the port's return, then the IQMs."""
    dm, port = result["dm_control"], result["port"]

    def cell(value, spread=None):
        if value is None:
            return f"{'-':>18}"
        return f"{value:9.1f} +- {spread:5.1f}" if spread is not None else f"{value:18.1f}"

    lines = [f"{result['task']} {result['algo']} at step {result['step']:,}, {result['episodes']} dm_control "
             f"episodes per seed{' (explore actor)' if result['explore'] else ''}",
             f"{'seed':>6}  {'dm_control (std)':>18}  {'port eval.csv':>18}"]
    for s in map(str, result["seeds"]):
        lines.append(f"{s:>6}  {cell(dm['mean'][s], dm['std'][s])}  {cell(port['mean'].get(s))}")
    lines.append(f"{'IQM':>6}  {cell(dm['iqm'], dm['iqm_std'])}  "
                 f"{cell(port['iqm'], port['iqm_std']) if port['iqm'] is not None else cell(None)}")
    return "\n".join(lines)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m boxd_mjx.evaluate", description=__doc__.split("\n\n")[0])
    parser.add_argument("path", help="a run directory or its policy/ directory")
    parser.add_argument("--episodes", type=int, default=20, help="dm_control episodes per seed (default 20)")
    parser.add_argument("--seeds", default=None, help="seeds to play, e.g. 0-2,5 (default: all the policy's)")
    parser.add_argument("--out", default=None, help=f"JSON output (default RUN_DIR/{OUT_FILE})")
    parser.add_argument("--explore", action="store_true", help="play BOXD's explore actor instead of the task actor")
    args = parser.parse_args(argv)
    try:
        result = evaluate(args.path, episodes=args.episodes, seeds=args.seeds, explore=args.explore, out=args.out)
    except (policy_lib.PolicyError, EvaluateError, config_lib.ConfigError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(format_table(result))
    print(f"wrote {result['out']} ({result['wall_s']:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
