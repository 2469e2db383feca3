"""PointMaze: gymnasium-robotics' `PointMaze_Large-v3` and `PointMaze_Medium-v3` (sparse reward).

Reference: gymnasium_robotics/envs/maze/{maze_v4.py, point_maze.py, point.py, maps.py} and
assets/point/point.xml (gymnasium-robotics 1.4.2). A force-actuated ball (two slide joints, no
gravity) moves in a maze of unit cells. Each episode draws a goal cell and a different start cell,
each jittered by uniform noise; the reward is 1 while the ball is within 0.45 of the goal, else 0.
The task is continuing: reaching the goal ends nothing, and the episode runs to its step limit
(800 steps of 0.01 s for Large, 600 for Medium).

The model is built as gymnasium-robotics builds it: its point.xml, with one box geom per wall cell
of the maze map and a `target` site appended to the worldbody. The XML and the two maps are
gymnasium-robotics' data (Apache 2.0), held here so that running the task does not need the
package; tests/test_envs_maze.py checks them against the installed package.

Observation: `[observation (qpos, qvel: 4), achieved_goal (qpos: 2), desired_goal (goal: 2)]`, the
flat concatenation of gymnasium-robotics' dict in that order. `info["goal"]` holds the episode's
goal, `info["success"]` is 1.0 on a step that ends within the goal radius (gymnasium-robotics'
`info["success"]`).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np

from envs import base, randomizers

# gymnasium-robotics assets/point/point.xml, unchanged.
POINT_XML = """<mujoco>
  <compiler inertiafromgeom="true" angle="radian" coordinate="local"/>
  <option timestep="0.01" gravity="0 0 0" iterations="20" integrator="Euler"/>
  <default>
    <joint damping="1" limited='false'/>
    <geom friction=".5 .1 .1" density="1000" margin="0.002" condim="1" contype="2" conaffinity="1"/>
  </default>
  <asset>
    <texture type="2d" name="groundplane" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="100" height="100"/>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1=".4 .6 .8" rgb2="0 0 0" width="800" height="800" mark="random" markrgb="1 1 1"/>
    <material name="groundplane" texture="groundplane" texrepeat="20 20"/>
    <material name="target" rgba=".6 .3 .3 1"/>
  </asset>
  <visual>
    <headlight ambient=".4 .4 .4" diffuse=".8 .8 .8" specular="0.1 0.1 0.1"/>
    <map znear=".01"/>
    <quality shadowsize="2048"/>
  </visual>
  <worldbody>
    <geom name="ground" size="40 40 0.25" pos="0 0 -0.1" type="plane" contype="1" conaffinity="0" material="groundplane"/>
    <body name="particle" pos="0 0 0">
      <geom name="particle_geom" type="sphere" size="0.1" rgba="0.0 0.0 1.0 0.0" contype="1"/>
      <site name="particle_site" pos="0.0 0.0 0.0" size="0.2" rgba="0.3 0.6 0.3 1"/>
      <joint name="ball_x" type="slide" pos="0 0 0" axis="1 0 0"/>
      <joint name="ball_y" type="slide" pos="0 0 0" axis="0 1 0"/>
    </body>
  </worldbody>
  <actuator>
    <!-- These are just dummy actuators for providing ranges -->
    <motor name="motor_x" joint="ball_x" ctrlrange="-1.0 1.0" ctrllimited="true" gear= "100"/>
    <motor name="motor_y" joint="ball_y" ctrlrange="-1.0 1.0" ctrllimited="true" gear="100"/>
  </actuator>
