"""PointMaze (envs/pointmaze.py) against gymnasium-robotics itself.

- the model, maps, cells and limits equal gymnasium-robotics' own;
- from states gymnasium-robotics reaches (random actions held for 1-20 steps, and a goal-seeking
  controller), `from_gymnasium` and our step give its obs, reward, success, termination and
  truncation;
- the reset and goal distribution (cell choice and uniform noise) is its distribution;
- `continuing_task=False`, `reset_target=True` and the wrappers' `info["success"]`.
The default selection runs pointmaze-large on MJX and cheap host-backend cases; `-m slow` sweeps
both mazes on both backends.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
import scipy.stats

pytest.importorskip("gymnasium_robotics")

import envs  # noqa: E402
from envs import parity, pointmaze, wrappers  # noqa: E402
from envs.names import EPISODE_LENGTHS  # noqa: E402

# As in conftest's test_jit: no LLVM optimisation, which halves the CPU compile time of an MJX step.
def _jit(fn):
    return jax.jit(fn, compiler_options={"xla_backend_optimization_level": 0})


OBS_TOLERANCE = 1e-4  # max |Δ| / (1 + |ref|), the DMC ports' criterion
# One step of ours against gymnasium's, same error measure. MJX: float32 arithmetic in the contact
# solve of a ball sliding along a wall gives up to 2.7e-4 (envs/README.md); in float64 the same
# steps agree with MuJoCo C to 1e-17. The host steps MuJoCo C in float64 from the float32 state.
STEP_TOLERANCE = {"mjx": 1e-3, "mujoco": 1e-4}
ALPHA = 1e-3  # per distribution test (a handful of tests, each must pass on its own)
RESETS = 2000


def _gym_maze(name, **kwargs):
    return parity.load_gymnasium(name, **kwargs).unwrapped


@pytest.fixture(scope="module")
def large_mjx():
    env = envs.make("pointmaze-large")
    return env, _jit(wrappers.TimeLimit(env, env.episode_length).step)


@pytest.fixture(scope="module")
def large_host():
    env = envs.make("pointmaze-large", backend="mujoco")
    return env, jax.jit(wrappers.TimeLimit(env, env.episode_length).step)


# ---------------------------------------------------------------------------------------------
# The model and the task constants
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", envs.SPARSE_TASKS)
def test_model_maps_and_limits_are_gymnasium_robotics(name):
    import gymnasium_robotics.envs.maze as maze_pkg
    from gymnasium_robotics.envs.maze import maps

    with open(os.path.join(os.path.dirname(maze_pkg.__file__), "../assets/point/point.xml")) as f:
        assert pointmaze.POINT_XML == f.read()
    assert [list(r) for r in pointmaze.LARGE_MAZE] == maps.LARGE_MAZE
    assert [list(r) for r in pointmaze.MEDIUM_MAZE] == maps.MEDIUM_MAZE

    env = envs.make(name, solver="faithful")
    gym_env = parity.load_gymnasium(name)
    ref, ours = gym_env.unwrapped.point_env.model, env.mj_model
    for size in ("nq", "nv", "nu", "ngeom", "nbody", "nsite"):
        assert getattr(ours, size) == getattr(ref, size), size
    for field in ("geom_type", "geom_pos", "geom_size", "geom_contype", "geom_conaffinity", "geom_margin",
                  "geom_condim", "geom_friction", "geom_bodyid", "body_mass", "dof_damping", "jnt_type",
                  "actuator_gear", "actuator_ctrlrange", "site_pos"):
        np.testing.assert_array_equal(getattr(ours, field), getattr(ref, field), err_msg=field)
    for option in ("timestep", "gravity", "iterations", "ls_iterations", "integrator", "solver", "cone"):
        np.testing.assert_array_equal(getattr(ours.opt, option), getattr(ref.opt, option), err_msg=option)
    maze = gym_env.unwrapped.maze
    cells = pointmaze.open_cells(env.MAZE_MAP)
    np.testing.assert_array_equal(cells, np.array(maze.unique_goal_locations))
    np.testing.assert_array_equal(cells, np.array(maze.unique_reset_locations))
    assert env.episode_length == gym_env.spec.max_episode_steps == EPISODE_LENGTHS[name]  # 800 (Large), 600 (Medium)
    assert (env.observation_size, env.action_size) == (8, 2)
    assert gym_env.unwrapped.reward_type == "sparse" and gym_env.unwrapped.continuing_task
    assert not gym_env.unwrapped.reset_target and env.CONTINUING_TASK and not env.RESET_TARGET
    assert env.name == name and isinstance(envs.make(name), envs.DMCEnv)


def test_registry():
    assert set(envs.SPARSE_TASKS) <= set(envs.ALL_TASKS) and set(envs.SPARSE_TASKS) <= set(envs.available_tasks())
    assert not set(envs.SPARSE_TASKS) & set(envs.TASKS)
    with pytest.raises(ValueError, match="pointmaze-large"):
        envs.make("pointmaze-huge")
    with pytest.raises(ValueError, match="r'/'g'/'c'"):
        pointmaze.maze_xml([[1, 1, 1], [1, "g", 1], [1, 1, 1]])


# ---------------------------------------------------------------------------------------------
# Rollout parity
# ---------------------------------------------------------------------------------------------


def _check(errors, backend):
    assert max(errors.obs) <= OBS_TOLERANCE, f"hook obs error {max(errors.obs):.1e}"
    assert max(errors.reward) == 0.0 and all(errors.success)
    worst = max(errors.step_obs)
    assert worst <= STEP_TOLERANCE[backend], f"one-step obs error median {np.median(errors.step_obs):.1e}, max {worst:.1e}"
    assert max(errors.step_reward) == 0.0
    assert all(errors.step_flags), f"{np.sum(~np.array(errors.step_flags))} steps differ in success/termination/truncation"


def test_random_rollout_parity_through_the_step_limit(large_mjx):
    """One random-action episode past gymnasium's 800-step truncation, on MJX."""
    env, step = large_mjx
    errors = parity.gymnasium_rollout_parity(env, "pointmaze-large", [0], env.episode_length + 10, step)
    _check(errors, "mjx")
    assert errors.truncated == 1 and errors.terminated == 0


