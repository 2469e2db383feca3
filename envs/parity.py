"""Parity measurements of the ports against dm_control, shared by the tests and envs/README.md.

- `rollout_parity`: run dm_control with random actions; at every state compare
  `from_dm_control(env, physics)` (obs, reward) with dm_control's time step, and, given a jitted
  `step`, our one control step against dm_control's from the same state with the same action.
- `initial_states_dm_control` + `two_sample_tests`: per-dimension KS tests of reset observations
  and qpos (a randomised joint may not show in the observation) with Holm's multiplicity
  correction.

`python -m envs.parity` prints the one-step table (median / max error per task and solver setting)
that envs/README.md quotes, e.g.

    python -m envs.parity --tasks cheetah-run --solvers fast faithful --seeds 0 1 2 --steps 200

with `--distributions`, the initial-state test's outcome per task; with `--edit-cost`, what
each task's MJX model edits cost in one control step of MuJoCo C (float64) against dm_control;
with `--gymnasium`, the PointMazes' rollout parity against gymnasium-robotics
(`gymnasium_rollout_parity`).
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

from envs import registry, wrappers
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
# What the MJX model edits cost, measured in MuJoCo C
# ---------------------------------------------------------------------------------------------


def mujoco_step(model, source, action, nstep: int, scratch=None) -> np.ndarray:
    """dm_control's legacy `Physics.step(nstep)` in MuJoCo C on `model`, from the integration state
    of the `MjData` `source` (left untouched); returns the new (qpos, qvel).

    `model` may differ from `source`'s model by edits that keep its sizes (nq, nv, na, nu)."""
    import mujoco

    data = scratch if scratch is not None else mujoco.MjData(model)
    for field in ("qpos", "qvel", "act", "qacc_warmstart"):
        getattr(data, field)[:] = getattr(source, field)
    data.time = source.time
    data.ctrl[:] = action
    mujoco.mj_step1(model, data)  # dm_control's data holds this stage already
    mujoco.mj_step2(model, data)
    for _ in range(nstep - 1):
        mujoco.mj_step(model, data)
    mujoco.mj_step1(model, data)
    return np.concatenate([data.qpos, data.qvel])


@dataclasses.dataclass
class StepErrors:
    """Per-state errors of one control step against a reference step from the same state."""

    state: list[float] = dataclasses.field(default_factory=list)  # (qpos, qvel)
    obs: list[float] = dataclasses.field(default_factory=list)
    reward: list[float] = dataclasses.field(default_factory=list)

    def add(self, state, obs, reward, ref_state, ref_obs, ref_reward) -> None:
        self.state.append(scaled_error(state, ref_state))
        self.obs.append(scaled_error(obs, ref_obs))
        self.reward.append(abs(float(reward) - float(ref_reward)))


# Labels of `edit_cost_rollout` besides the edit names: MuJoCo C on the env's own model (all edits
# and the env's solver setting), and the env's step against it and against dm_control.
EDITED_C = "edited C"
OURS_VS_EDITED_C = "ours vs edited C"
OURS_VS_DM_CONTROL = "ours vs dm_control"


