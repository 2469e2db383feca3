"""Humanoid, tasks `stand`, `walk`, `run`: dm_control.suite.humanoid ported to MJX.

Reference: dm_control/suite/humanoid.py, class `Humanoid(move_speed, pure_state=False)`.
A 21-DOF humanoid on a floor is rewarded for a high head, an upright torso and small controls,
times a "don't move" term (stand) or a horizontal centre-of-mass speed term (walk 1 m/s, run
10 m/s). Episodes are 25 s of 0.025 s control steps (5 physics steps of 0.005 s) = 1000 steps.
The model loads in MJX unchanged.

Initial state: every joint is randomised by dm_control's rules (limited hinges uniform in range,
the free joint's orientation from its U[0, 1)^4 quirk, its position kept at the XML's 1.5 m), and
the draw is repeated until MuJoCo finds no contact (`physics.data.ncon > 0` in dm_control). Here
that unbounded Python loop is `randomizers.rejection_sample`, capped at
`randomizers.DEFAULT_MAX_ATTEMPTS` draws. In dm_control about 3 in 4 draws are contact-free
(1.34 draws per episode, at most 5 in 300 episodes), so the cap is never reached in practice.
"""

from __future__ import annotations

import jax.numpy as jnp
from mujoco import mjx

from envs import base, randomizers, rewards

# Height of the head (m) above which the stand reward is 1.
_STAND_HEIGHT = 1.4

# Horizontal centre-of-mass speeds (m/s) above which the move reward is 1.
_WALK_SPEED = 1.0
_RUN_SPEED = 10.0

# The free root joint's 7 qpos entries come first; joint_angles skips them.
_ROOT_QPOS = 7

# Bodies whose torso-frame positions form the `extremities` observation, in dm_control's order.
_EXTREMITIES = ("left_hand", "left_foot", "right_hand", "right_foot")


class Humanoid(base.DMCEnv):
    """The shared humanoid task; subclasses set `MOVE_SPEED` (0 means stand still)."""

    DOMAIN = "humanoid"
    TIME_LIMIT = 25.0  # seconds
    CONTROL_TIMESTEP = 0.025  # seconds: 5 physics steps of 0.005 s
    MOVE_SPEED: float = 0.0

    def _setup(self) -> None:
        self._torso = self.body_id("torso")
        self._head = self.body_id("head")
        self._extremities = [self.body_id(name) for name in _EXTREMITIES]
        self._torso_subtreelinvel = self.sensor_slice("torso_subtreelinvel")

    # -- initialize_episode -----------------------------------------------------------------

    def _initialize_episode(self, key, data, model):
        def propose(k):
            return randomizers.randomize_limited_and_rotational_joints(k, data.qpos, self.mj_model)

        def contact_free(qpos):
            # dm_control runs after_reset (mj_forward) and tests ncon; contacts only need poses.
            candidate = mjx.collision(model, mjx.kinematics(model, data.replace(qpos=qpos)))
            return randomizers.count_contacts(candidate) == 0

        qpos, _ = randomizers.rejection_sample(key, propose, contact_free)
        return data.replace(qpos=qpos), {}

    # -- Physics helpers, named as in dm_control's humanoid.Physics --------------------------

    def torso_upright(self, data):
        return data.xmat[self._torso, 2, 2]  # 'zz'

    def head_height(self, data):
        return data.xpos[self._head, 2]

    def center_of_mass_velocity(self, data):
        return data.sensordata[self._torso_subtreelinvel]

    def torso_vertical_orientation(self, data):
        return data.xmat[self._torso, 2, :]  # 'zx', 'zy', 'zz'

    @staticmethod
    def joint_angles(data):
        return data.qpos[_ROOT_QPOS:]

    def extremities(self, data):
        """End-effector positions in the torso frame: (p_limb - p_torso) @ R_torso."""
        torso_to_limbs = data.xpos[jnp.asarray(self._extremities)] - data.xpos[self._torso]
        return (torso_to_limbs @ data.xmat[self._torso]).ravel()

    # -- Task -------------------------------------------------------------------------------

    def _get_obs(self, data, info):
        del info
        return {
            "joint_angles": self.joint_angles(data),
            "head_height": self.head_height(data),
            "extremities": self.extremities(data),
            "torso_vertical": self.torso_vertical_orientation(data),
            "com_velocity": self.center_of_mass_velocity(data),
            "velocity": data.qvel,
        }

    def _get_reward(self, data, action, info):
        del info
        standing = rewards.tolerance(
            self.head_height(data), bounds=(_STAND_HEIGHT, float("inf")), margin=_STAND_HEIGHT / 4
        )
        upright = rewards.tolerance(
            self.torso_upright(data),
            bounds=(0.9, float("inf")),
            sigmoid="linear",
            margin=1.9,
            value_at_margin=0,
        )
        stand_reward = standing * upright
        small_control = rewards.tolerance(
            action, margin=1, value_at_margin=0, sigmoid="quadratic"
        ).mean()
        small_control = (4 + small_control) / 5
        horizontal_velocity = self.center_of_mass_velocity(data)[:2]
        if self.MOVE_SPEED == 0:
            dont_move = rewards.tolerance(horizontal_velocity, margin=2).mean()
            return small_control * stand_reward * dont_move
        move = rewards.tolerance(
            jnp.linalg.norm(horizontal_velocity),
            bounds=(self.MOVE_SPEED, float("inf")),
            margin=self.MOVE_SPEED,
            value_at_margin=0,
            sigmoid="linear",
        )
        move = (5 * move + 1) / 6
        return small_control * stand_reward * move


class Stand(Humanoid):
    """humanoid-stand: stand up and stay still."""

    TASK = "stand"
    MOVE_SPEED = 0.0


class Walk(Humanoid):
    """humanoid-walk: move the centre of mass horizontally at 1 m/s or faster."""

    TASK = "walk"
    MOVE_SPEED = _WALK_SPEED


class Run(Humanoid):
    """humanoid-run: move the centre of mass horizontally at 10 m/s or faster."""

    TASK = "run"
    MOVE_SPEED = _RUN_SPEED