</mujoco>
"""

# Maze maps (gymnasium-robotics maps.LARGE_MAZE, maps.MEDIUM_MAZE): 1 is a wall cell, 0 an open cell.
# Rows run along -y, columns along +x. With no "r"/"g"/"c" cells, every open cell can hold the goal
# and the start.
LARGE_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
    (1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 1),
    (1, 0, 1, 1, 0, 1, 0, 1, 0, 1, 0, 1),
    (1, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1),
    (1, 0, 1, 1, 1, 1, 0, 1, 1, 1, 0, 1),
    (1, 0, 0, 1, 0, 1, 0, 0, 0, 0, 0, 1),
    (1, 1, 0, 1, 0, 1, 0, 1, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1),
)
MEDIUM_MAZE = (
    (1, 1, 1, 1, 1, 1, 1, 1),
    (1, 0, 0, 1, 1, 0, 0, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 1, 0, 0, 0, 1, 1, 1),
    (1, 0, 0, 1, 0, 0, 0, 1),
    (1, 0, 1, 0, 0, 1, 0, 1),
    (1, 0, 0, 0, 1, 0, 0, 1),
    (1, 1, 1, 1, 1, 1, 1, 1),
)

# PointMazeEnv's constants.
MAZE_SIZE_SCALING = 1.0  # metres per cell
MAZE_HEIGHT = 0.4  # wall height, in cells
POSITION_NOISE_RANGE = 0.25  # goal and start jitter: U(-0.25, 0.25) cells per axis
GOAL_RADIUS = 0.45  # metres: reward 1, success, (episodic variant) termination within this distance
MAX_SPEED = 5.0  # PointEnv._clip_velocity: qvel clipped to +-5 m/s before each step


def cell_xy(row: int, col: int, n_rows: int, n_cols: int, scaling: float = MAZE_SIZE_SCALING):
    """Maze.cell_rowcol_to_xy: the centre of cell (row, col), the maze centred on the origin."""
    return (col + 0.5) * scaling - n_cols / 2 * scaling, n_rows / 2 * scaling - (row + 0.5) * scaling


def open_cells(maze_map) -> np.ndarray:
    """(n, 2) centres of the open cells in row-major order: the goal and start cells of a map
    without "r"/"g"/"c" cells (Maze.make_maze's `empty_locations`)."""
    n_rows, n_cols = len(maze_map), len(maze_map[0])
    return np.array(
        [cell_xy(i, j, n_rows, n_cols) for i in range(n_rows) for j in range(n_cols) if maze_map[i][j] == 0],
        np.float64,
    )


def maze_xml(maze_map, scaling: float = MAZE_SIZE_SCALING, height: float = MAZE_HEIGHT) -> str:
    """Maze.make_maze: point.xml with a box per wall cell and the `target` site in the worldbody."""
    if any(cell not in (0, 1) for row in maze_map for cell in row):
        raise ValueError("maze maps with 'r'/'g'/'c' cells are not supported; use 0 (open) and 1 (wall)")
    root = ET.fromstring(POINT_XML)
    worldbody = root.find("worldbody")
    n_rows, n_cols = len(maze_map), len(maze_map[0])
    for i in range(n_rows):
        for j in range(n_cols):
            if maze_map[i][j] != 1:
                continue
            x, y = cell_xy(i, j, n_rows, n_cols, scaling)
            half = 0.5 * scaling
            ET.SubElement(worldbody, "geom", name=f"block_{i}_{j}", pos=f"{x} {y} {height / 2 * scaling}",
                          size=f"{half} {half} {height / 2 * scaling}", type="box", material="",
                          contype="1", conaffinity="1", rgba="0.7 0.5 0.3 1.0")
    # For rendering only; gymnasium-robotics moves it to the goal on every reset.
    ET.SubElement(worldbody, "site", name="target", pos=f"0 0 {height / 2 * scaling}",
                  size=f"{0.2 * scaling}", rgba="1 0 0 0.7", type="sphere")
    return ET.tostring(root, encoding="unicode")


class PointMaze(base.DMCEnv):
    """A gymnasium-robotics PointMaze with the sparse reward, as a Brax `Env` (no time limit).

    `CONTINUING_TASK` and `RESET_TARGET` are PointMazeEnv's `continuing_task` (True: the goal
    ends nothing; False: reaching it terminates, `done = 1`) and `reset_target` (with a continuing
    task, a reached goal is redrawn, at least 0.45 from the ball). The registered tasks use
    gymnasium-robotics' defaults, True and False.
    """

    DOMAIN = "pointmaze"
    MAZE_MAP: tuple[tuple[int, ...], ...] = ()
    CONTINUING_TASK = True
    RESET_TARGET = False

    def _xml_and_assets(self):
        return maze_xml(self.MAZE_MAP), {}

    def _setup(self) -> None:
        m = self.mj_model
        if m.nq != 2 or m.nv != 2 or m.nu != 2:
            raise ValueError(f"the point model must have 2 slide joints and 2 motors, got nq={m.nq} nu={m.nu}")
        # Every open cell is both a goal cell and a start cell (the maps have no "r"/"g"/"c" cells).
        self._goal_cells = jnp.asarray(open_cells(self.MAZE_MAP), jnp.float32)
        self._reset_cells = self._goal_cells
        if self._goal_cells.shape[0] < 2:
            raise ValueError("a maze needs at least two open cells (goal and start differ)")

    # -- sampling (MazeEnv.generate_target_goal, generate_reset_pos, add_xy_position_noise) ----

    @staticmethod
    def _noisy(key, xy):
        noise = base.uniform(key, -POSITION_NOISE_RANGE, POSITION_NOISE_RANGE, (2,))
        return xy + noise * MAZE_SIZE_SCALING

    def _sample_goal(self, key):
        cell_key, noise_key = jax.random.split(key)
        index = jax.random.randint(cell_key, (), 0, self._goal_cells.shape[0])
        return self._noisy(noise_key, self._goal_cells[index])

    def _sample_start(self, key, goal):
        """A start cell uniform among those more than half a cell from the goal, then jittered.

        gymnasium-robotics redraws a uniform cell until that holds; the accepted draw is uniform
        over the cells that pass, which is what this draws directly."""
        cell_key, noise_key = jax.random.split(key)
        far = jnp.linalg.norm(self._reset_cells - goal, axis=-1) > 0.5 * MAZE_SIZE_SCALING
        index = jax.random.categorical(cell_key, jnp.where(far, 0.0, -jnp.inf))
        return self._noisy(noise_key, self._reset_cells[index])

    # -- DMCEnv hooks -------------------------------------------------------------------------

    def _initialize_episode(self, key, data, model):
        del model
        goal_key, start_key, next_key = jax.random.split(key, 3)
        goal = self._sample_goal(goal_key)
        start = self._sample_start(start_key, goal)
        # PointEnv.reset_model: qpos = (start), qvel = 0, then mj_forward (the base class's).
        data = data.replace(qpos=start, qvel=jnp.zeros_like(data.qvel))
        info = {"goal": goal, "success": self._reached(start, goal)}
        if self.RESET_TARGET:
            info["goal_key"] = _key_data(next_key)  # the stream of redrawn goals
        return data, info

    def _get_obs(self, data, info):
        return {"observation": jnp.concatenate([data.qpos, data.qvel]), "achieved_goal": data.qpos,
                "desired_goal": info["goal"]}

    def _get_reward(self, data, action, info):
        del action
        return self._reached(data.qpos, info["goal"])

    @staticmethod
    def _reached(xy, goal):
        return (jnp.linalg.norm(xy - goal) <= GOAL_RADIUS).astype(jnp.float32)

    # -- the step: PointEnv.step and PointMazeEnv.step ------------------------------------------

    def _with_ctrl(self, state, action):
        # PointEnv.step clips the action to [-1, 1], then clips qvel to +-5 and re-forwards the state
        # (set_state) before mj_step; `refresh` recomputes what the clipped velocity changes.
        state = super()._with_ctrl(state, action)
        data = state.pipeline_state
        data = self._physics.refresh(data.replace(qvel=jnp.clip(data.qvel, -MAX_SPEED, MAX_SPEED)))
        return state.replace(pipeline_state=data)

    def _observed(self, state, data):
        # obs and reward use the goal of the step (gymnasium-robotics reads it before update_goal).
        state = super()._observed(state, data)
        goal = state.info["goal"]
        reached = self._reached(data.qpos, goal)
        info = dict(state.info, success=reached)
        done = jnp.zeros_like(reached) if self.CONTINUING_TASK else reached
        if self.CONTINUING_TASK and self.RESET_TARGET and self._goal_cells.shape[0] > 1:
            key, sub = jax.random.split(state.info["goal_key"])
            far = lambda g: jnp.linalg.norm(data.qpos - g) > GOAL_RADIUS
            redrawn, _ = randomizers.rejection_sample(sub, self._sample_goal, far)
            info["goal"] = jnp.where(reached > 0, redrawn, goal)
            info["goal_key"] = key
        return state.replace(done=done, info=info)

    # -- parity hook --------------------------------------------------------------------------

    def from_gymnasium(self, gym_env):
        """This port's State for the state of a gymnasium-robotics PointMaze env (wrapped or not).

        The integration state (qpos, qvel, ctrl, warm start, time) is copied, and the derived
        fields recomputed from it (`refresh`): what `step` reads is exactly gymnasium's state, at
        a fraction of the cost of `mjx.put_data` (which the parity sweeps would call every step).
        """
        maze_env = gym_env.unwrapped
        mj_data = maze_env.point_env.data
        fields = {f: np.asarray(getattr(mj_data, f), np.float32) for f in _HOOK_FIELDS}
        return self._from_state(fields, np.asarray(maze_env.goal, np.float32))

    @functools.cached_property
    def _from_state(self):
        def from_state(fields, goal):
            data = self._physics.make_data()
            data = self._physics.refresh(data.replace(**{f: v.astype(getattr(data, f).dtype) for f, v in fields.items()}))
            info = {"goal": goal, "success": self._reached(data.qpos, goal)}
            if self.RESET_TARGET:  # gymnasium's own stream is numpy's; any key serves
                info["goal_key"] = _key_data(jax.random.PRNGKey(0))
            obs, reward = self._observe(data, info)
            zero = jnp.zeros((), jnp.float32)
            return base.brax_base.State(pipeline_state=data, obs=obs, reward=reward, done=zero, metrics={}, info=info)

        return jax.jit(from_state)


# The state `from_gymnasium` copies from gymnasium's MjData.
_HOOK_FIELDS = ("qpos", "qvel", "ctrl", "qacc_warmstart", "time")


def _key_data(key: jax.Array) -> jax.Array:
    """Raw uint32 key data (what Brax states carry), for typed and raw keys alike."""
    return jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key


class Large(PointMaze):
    """pointmaze-large: PointMaze_Large-v3 (12 x 9 cells, 46 open), 800 steps."""

    TASK = "large"
    MAZE_MAP = LARGE_MAZE
    TIME_LIMIT = 8.0  # seconds: max_episode_steps 800 of 0.01 s


class Medium(PointMaze):
    """pointmaze-medium: PointMaze_Medium-v3 (8 x 8 cells, 26 open), 600 steps."""

    TASK = "medium"
    MAZE_MAP = MEDIUM_MAZE
    TIME_LIMIT = 6.0  # seconds: max_episode_steps 600 of 0.01 s