def test_goal_reaching_rollout_parity(large_mjx):
    """Starts one cell from the goal and drives there: reward 1 and success while inside."""
    env, step = large_mjx
    errors = parity.gymnasium_rollout_parity(env, "pointmaze-large", [1], 150, step, seek_goal=True)
    _check(errors, "mjx")
    assert errors.rewarded > 50 and errors.terminated == 0  # continuing: reaching ends nothing


class _Episodic(pointmaze.Large):
    CONTINUING_TASK = False


def test_episodic_variant_terminates_at_the_goal_host():
    """gymnasium-robotics' continuing_task=False: reaching the goal terminates (done, no truncation)."""
    env = _Episodic(physics=envs.BACKENDS["mujoco"])
    step = jax.jit(wrappers.TimeLimit(env, env.episode_length).step)
    errors = parity.gymnasium_rollout_parity(env, "pointmaze-large", [2], 120, step, seek_goal=True,
                                             gym_kwargs={"continuing_task": False})
    _check(errors, "mujoco")
    assert errors.terminated >= 1


class _ResetTarget(pointmaze.Large):
    RESET_TARGET = True


def test_reset_target_redraws_a_reached_goal_host():
    env = _ResetTarget(physics=envs.BACKENDS["mujoco"])
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    goal = state.info["goal"]
    away = step(state, jnp.zeros(2))
    np.testing.assert_array_equal(away.info["goal"], goal)  # not reached: unchanged
    data = state.pipeline_state
    at_goal = state.replace(pipeline_state=data.replace(qpos=goal))
    reached = step(at_goal, jnp.zeros(2))
    assert float(reached.reward) == 1.0 and float(reached.info["success"]) == 1.0 and float(reached.done) == 0.0
    np.testing.assert_array_equal(reached.obs[-2:], goal)  # the step's obs shows the goal it reached
    new_goal = np.asarray(reached.info["goal"])
    assert np.linalg.norm(new_goal - np.asarray(reached.pipeline_state.qpos)) > pointmaze.GOAL_RADIUS
    offset = new_goal - pointmaze.open_cells(env.MAZE_MAP)
    assert np.any(np.all(np.abs(offset) <= pointmaze.POSITION_NOISE_RANGE + 1e-6, axis=-1))
    again = step(reached, jnp.zeros(2))
    np.testing.assert_array_equal(again.obs[-2:], new_goal)
    assert not np.array_equal(again.info["goal_key"], reached.info["goal_key"])