def edit_cost_rollout(env, name: str, seeds: Sequence[int], n_steps: int, step_fn=None) -> dict[str, StepErrors]:
    """One-step cost of the env's `MODEL_EDITS` in MuJoCo C (float64), from dm_control states.

    At each state of random-action dm_control rollouts, one control step of dm_control's model
    with each edit alone, with all of them ("all edits"; dm_control's solver, so only the edits
    show) and with `env.mj_model` itself (`EDITED_C`: the edits and the env's solver setting),
    against dm_control's own step; observation and reward come from dm_control's own task code on
    a dm_control physics of the edited model. With `step_fn` (our jitted step), also our step
    against `EDITED_C` (what the backend adds on top of its model) and against dm_control.
    Returns {label: StepErrors}."""
    import mujoco
    from dm_control.mujoco import wrapper

    from envs import base

    xml, assets = env.unwrapped._xml_and_assets()
    edits = env.unwrapped.MODEL_EDITS
    models = {edit.name: base.load_model(xml, assets, (edit,)) for edit in edits}
    models["all edits"] = base.load_model(xml, assets, edits)
    models[EDITED_C] = env.unwrapped.mj_model
    nstep = env.unwrapped.n_substeps
    errors = {label: StepErrors() for label in models}
    if step_fn is not None:
        errors[OURS_VS_EDITED_C] = StepErrors()
        errors[OURS_VS_DM_CONTROL] = StepErrors()
    for seed in seeds:
        dm_env = load_dm_control(name, seed)
        physics, task = dm_env.physics, dm_env.task
        # The task's own Physics class around each edited model, for dm_control's obs and reward.
        edited_physics = {label: type(physics).from_model(wrapper.MjModel(m)) for label, m in models.items()}
        spec = dm_env.action_spec()
        rng = np.random.RandomState(seed)
        dm_env.reset()
        for _ in range(n_steps):
            action = rng.uniform(spec.minimum, spec.maximum).astype(np.float32)
            source = mujoco.MjData(physics.model.ptr)
            mujoco.mj_copyData(source, physics.model.ptr, physics.data.ptr)
            stepped = None
            if step_fn is not None:
                stepped = step_fn(registry.from_dm_control(env, physics, task), jnp.asarray(action))
            time_step = dm_env.step(action)
            ref = (np.concatenate([physics.data.qpos, physics.data.qvel]),
                   flat_dm_observation(time_step.observation), time_step.reward)
            edited = None
            for label, model in models.items():
                p = edited_physics[label]
                state = mujoco_step(model, source, action, nstep, p.data.ptr)
                result = (state, flat_dm_observation(task.get_observation(p)), task.get_reward(p))
                errors[label].add(*result, *ref)
                if label == EDITED_C:
                    edited = result
            if stepped is not None:
                ours = (np.concatenate([stepped.pipeline_state.qpos, stepped.pipeline_state.qvel]),
                        stepped.obs, stepped.reward)
                errors[OURS_VS_EDITED_C].add(*ours, *edited)
                errors[OURS_VS_DM_CONTROL].add(*ours, *ref)
    return errors


# ---------------------------------------------------------------------------------------------
# Initial-state distributions
# ---------------------------------------------------------------------------------------------


# The initial-state test (tests/test_envs_distribution.py) and `--distributions` use these.
DISTRIBUTION_ALPHA = 0.01  # family-wise error rate per task
# Resets per side. At this size KS (Holm over 10-160 dims) detects a CDF gap of about 0.2; a
# uniform range widened 1.5 times opens a gap of 0.33. Kept small: a cheetah reset is 200 steps.
DISTRIBUTION_SAMPLES = 200
DISTRIBUTION_SEED = 2
WRONG_RANGE_SCALE = 1.5


def initial_states_ours(env, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, obs_dim) observations and (n, nq) qpos of the wrapped, batched reset of n keys.

    The keys are `split(PRNGKey(seed), n)`, the ones the test draws in batches of 8.
    """
    reset = jax.jit(wrappers.wrap(env, batched=True).reset)
    state = reset(jax.random.split(jax.random.PRNGKey(seed), n))
    return np.asarray(state.obs, np.float64), np.asarray(state.pipeline_state.qpos, np.float64)


def initial_states_dm_control(name: str, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(n, obs_dim) observations and (n, nq) `physics.data.qpos` of n dm_control resets."""
    dm_env = load_dm_control(name, seed)
    obs, qpos = [], []
    for _ in range(n):
        obs.append(flat_dm_observation(dm_env.reset().observation))
        qpos.append(np.array(dm_env.physics.data.qpos, np.float64))
    return np.stack(obs), np.stack(qpos)


@dataclasses.dataclass
class TwoSampleResult:
    p_values: np.ndarray  # raw per-dimension KS p-values
    adjusted: np.ndarray  # Holm-adjusted p-values
    rejected: np.ndarray  # bool per dimension, at family-wise level alpha
    tested: np.ndarray  # bool per dimension: False where both samples are one constant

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


