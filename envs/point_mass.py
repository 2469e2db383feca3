"""Point mass, task `easy`: dm_control.suite.point_mass ported to MJX (one of our two test tasks).

Reference: dm_control/suite/point_mass.py, class `PointMass(randomize_gains=False)`.
A 2-D point mass driven through two fixed tendons must reach a target at the origin. Episodes are
20 s of 0.02 s steps = 1000 control steps.
"""

from __future__ import annotations

import jax.numpy as jnp

from envs import base, randomizers, rewards

# Reward (PointMass.get_reward): control units over which the control cost decays.
_CONTROL_MARGIN = 1.0


class Easy(base.DMCEnv):
    """point_mass-easy: move the mass onto the target; actuator gains are not randomised."""

    DOMAIN = "point_mass"
    TASK = "easy"
    TIME_LIMIT = 20.0  # seconds

    def _setup(self) -> None:
        self._target = self.geom_id("target")
        self._pointmass = self.geom_id("pointmass")
        self._target_size = float(self.mj_model.geom_size[self._target, 0])  # metres

    def _initialize_episode(self, key, data, model):
        del model
        qpos = randomizers.randomize_limited_and_rotational_joints(key, data.qpos, self.mj_model)
        return data.replace(qpos=qpos), {}

    def _get_obs(self, data, info):
        del info
        return {"position": data.qpos, "velocity": data.qvel}

    def _get_reward(self, data, action, info):
        del info
        mass_to_target = data.geom_xpos[self._target] - data.geom_xpos[self._pointmass]
        near_target = rewards.tolerance(
            jnp.linalg.norm(mass_to_target),
            bounds=(0, self._target_size),
            margin=self._target_size,
        )
        control_reward = rewards.tolerance(
            action, margin=_CONTROL_MARGIN, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        small_control = (control_reward + 4) / 5
        return near_target * small_control
