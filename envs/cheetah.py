"""Cheetah, task `run`: dm_control.suite.cheetah ported to MJX.

Reference: dm_control/suite/cheetah.py, class `Cheetah`. A planar half-cheetah is rewarded
linearly for forward speed up to 10 m/s. Episodes are 10 s of single 0.01 s physics steps.
The model loads in MJX unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import base, rewards

# Running speed (m/s) at and above which the reward is 1.
_RUN_SPEED = 10.0

# initialize_episode lets the randomly posed cheetah settle for this many physics steps (2 s).
_STABILIZE_STEPS = 200


class Run(base.DMCEnv):
    """cheetah-run: run forward as fast as possible."""

    DOMAIN = "cheetah"
    TASK = "run"
    TIME_LIMIT = 10.0  # seconds

    def _setup(self) -> None:
        m = self.mj_model
        # dm_control's indexing assumes every joint has one DOF.
        assert m.nq == m.njnt, "cheetah joints must all be 1-DOF"
        limited = m.jnt_limited.astype(bool)
        self._limited_qpos = m.jnt_qposadr[limited]
        self._limited_lower, self._limited_upper = m.jnt_range[limited].T
        self._torso_subtreelinvel = self.sensor_slice("torso_subtreelinvel")

    def _initialize_episode(self, key, data, model):
        del model
        # dm_control runs this inside reset_context: mj_resetData + mj_forward (no actuation),
        # then sets qpos, then Physics.step(200). Its first mj_step2 therefore uses forces and
        # constraints computed at the reference pose; forwarding first reproduces that.
        data = self._physics.forward(data, actuation=False)
        angles = base.uniform(
            key, self._limited_lower, self._limited_upper, self._limited_lower.shape
        )
        data = data.replace(qpos=data.qpos.at[self._limited_qpos].set(angles))
        data = self._physics.step(data, _STABILIZE_STEPS)
        return data.replace(time=jnp.zeros_like(data.time)), {}

    def _get_obs(self, data, info):
        del info
        # Horizontal position is left out to keep the task translation invariant.
        return {"position": data.qpos[1:], "velocity": data.qvel}

    def _get_reward(self, data, action, info):
        del action, info
        speed = data.sensordata[self._torso_subtreelinvel][0]
        return rewards.tolerance(
            speed,
            bounds=(_RUN_SPEED, float("inf")),
            margin=_RUN_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