def two_sample_tests(
    ours: np.ndarray, ref: np.ndarray, alpha: float = 0.01, atol: float = 1e-4
) -> TwoSampleResult:
    """Per-dimension two-sample Kolmogorov-Smirnov tests, Holm-corrected at level `alpha`.

    A dimension on which every value of both samples lies within `atol * (1 + |c|)` of one
    constant c (dm_control's median) is a match (p = 1): KS would compare rounding noise there.
    E.g. a free-falling quadruped's accelerometer and toe force sensors read 0 after reset, as
    1e-15 in float64 and 1e-7 in float32. The bound is the observation parity criterion.
    """
    p_values = np.ones(ours.shape[1])
    tested = np.zeros(ours.shape[1], bool)
    for i in range(ours.shape[1]):
        a, b = ours[:, i], ref[:, i]
        centre = np.median(b)
        bound = atol * (1.0 + abs(centre))
        if max(np.max(np.abs(a - centre)), np.max(np.abs(b - centre))) <= bound:
            continue
        tested[i] = True
        p_values[i] = scipy.stats.ks_2samp(a, b).pvalue
    adjusted = np.ones_like(p_values)
    if np.any(tested):  # the family is the tested dimensions
        adjusted[tested] = holm(p_values[tested])
    return TwoSampleResult(p_values, adjusted, adjusted < alpha, tested)


def distribution_check(
    ours: np.ndarray,
    ref: np.ndarray,
    alpha: float = DISTRIBUTION_ALPHA,
    wrong_range_scale: float = WRONG_RANGE_SCALE,
) -> dict:
    """The test and its two negative controls on (n, dims) samples of ours and dm_control's.

    Controls: our sample widened `wrong_range_scale` times about dm_control's mean (a wrong
    range), and our first sample repeated n times (no randomisation); both must be rejected.
    """
    result = two_sample_tests(ours, ref, alpha)
    centre = np.mean(ref, axis=0)
    wrong_range = centre + wrong_range_scale * (ours - centre)
    not_random = np.repeat(ours[:1], len(ours), axis=0)
    return dict(
        dims=int(ours.shape[1]),
        tested_dims=int(np.sum(result.tested)),
        rejected=np.flatnonzero(result.rejected).tolist(),
        worst_dim=int(np.argmin(result.adjusted)),
        min_adjusted_p=float(np.min(result.adjusted)),
        wrong_range_rejected=two_sample_tests(wrong_range, ref, alpha).any_rejected,
        not_random_rejected=two_sample_tests(not_random, ref, alpha).any_rejected,
    )


# ---------------------------------------------------------------------------------------------
# gymnasium-robotics (the PointMazes)
# ---------------------------------------------------------------------------------------------


# Our task name -> the gymnasium-robotics id it ports (the sparse-reward registration).
GYMNASIUM_IDS = {"pointmaze-large": "PointMaze_Large-v3", "pointmaze-medium": "PointMaze_Medium-v3"}


def load_gymnasium(name: str, **kwargs):
    """gymnasium-robotics' own env for one of our `SPARSE_TASKS` (kwargs go to `gymnasium.make`)."""
    import contextlib
    import io

    # gymnasium-robotics prints a notice about its Adroit tasks to stderr when imported (as a plugin,
    # gymnasium imports it too); it says nothing about the mazes.
    with contextlib.redirect_stderr(io.StringIO()):
        import gymnasium
        import gymnasium_robotics

    gymnasium.register_envs(gymnasium_robotics)
    return gymnasium.make(GYMNASIUM_IDS[name], **kwargs)


def flat_goal_observation(obs) -> np.ndarray:
    """gymnasium-robotics' dict observation as our flat [observation, achieved_goal, desired_goal]."""
    return np.concatenate([np.ravel(obs[k]) for k in ("observation", "achieved_goal", "desired_goal")])


@dataclasses.dataclass
class GoalRolloutErrors:
    """Per-step results of `gymnasium_rollout_parity` (one entry per gymnasium step)."""

    obs: list[float] = dataclasses.field(default_factory=list)  # from_gymnasium vs gymnasium's obs
    reward: list[float] = dataclasses.field(default_factory=list)
    success: list[bool] = dataclasses.field(default_factory=list)  # hook's success == gymnasium's
    step_obs: list[float] = dataclasses.field(default_factory=list)  # our step vs gymnasium's step
    step_reward: list[float] = dataclasses.field(default_factory=list)
    step_flags: list[bool] = dataclasses.field(default_factory=list)  # success, terminated, truncated equal
    rewarded: int = 0  # gymnasium steps with reward 1 (so the goal was reached)
    terminated: int = 0
    truncated: int = 0


