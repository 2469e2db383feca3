"""Walker, task `run`: dm_control.suite.walker ported to MJX.

Reference: dm_control/suite/walker.py, class `PlanarWalker(move_speed=8)`. A planar biped is
rewarded for keeping its torso high and upright while its centre of mass moves forward at 8 m/s or
more. Episodes are 25 s of 0.025 s control steps (10 physics steps of 0.0025 s) = 1000 steps.
The model loads in MJX unchanged.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import base, randomizers, rewards

# Torso height (m) at and above which the walker counts as standing.
_STAND_HEIGHT = 1.2

# Forward speed (m/s) of the centre of mass at and above which the move reward is 1.
_RUN_SPEED = 8.0

# Body 0 is the world; dm_control's `orientations` reads every body after it.
_FIRST_BODY = 1


class Run(base.DMCEnv):
    """walker-run: run forward at 8 m/s or faster while staying tall and upright."""

    DOMAIN = "walker"
    TASK = "run"
    TIME_LIMIT = 25.0  # seconds
    CONTROL_TIMESTEP = 0.025  # seconds: 10 physics steps of 0.0025 s

    def _setup(self) -> None:
        self._torso = self.body_id("torso")
        self._torso_subtreelinvel = self.sensor_slice("torso_subtreelinvel")

    def _initialize_episode(self, key, data, model):
        del model
        # Limited hinges U[range], the unlimited root hinge U[-pi, pi]; the root slides are kept,
        # so the walker starts at the reference height in a random pose (no settling steps).
        qpos = randomizers.randomize_limited_and_rotational_joints(key, data.qpos, self.mj_model)
        return data.replace(qpos=qpos), {}

    # Physics helpers named as in dm_control's walker.Physics.
    def _torso_upright(self, data):
        return data.xmat[self._torso, 2, 2]  # 'zz'

    def _torso_height(self, data):
        return data.xpos[self._torso, 2]

    def _horizontal_velocity(self, data):
        return data.sensordata[self._torso_subtreelinvel][0]

    @staticmethod
    def _orientations(data):
        # xmat[1:, ['xx', 'xz']].ravel(): per body (xx, xz), bodies in model order.
        return data.xmat[_FIRST_BODY:, 0, :][:, jnp.array([0, 2])].ravel()

    def _get_obs(self, data, info):
        del info
        return {
            "orientations": self._orientations(data),
            "height": self._torso_height(data),
            "velocity": data.qvel,
        }

    def _get_reward(self, data, action, info):
        del action, info
        standing = rewards.tolerance(
            self._torso_height(data),
            bounds=(_STAND_HEIGHT, float("inf")),
            margin=_STAND_HEIGHT / 2,
        )
        upright = (1 + self._torso_upright(data)) / 2
        stand_reward = (3 * standing + upright) / 4
        move_reward = rewards.tolerance(
            self._horizontal_velocity(data),
            bounds=(_RUN_SPEED, float("inf")),
            margin=_RUN_SPEED / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return stand_reward * (5 * move_reward + 1) / 6
