"""Parity measurements of the ports against dm_control, shared by the tests and envs/README.md.

- `rollout_parity`: run dm_control with random actions; at every state compare
  `from_dm_control(env, physics)` (obs, reward) with dm_control's time step, and, given a jitted
  `step`, our one control step against dm_control's from the same state with the same action.
- `initial_obs_ours` / `initial_obs_dm_control` + `two_sample_tests`: per-dimension KS tests of
  reset observations with Holm's multiplicity correction.

`python -m envs.parity` prints the one-step table (median / max error per task and solver setting)
that envs/README.md quotes, e.g.

    python -m envs.parity --tasks cheetah-run --solvers fast faithful --seeds 0 1 2 --steps 200
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import time
from typing import Callable, Sequence

os.environ.setdefault("MUJOCO_GL", "disabled")  # dm_control rendering is never needed here

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from envs import registry
from envs.base import SolverSetting

# Absolute-or-relative error: |ours - ref| / (1 + |ref|), the form of the obs criterion.


def scaled_error(ours, ref) -> float:
    ours, ref = np.asarray(ours, np.float64), np.asarray(ref, np.float64)
    return float(np.max(np.abs(ours - ref) / (1.0 + np.abs(ref)))) if ref.size else 0.0


def flat_dm_observation(observation) -> np.ndarray:
    """dm_control's OrderedDict observation flattened in key order (flatten_observation)."""
    return np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in observation.values()])


def load_dm_control(name: str, seed: int):
    """dm_control's own environment for `domain-task`."""
    from dm_control import suite  # imported lazily: it is heavy and only used for parity

    domain, task = name.split("-", 1)
    return suite.load(domain, task, task_kwargs={"random": seed})


@dataclasses.dataclass
class RolloutErrors:
    """Per-state errors from `rollout_parity` (one entry per visited state)."""

    obs: list[float] = dataclasses.field(default_factory=list)  # from_dm_control vs time_step
    reward: list[float] = dataclasses.field(default_factory=list)
    step_state: list[float] = dataclasses.field(default_factory=list)  # (qpos, qvel) after our step
    step_obs: list[float] = dataclasses.field(default_factory=list)
    step_reward: list[float] = dataclasses.field(default_factory=list)


def rollout_parity(
    env,
    name: str,
    seeds: Sequence[int],
    n_steps: int,
    step_fn: Callable | None = None,
) -> RolloutErrors:
    """Random-action dm_control rollouts; compares our obs/reward (and our step, if given)."""
    errors = RolloutErrors()
    for seed in seeds:
        dm_env = load_dm_control(name, seed)
        physics = dm_env.physics
        spec = dm_env.action_spec()
        rng = np.random.RandomState(seed)
        time_step = dm_env.reset()
        state = registry.from_dm_control(env, physics, dm_env.task)
        errors.obs.append(scaled_error(state.obs, flat_dm_observation(time_step.observation)))
        for _ in range(n_steps):
            action = rng.uniform(spec.minimum, spec.maximum).astype(np.float32)
            time_step = dm_env.step(action)
            ref_obs = flat_dm_observation(time_step.observation)
            if step_fn is not None:
                stepped = step_fn(state, jnp.asarray(action))
                ref_state = np.concatenate([physics.data.qpos, physics.data.qvel])
                ours_state = np.concatenate(
                    [stepped.pipeline_state.qpos, stepped.pipeline_state.qvel]
                )
                errors.step_state.append(scaled_error(ours_state, ref_state))
                errors.step_obs.append(scaled_error(stepped.obs, ref_obs))
                errors.step_reward.append(abs(float(stepped.reward) - time_step.reward))
            state = registry.from_dm_control(env, physics, dm_env.task)
            errors.obs.append(scaled_error(state.obs, ref_obs))
            errors.reward.append(abs(float(state.reward) - time_step.reward))
    return errors


# ---------------------------------------------------------------------------------------------
# Initial-state distributions
# ---------------------------------------------------------------------------------------------


def initial_obs_ours(env, n: int, seed: int, reset_fn: Callable | None = None) -> np.ndarray:
    """(n, obs_dim) reset observations from n independent keys (one vmapped reset)."""
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    reset_fn = reset_fn or jax.jit(jax.vmap(env.reset))
    return np.asarray(reset_fn(keys).obs, np.float64)


def initial_obs_dm_control(name: str, n: int, seed: int) -> np.ndarray:
    """(n, obs_dim) observations of n successive dm_control resets."""
    dm_env = load_dm_control(name, seed)
    return np.stack([flat_dm_observation(dm_env.reset().observation) for _ in range(n)])