def goal_seeking_action(obs, rng, gain: float = 4.0, damping: float = 1.0, noise: float = 0.3):
    """A noisy proportional controller towards the goal: reaches it from an adjacent cell."""
    position, velocity, goal = obs["observation"][:2], obs["observation"][2:], obs["desired_goal"]
    return np.clip(gain * (goal - position) - damping * velocity + rng.normal(0, noise, 2), -1, 1)


def gymnasium_rollout_parity(env, name: str, seeds: Sequence[int], n_steps: int, step_fn: Callable | None = None,
                             seek_goal: bool = False, gym_kwargs: dict | None = None) -> GoalRolloutErrors:
    """gymnasium-robotics rollouts; at every step compares `from_gymnasium` (obs, reward, success)
    with gymnasium's step, and, given `step_fn` (the step of `wrappers.TimeLimit(env)`), our step
    from the same state with the same action (obs, reward, success, terminated, truncated).

    Actions: random in [-1.2, 1.2] (out of range on purpose: both sides clip), each held for 1-20
    steps so the ball reaches the speed limit and the walls; with `seek_goal`, each seed's episode
    starts one cell from its goal (reset options) and a noisy controller drives it there.
    An episode that ends is reset, so `n_steps` may cross the step limit.
    """
    errors = GoalRolloutErrors()
    for seed in seeds:
        gym_env = load_gymnasium(name, **(gym_kwargs or {}))
        rng = np.random.RandomState(seed)
        options = _adjacent_cells(gym_env, rng) if seek_goal else None
        obs, _ = gym_env.reset(seed=seed, options=options)
        action, hold = np.zeros(2), 0
        for _ in range(n_steps):
            if seek_goal:
                action = goal_seeking_action(obs, rng)
            elif hold == 0:
                action, hold = rng.uniform(-1.2, 1.2, 2), rng.randint(1, 21)
            hold = max(hold - 1, 0)
            action = action.astype(np.float32)
            state = registry.from_gymnasium(env, gym_env)
            elapsed = gym_env._elapsed_steps  # gymnasium's TimeLimit counter
            obs, reward, terminated, truncated, info = gym_env.step(action)
            errors.rewarded += int(reward > 0)
            errors.terminated += int(terminated)
            errors.truncated += int(truncated)
            if step_fn is not None:
                state = state.replace(info=dict(state.info, steps=jnp.asarray(elapsed, jnp.int32),
                                                truncation=jnp.zeros((), jnp.float32)))
                stepped = step_fn(state, jnp.asarray(action))
                errors.step_obs.append(scaled_error(stepped.obs, flat_goal_observation(obs)))
                errors.step_reward.append(abs(float(stepped.reward) - reward))
                truncation = bool(stepped.info["truncation"])
                errors.step_flags.append(bool(stepped.info["success"]) == info["success"]
                                         and (bool(stepped.done) and not truncation) == terminated
                                         and truncation == (truncated and not terminated))
            hooked = registry.from_gymnasium(env, gym_env)
            if not gym_env.unwrapped.reset_target:  # a redrawn goal is in gym_env, not yet in obs
                errors.obs.append(scaled_error(hooked.obs, flat_goal_observation(obs)))
                errors.reward.append(abs(float(hooked.reward) - reward))
                errors.success.append(bool(hooked.info["success"]) == info["success"])
            if terminated or truncated:
                obs, _ = gym_env.reset(options=_adjacent_cells(gym_env, rng) if seek_goal else None)
    return errors


def _adjacent_cells(gym_env, rng) -> dict:
    """Reset options placing the goal and the start in two open, horizontally adjacent cells."""
    maze_map = gym_env.unwrapped.maze.maze_map
    pairs = [(i, j) for i, row in enumerate(maze_map) for j in range(len(row) - 1)
             if row[j] != 1 and row[j + 1] != 1]
    i, j = pairs[rng.randint(len(pairs))]
    start, goal = ((i, j), (i, j + 1)) if rng.rand() < 0.5 else ((i, j + 1), (i, j))
    return {"goal_cell": np.array(goal), "reset_cell": np.array(start)}