def test_success_is_carried_through_the_wrappers_host():
    """The step that truncates at the goal keeps success = 1 after the auto-reset, like truncation."""
    env = envs.make("pointmaze-large", backend="mujoco")
    wrapped = wrappers.wrap(env, batched=True)
    assert wrapped.env.episode_length == 800
    state = jax.jit(wrapped.reset)(jax.random.split(jax.random.PRNGKey(4), 2))
    goal = state.info["goal"]
    qpos = state.pipeline_state.qpos.at[0].set(goal[0])  # env 0 sits on its goal, env 1 where it started
    state = state.replace(pipeline_state=state.pipeline_state.replace(qpos=qpos),
                          info=dict(state.info, steps=jnp.array([799, 799], jnp.int32)))
    state = jax.jit(wrapped.step)(state, jnp.zeros((2, 2)))
    np.testing.assert_array_equal(state.done, [1.0, 1.0])
    np.testing.assert_array_equal(state.info["truncation"], [1.0, 1.0])
    np.testing.assert_array_equal(state.info["success"], [1.0, 0.0])
    np.testing.assert_array_equal(state.reward, [1.0, 0.0])
    assert np.all(state.info["steps"] == 0) and not np.array_equal(state.info["goal"], goal)  # fresh episodes


# ---------------------------------------------------------------------------------------------
# Reset and goal distribution
# ---------------------------------------------------------------------------------------------


def _cells_and_offsets(xy, maze_map):
    """(cell index among the open cells, offset from that cell's centre) of (n, 2) positions."""
    cells = pointmaze.open_cells(maze_map)
    index = np.argmin(np.linalg.norm(xy[:, None, :] - cells[None], axis=-1), axis=1)
    return index, xy - cells[index]


def _ours(env, n, seed):
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.PRNGKey(seed), n))
    obs = np.asarray(state.obs, np.float64)
    np.testing.assert_array_equal(obs[:, 4:6], obs[:, :2])  # achieved_goal = position
    np.testing.assert_array_equal(obs[:, 6:8], state.info["goal"])
    np.testing.assert_array_equal(obs[:, 2:4], 0.0)  # at rest
    return obs[:, 6:8], obs[:, :2]  # goals, starts


def _gymnasium(name, n, seed):
    gym_env = parity.load_gymnasium(name)
    goals, starts = [], []
    gym_env.reset(seed=seed)
    for _ in range(n):
        obs, _ = gym_env.reset()
        goals.append(obs["desired_goal"])
        starts.append(obs["achieved_goal"])
    return np.array(goals), np.array(starts)


def _uniform_cells_p(index, n_cells):
    return scipy.stats.chisquare(np.bincount(index, minlength=n_cells)).pvalue


def _same_cells_p(a, b, n_cells):
    table = np.stack([np.bincount(a, minlength=n_cells), np.bincount(b, minlength=n_cells)])
    return scipy.stats.chi2_contingency(table[:, table.sum(0) > 0]).pvalue


def _uniform_noise_p(offsets):
    r = pointmaze.POSITION_NOISE_RANGE
    p = [scipy.stats.kstest(offsets[:, k], scipy.stats.uniform(-r, 2 * r).cdf).pvalue for k in range(offsets.shape[1])]
    return float(np.min(parity.holm(np.array(p))))


