"""Fish, task `swim`: dm_control.suite.fish ported to MJX.

Reference: dm_control/suite/fish.py, class `Swim`. A fish with a free root, a two-segment tail and
two fins swims in a fluid (inertia-box model, density 5000, no gravity) towards a target sphere.
The reward is mostly for the mouth being inside the target, partly for being upright. Episodes are
40 s of 0.04 s control steps (10 physics steps of 0.004 s) = 1000 steps.

Target: dm_control moves the target geom itself (`model.geom_pos['target']`) every episode. A
jitted MJX model is shared by the whole batch, so here the target position is a per-episode task
variable in `State.info["target"]`, and the observation reads it from there. The target never
touches the dynamics (contacts are off, see below), so only the observation and reward see it.
`State.pipeline_state.geom_xpos` keeps the XML's target position; renderers should draw
`info["target"]`.

Model edit: fish.xml disables constraints (`<flag constraint="disable"/>`), so MuJoCo never runs
collision detection and `ncon` is always 0. MJX still builds every geom pair's collision
function regardless of flags, and has none for ellipsoid-box (`torso_massive`, the invisible
box that carries the fish's mass, against the `tail2` ellipsoid). We set contype = conaffinity = 0
on every geom; for MuJoCo that changes nothing (trajectories are bitwise identical, see
envs/README.md), for MJX it removes the unsupported pair and all collision work.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco

from envs import base, rewards

# Hinges observed by joint_angles, in dm_control's _JOINTS order.
_JOINTS = (
    "tail1",
    "tail_twist",
    "tail2",
    "finright_roll",
    "finright_pitch",
    "finleft_roll",
    "finleft_pitch",
)

# initialize_episode: each joint angle ~ U(-0.2, 0.2) radians.
_JOINT_INIT_RANGE = 0.2

# initialize_episode: target position (m) ~ U(box), per axis.
_TARGET_LOW = (-0.4, -0.4, 0.1)
_TARGET_HIGH = (0.4, 0.4, 0.3)


def remove_collision_pairs() -> base.ModelEdit:
    """Makes every geom non-colliding, as MuJoCo treats them anyway without constraints."""

    def apply(spec: mujoco.MjSpec) -> None:
        assert spec.option.disableflags & int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT), (
            "this edit is only a no-op for models whose constraints are disabled"
        )
        for geom in spec.geoms:
            geom.contype = 0
            geom.conaffinity = 0

    return base.ModelEdit(
        name="remove_collision_pairs",
        reason="fish.xml disables constraints, so MuJoCo never runs collision detection; MJX "
        "still builds a collision function for every geom pair and has none for (ELLIPSOID, BOX). "
        "With contype = conaffinity = 0 on every geom there are no pairs; MuJoCo's dynamics are "
        "unchanged (bitwise).",
        apply=apply,
    )


class Swim(base.DMCEnv):
    """fish-swim: bring the mouth into a randomly placed target while staying upright."""

    DOMAIN = "fish"
    TASK = "swim"
    MODEL_EDITS = (remove_collision_pairs(),)
    TIME_LIMIT = 40.0  # seconds
    CONTROL_TIMESTEP = 0.04  # seconds: 10 physics steps of 0.004 s

    def _setup(self) -> None:
        self._torso = self.body_id("torso")
        self._mouth = self.geom_id("mouth")
        self._root_qpos = self.joint_qpos_address("root")
        self._joint_qpos = jnp.asarray([self.joint_qpos_address(name) for name in _JOINTS])
        # Reward: the mouth is "in" the target when closer than the sum of the two radii (m).
        self._radii = float(self.mj_model.geom_size[[self._mouth, self.geom_id("target")], 0].sum())

    def _initialize_episode(self, key, data, model):
        del model
        quat_key, joint_key, target_key = jax.random.split(key, 3)
        quat = jax.random.normal(quat_key, (4,))
        qpos = data.qpos.at[self._root_qpos + 3 : self._root_qpos + 7].set(
            quat / jnp.linalg.norm(quat)
        )
        angles = base.uniform(joint_key, -_JOINT_INIT_RANGE, _JOINT_INIT_RANGE, (len(_JOINTS),))
        qpos = qpos.at[self._joint_qpos].set(angles)
        target = base.uniform(target_key, jnp.asarray(_TARGET_LOW), jnp.asarray(_TARGET_HIGH), (3,))
        return data.replace(qpos=qpos), {"target": target}

    def _info_from_dm_control(self, physics, task):
        del task
        return {"target": physics.named.model.geom_pos["target"].copy()}

    # -- Physics helpers, named as in dm_control's fish.Physics ------------------------------

    def upright(self, data):
        return data.xmat[self._torso, 2, 2]  # 'zz'

    def joint_angles(self, data):
        return data.qpos[self._joint_qpos]

    def mouth_to_target(self, data, target):
        """Mouth-to-target vector in the mouth's frame; the target is a world-body geom."""
        return (target - data.geom_xpos[self._mouth]) @ data.geom_xmat[self._mouth]

    # -- Task -------------------------------------------------------------------------------

    def _get_obs(self, data, info):
        return {
            "joint_angles": self.joint_angles(data),
            "upright": self.upright(data),
            "target": self.mouth_to_target(data, info["target"]),
            "velocity": data.qvel,
        }

    def _get_reward(self, data, action, info):
        del action
        in_target = rewards.tolerance(
            jnp.linalg.norm(self.mouth_to_target(data, info["target"])),
            bounds=(0, self._radii),
            margin=2 * self._radii,
        )
        is_upright = 0.5 * (self.upright(data) + 1)
        return (7 * in_target + is_upright) / 8