def gymnasium_table(tasks: Sequence[str], backends: Sequence[str], seeds: Sequence[int], n_steps: int) -> list[dict]:
    """Per task and backend: the rollout parity of random and goal-seeking rollouts."""
    rows = []
    for name in tasks:
        for backend in backends:
            env = registry.make(name, backend=backend)
            step_fn = jax.jit(wrappers.TimeLimit(env, env.episode_length).step)
            start = time.time()
            for seek_goal in (False, True):
                e = gymnasium_rollout_parity(env, name, seeds, n_steps, step_fn, seek_goal=seek_goal)
                rows.append(dict(
                    task=name, backend=backend, actions="goal-seeking" if seek_goal else "random",
                    steps=len(e.step_obs), rewarded=e.rewarded, truncated=e.truncated,
                    step_obs_median=float(np.median(e.step_obs)), step_obs_max=float(np.max(e.step_obs)),
                    step_reward_max=float(np.max(e.step_reward)), step_flag_mismatches=int(np.sum(~np.array(e.step_flags))),
                    hook_obs_max=float(np.max(e.obs)), hook_reward_max=float(np.max(e.reward)),
                    hook_success_mismatches=int(np.sum(~np.array(e.success))), seconds=time.time() - start,
                ))
                print(_format_gymnasium_row(rows[-1]), flush=True)
    return rows


_GYMNASIUM_HEADER = (
    "| task | backend | actions | steps | rewarded | truncated | step obs err median | step obs err max "
    "| step reward err max | flag mismatches | hook obs err max |\n|---|---|---|---|---|---|---|---|---|---|---|"
)


def _format_gymnasium_row(row: dict) -> str:
    return (
        f"| {row['task']} | {row['backend']} | {row['actions']} | {row['steps']} | {row['rewarded']} "
        f"| {row['truncated']} | {row['step_obs_median']:.1e} | {row['step_obs_max']:.1e} "
        f"| {row['step_reward_max']:.0e} | {row['step_flag_mismatches'] + row['hook_success_mismatches']} "
        f"| {row['hook_obs_max']:.1e} |"
    )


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


def distribution_table(tasks: Sequence[str], n: int, seed: int) -> list[dict]:
    """`distribution_check` per task on n resets of ours and of dm_control's (obs, then qpos)."""
    rows = []
    for name in tasks:
        start = time.time()
        env = registry.make(name)
        ours = np.concatenate(initial_states_ours(env, n, seed), axis=1)
        ref = np.concatenate(initial_states_dm_control(name, n, seed), axis=1)
        row = dict(task=name, samples=n, obs_dims=env.observation_size, nq=env.mj_model.nq)
        row.update(distribution_check(ours, ref), seconds=time.time() - start)
        rows.append(row)
        print(_format_distribution_row(rows[-1]), flush=True)
    return rows


_DISTRIBUTION_HEADER = (
    "| task | dims (obs + qpos) | tested | min Holm p | rejected | wider range rejected "
    "| no randomisation rejected |\n|---|---|---|---|---|---|---|"
)


def _format_distribution_row(row: dict) -> str:
    dim = row["worst_dim"]
    worst = f"obs {dim}" if dim < row["obs_dims"] else f"qpos {dim - row['obs_dims']}"
    yes_no = {True: "yes", False: "**no**"}
    return (
        f"| {row['task']} | {row['dims']} ({row['obs_dims']} + {row['nq']}) "
        f"| {row['tested_dims']} | {row['min_adjusted_p']:.2g} ({worst}) "
        f"| {len(row['rejected']) or 'none'} | {yes_no[row['wrong_range_rejected']]} "
        f"| {yes_no[row['not_random_rejected']]} |"
    )


def edit_cost_table(tasks: Sequence[str], seeds: Sequence[int], n_steps: int, backend: str | None) -> list[dict]:
    """`edit_cost_rollout` per task (tasks with `MODEL_EDITS` only), one row per label."""
    rows = []
    for name in tasks:
        env = registry.make(name, backend=backend or "mjx")
        if not env.MODEL_EDITS:
            continue
        start = time.time()
        step_fn = jax.jit(env.step) if backend else None
        for label, errors in edit_cost_rollout(env, name, seeds, n_steps, step_fn).items():
            state, obs, reward = (np.asarray(e) for e in (errors.state, errors.obs, errors.reward))
            rows.append(dict(
                task=name, compared=label, states=len(state), median=float(np.median(state)),
                max=float(state.max()), share_above_1e3=float(np.mean(state > 1e-3)),
                obs_median=float(np.median(obs)), obs_max=float(obs.max()),
                obs_share_above_1e4=float(np.mean(obs > 1e-4)), reward_median=float(np.median(reward)),
                reward_max=float(reward.max()), reward_share_above_1e4=float(np.mean(reward > 1e-4)),
            ))
            print(_format_edit_row(rows[-1]), flush=True)
        rows[-1]["seconds"] = time.time() - start
    return rows