def _distribution_checks(name, env):
    maze_map = env.MAZE_MAP
    n_cells = len(pointmaze.open_cells(maze_map))
    goals, starts = _ours(env, RESETS, seed=0)
    goal_cell, goal_noise = _cells_and_offsets(goals, maze_map)
    start_cell, start_noise = _cells_and_offsets(starts, maze_map)
    noise = np.concatenate([goal_noise, start_noise], axis=1)
    assert np.all(np.abs(noise) <= pointmaze.POSITION_NOISE_RANGE * (1 + 1e-6)), "noise outside [-0.25, 0.25]"
    assert np.all(goal_cell != start_cell), "the start cell must differ from the goal cell"
    # Goal uniform over the open cells; start uniform over the others, hence uniform too.
    assert _uniform_cells_p(goal_cell, n_cells) > ALPHA
    assert _uniform_cells_p(start_cell, n_cells) > ALPHA
    assert _uniform_noise_p(noise) > ALPHA
    # The same distribution as gymnasium-robotics' own resets.
    ref_goals, ref_starts = _gymnasium(name, RESETS // 4, seed=0)
    ref_goal_cell, ref_goal_noise = _cells_and_offsets(ref_goals, maze_map)
    ref_start_cell, ref_start_noise = _cells_and_offsets(ref_starts, maze_map)
    assert np.all(ref_goal_cell != ref_start_cell)
    assert _same_cells_p(goal_cell, ref_goal_cell, n_cells) > ALPHA
    assert _same_cells_p(start_cell, ref_start_cell, n_cells) > ALPHA
    ref_noise = np.concatenate([ref_goal_noise, ref_start_noise], axis=1)
    p = parity.holm(np.array([scipy.stats.ks_2samp(noise[:, k], ref_noise[:, k]).pvalue for k in range(4)]))
    assert np.min(p) > ALPHA
    # Negative controls on the same sample: a 1.2x wider jitter and a goal cell drawn twice as often
    # from the first half of the cells are both rejected.
    assert _uniform_noise_p(1.2 * noise) < ALPHA
    rng = np.random.RandomState(0)
    weights = np.where(np.arange(n_cells) < n_cells // 2, 2.0, 1.0)
    skewed = rng.choice(n_cells, RESETS, p=weights / weights.sum())
    assert _uniform_cells_p(skewed, n_cells) < ALPHA


def test_reset_distribution_is_gymnasium_robotics_host():
    """The sampling code is the backend's-independent `_initialize_episode`; the host backend
    compiles in a second."""
    _distribution_checks("pointmaze-large", envs.make("pointmaze-large", backend="mujoco"))


# ---------------------------------------------------------------------------------------------
# Slow sweeps: both mazes, both backends
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("backend", ["mjx", "mujoco"])
@pytest.mark.parametrize("name", envs.SPARSE_TASKS)
def test_parity_sweep(name, backend):
    env = envs.make(name, backend=backend)
    step = _jit(wrappers.TimeLimit(env, env.episode_length).step)
    random = parity.gymnasium_rollout_parity(env, name, [0, 1, 2], env.episode_length + 50, step)
    _check(random, backend)
    assert random.truncated == 3
    seeking = parity.gymnasium_rollout_parity(env, name, [3, 4, 5], 200, step, seek_goal=True)
    _check(seeking, backend)
    assert seeking.rewarded > 300


@pytest.mark.slow
def test_episodic_variant_mjx():
    env = _Episodic()
    step = _jit(wrappers.TimeLimit(env, env.episode_length).step)
    errors = parity.gymnasium_rollout_parity(env, "pointmaze-large", [0, 1, 2], 200, step, seek_goal=True,
                                             gym_kwargs={"continuing_task": False})
    _check(errors, "mjx")
    assert errors.terminated >= 3


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.SPARSE_TASKS)
def test_reset_distribution_mjx(name):
    _distribution_checks(name, envs.make(name))
