"""Hopper, tasks `stand` and `hop`: dm_control.suite.hopper ported to MJX.

Reference: dm_control/suite/hopper.py, class `Hopper(hopping=False|True)`. A planar one-legged
hopper must keep its torso between 0.6 m and 2 m above its foot; `stand` also rewards small
controls, `hop` rewards forward speed of 2 m/s or more. Episodes are 20 s of 0.02 s control steps
(4 physics steps of 0.005 s) = 1000 steps. The model loads in MJX unchanged.

The two foot touch sensors are acceleration-stage sensors: after a control step they hold the
contact forces of the last physics substep, as in dm_control (envs/base.py keeps that order).
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import base, randomizers, rewards

# Torso-above-foot height band (m) in which the hopper counts as standing (a hard 0/1 indicator).
_STAND_HEIGHT = 0.6
_MAX_HEIGHT = 2.0

# Forward speed (m/s) of the centre of mass at and above which the hop reward is 1.
_HOP_SPEED = 2.0

# stand: control units over which the control bonus decays.
_CONTROL_MARGIN = 1.0


class _Hopper(base.DMCEnv):
    """The shared hopper domain: initial state, observations and the `standing` term."""

    DOMAIN = "hopper"
    TIME_LIMIT = 20.0  # seconds
    CONTROL_TIMESTEP = 0.02  # seconds: 4 physics steps of 0.005 s

    def _setup(self) -> None:
        self._torso = self.body_id("torso")
        self._foot = self.body_id("foot")
        self._torso_subtreelinvel = self.sensor_slice("torso_subtreelinvel")
        self._touch_toe = self.sensor_slice("touch_toe")
        self._touch_heel = self.sensor_slice("touch_heel")

    def _initialize_episode(self, key, data, model):
        del model
        # Limited hinges U[range], the unlimited root hinge U[-pi, pi]; the root slides are kept.
        # dm_control does no collision rejection here, so the foot may start inside the floor.
        qpos = randomizers.randomize_limited_and_rotational_joints(key, data.qpos, self.mj_model)
        return data.replace(qpos=qpos), {}

    # Physics helpers named as in dm_control's hopper.Physics.
    def _height(self, data):
        # Centres of mass (xipos), not body frames.
        return data.xipos[self._torso, 2] - data.xipos[self._foot, 2]

    def _speed(self, data):
        return data.sensordata[self._torso_subtreelinvel][0]

    def _touch(self, data):
        touch = jnp.concatenate(
            [data.sensordata[self._touch_toe], data.sensordata[self._touch_heel]]
        )
        return jnp.log1p(touch)

    def _get_obs(self, data, info):
        del info
        # Horizontal position is left out to keep the task translation invariant.
        return {"position": data.qpos[1:], "velocity": data.qvel, "touch": self._touch(data)}

    def _standing(self, data):
        return rewards.tolerance(self._height(data), (_STAND_HEIGHT, _MAX_HEIGHT))


class Stand(_Hopper):
    """hopper-stand: balance upright with small controls."""

    TASK = "stand"

    def _get_reward(self, data, action, info):
        del info
        small_control = rewards.tolerance(
            action, margin=_CONTROL_MARGIN, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        small_control = (small_control + 4) / 5
        return self._standing(data) * small_control


class Hop(_Hopper):
    """hopper-hop: hop forward at 2 m/s or faster while standing."""

    TASK = "hop"

    def _get_reward(self, data, action, info):
        del action, info
        hopping = rewards.tolerance(
            self._speed(data),
            bounds=(_HOP_SPEED, float("inf")),
            margin=_HOP_SPEED / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return self._standing(data) * hopping