_EDIT_HEADER = (
    "| task | one control step | states | state err median | state err max | state err > 1e-3 "
    "| obs err median | obs err max | obs err > 1e-4 | reward err max | reward err > 1e-4 |"
    "\n|---|---|---|---|---|---|---|---|---|---|---|"
)


def _format_edit_row(row: dict) -> str:
    what = {EDITED_C: "MuJoCo C on the env's model vs dm_control",
            OURS_VS_EDITED_C: "ours vs MuJoCo C on the env's model",
            OURS_VS_DM_CONTROL: "ours vs dm_control"}.get(
        row["compared"], f"MuJoCo C with {row['compared']} vs dm_control")
    share = lambda key: f"{100 * row[key]:.1f} %"
    return (f"| {row['task']} | {what} | {row['states']} | {row['median']:.1e} | {row['max']:.1e} "
            f"| {share('share_above_1e3')} | {row['obs_median']:.1e} | {row['obs_max']:.1e} "
            f"| {share('obs_share_above_1e4')} | {row['reward_max']:.1e} | {share('reward_share_above_1e4')} |")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(registry.dm_control_tasks()))
    parser.add_argument(
        "--solvers", nargs="+", default=["fast", "faithful"], help='names or "ITER/LS_ITER"'
    )
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--steps", type=int, default=200, help="control steps per seed")
    parser.add_argument("--json", default=None, help="also write the rows to this JSON file")
    parser.add_argument(
        "--distributions",
        action="store_true",
        help=f"instead, the initial-state test per task ({DISTRIBUTION_SAMPLES} resets a side, "
        f"seed {DISTRIBUTION_SEED}, as in tests/test_envs_distribution.py)",
    )
    parser.add_argument(
        "--edit-cost",
        action="store_true",
        help="instead, what each task's MODEL_EDITS cost in one control step, in MuJoCo C",
    )
    parser.add_argument(
        "--edit-cost-backend",
        choices=("mjx", "mujoco"),
        default=None,
        help="with --edit-cost, also compare this backend's step with MuJoCo C on the edited model",
    )
    parser.add_argument(
        "--gymnasium",
        action="store_true",
        help="instead, the PointMaze parity against gymnasium-robotics (--tasks default: the mazes)",
    )
    parser.add_argument("--backends", nargs="+", default=["mjx", "mujoco"], help="with --gymnasium")
    args = parser.parse_args(argv)
    meta = dict(date=datetime.datetime.now().isoformat(), device=str(jax.devices()[0]))
    if args.edit_cost:
        print(_EDIT_HEADER)
        rows = edit_cost_table(args.tasks, args.seeds, args.steps, args.edit_cost_backend)
        report = dict(meta=meta, seeds=args.seeds, steps=args.steps, rows=rows)
    elif args.gymnasium:
        tasks = [t for t in args.tasks if t in GYMNASIUM_IDS] or list(registry.SPARSE_TASKS)
        print(_GYMNASIUM_HEADER)
        rows = gymnasium_table(tasks, args.backends, args.seeds, args.steps)
        report = dict(meta=meta, seeds=args.seeds, steps=args.steps, rows=rows)
    elif args.distributions:
        print(_DISTRIBUTION_HEADER)
        rows = distribution_table(args.tasks, DISTRIBUTION_SAMPLES, DISTRIBUTION_SEED)
        report = dict(meta=meta, samples=DISTRIBUTION_SAMPLES, seed=DISTRIBUTION_SEED, rows=rows)
    else:
        print(_HEADER)
        rows = one_step_table(args.tasks, args.solvers, args.seeds, args.steps)
        report = dict(meta=meta, seeds=args.seeds, steps=args.steps, rows=rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)


if __name__ == "__main__":
    main()