@dataclasses.dataclass
class TwoSampleResult:
    p_values: np.ndarray  # raw per-dimension KS p-values
    adjusted: np.ndarray  # Holm-adjusted p-values
    rejected: np.ndarray  # bool per dimension, at family-wise level alpha

    @property
    def any_rejected(self) -> bool:
        return bool(np.any(self.rejected))


def holm(p_values: np.ndarray) -> np.ndarray:
    """Holm-Bonferroni adjusted p-values (step-down, monotone, capped at 1)."""
    p = np.asarray(p_values, np.float64)
    order = np.argsort(p)
    m = len(p)
    adjusted_sorted = np.maximum.accumulate((m - np.arange(m)) * p[order])
    adjusted = np.empty(m)
    adjusted[order] = np.minimum(adjusted_sorted, 1.0)
    return adjusted


def two_sample_tests(ours: np.ndarray, ref: np.ndarray, alpha: float = 0.01) -> TwoSampleResult:
    """Per-dimension two-sample Kolmogorov-Smirnov tests, Holm-corrected at level `alpha`.

    A dimension that is constant and equal in both samples (e.g. zero initial velocity) is a
    perfect match (p = 1); KS is not defined usefully there.
    """
    p_values = np.ones(ours.shape[1])
    for i in range(ours.shape[1]):
        a, b = ours[:, i], ref[:, i]
        if np.ptp(a) == 0 and np.ptp(b) == 0 and np.allclose(a[0], b[0], atol=1e-6):
            continue
        p_values[i] = scipy.stats.ks_2samp(a, b).pvalue
    adjusted = holm(p_values)
    return TwoSampleResult(p_values, adjusted, adjusted < alpha)


# ---------------------------------------------------------------------------------------------
# CLI: the one-step parity table
# ---------------------------------------------------------------------------------------------


def parse_solver(text: str) -> str | SolverSetting:
    """A setting name ("fast") or "ITERATIONS/LS_ITERATIONS" (e.g. "8/8") for a custom one."""
    if "/" not in text:
        return text
    iterations, ls_iterations = (int(v) for v in text.split("/"))
    return SolverSetting(text, iterations=iterations, ls_iterations=ls_iterations)


def one_step_table(
    tasks: Sequence[str], solvers: Sequence[str], seeds: Sequence[int], n_steps: int
) -> list[dict]:
    rows = []
    for name in tasks:
        for solver in solvers:
            env = registry.make(name, solver=parse_solver(solver))
            step_fn = jax.jit(env.step)
            start = time.time()
            errors = rollout_parity(env, name, seeds, n_steps, step_fn)
            rows.append(
                dict(
                    task=name,
                    solver=solver,
                    states=len(errors.step_state),
                    state_median=float(np.median(errors.step_state)),
                    state_max=float(np.max(errors.step_state)),
                    obs_median=float(np.median(errors.step_obs)),
                    obs_max=float(np.max(errors.step_obs)),
                    reward_max=float(np.max(errors.step_reward)),
                    import_obs_max=float(np.max(errors.obs)),
                    import_reward_max=float(np.max(errors.reward)),
                    seconds=time.time() - start,
                )
            )
            print(_format_row(rows[-1]), flush=True)
    return rows


_HEADER = (
    "| task | solver | states | state err median | state err max | obs err median | obs err max "
    "| reward err max |\n|---|---|---|---|---|---|---|---|"
)


def _format_row(row: dict) -> str:
    return (
        f"| {row['task']} | {row['solver']} | {row['states']} | {row['state_median']:.1e} "
        f"| {row['state_max']:.1e} | {row['obs_median']:.1e} | {row['obs_max']:.1e} "
        f"| {row['reward_max']:.1e} |"
    )


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(registry.available_tasks()))
    parser.add_argument(
        "--solvers", nargs="+", default=["fast", "faithful"], help='names or "ITER/LS_ITER"'
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=200, help="control steps per seed")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    print(_HEADER)
    rows = one_step_table(args.tasks, args.solvers, args.seeds, args.steps)
    if args.json:
        with open(args.json, "w") as f:
            meta = dict(date=datetime.datetime.now().isoformat(), device=str(jax.devices()[0]))
            json.dump(dict(meta=meta, seeds=args.seeds, steps=args.steps, rows=rows), f, indent=2)


if __name__ == "__main__":
    main()
