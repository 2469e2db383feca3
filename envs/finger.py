"""Finger, task `turn_hard`: dm_control.suite.finger ported to MJX.

Reference: dm_control/suite/finger.py, class `Turn(target_radius=0.03)`. A two-link planar finger
must turn a free-spinning body on a hinge until the body's tip lies inside a small target circle;
the reward is sparse (1 inside, 0 outside). Episodes are 20 s of 0.02 s control steps (2 physics
steps of 0.01 s) = 1000 steps. The model loads in MJX unchanged.

The per-episode target. dm_control moves the `target` site of the *model* each episode
(`physics.named.model.site_pos['target', ['x', 'z']]`) and sets its radius, and observations read
it back through the `target` framepos sensor. An MJX model is shared by every element of a batch,
so this port never edits it: the target's world (x, z) lives in `State.info["target"]`, and the
observations and reward that dm_control derives from the site (`target_position`,
`dist_to_target`) are computed from that. The model's own `target` site and sensor keep the XML
value and are never read. `from_dm_control` reads the target back from the dm_control model.

Initial state. As in dm_control, the target angle is drawn first, then all three joints are redrawn
until the pose has no contact. dm_control raises after 1000 colliding tries; the bounded on-device
loop instead keeps the 1000th proposal. About 92 % of proposals are collision-free (measured with
dm_control), so the cap is never reached in practice.

All other observations are functions of sensors, as in dm_control (the XML's comment explains why:
finite differencing); the touch sensors are acceleration-stage, see envs/base.py.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from envs import base, randomizers

# Radius (m) of the target circle in turn_hard (dm_control's _HARD_TARGET_SIZE).
_TARGET_RADIUS = 0.03

# dm_control's _set_random_joint_angles gives up (and raises) after this many tries.
_MAX_INIT_ATTEMPTS = 1000


class TurnHard(base.DMCEnv):
    """finger-turn_hard: turn the spinner until its tip touches a randomly placed small target."""

    DOMAIN = "finger"
    TASK = "turn_hard"
    TIME_LIMIT = 20.0  # seconds
    CONTROL_TIMESTEP = 0.02  # seconds: 2 physics steps of 0.01 s

    def _setup(self) -> None:
        m = self.mj_model
        sensors = ("proximal", "distal", "proximal_velocity", "distal_velocity", "hinge_velocity")
        self._sensors = {name: self.sensor_slice(name) for name in sensors}
        self._tip = self.sensor_slice("tip")
        self._spinner = self.sensor_slice("spinner")
        self._touch = (self.sensor_slice("touchtop"), self.sensor_slice("touchbottom"))

        # The target lies on the circle swept by the spinner's tip: centred on the hinge anchor,
        # radius geom_size['cap1'].sum(). dm_control reads data.xanchor['hinge'] at reset; the
        # spinner hangs directly from the world, so that anchor never moves and is read once here.
        spinner = self.body_id("spinner")
        assert m.body_parentid[spinner] == 0, "finger: the spinner must be a child of the world"
        hinge = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "hinge")
        host_data = mujoco.MjData(m)
        mujoco.mj_kinematics(m, host_data)
        self._hinge_xz = jnp.asarray(host_data.xanchor[hinge][[0, 2]], jnp.float32)
        self._target_orbit = float(m.geom_size[self.geom_id("cap1")].sum())  # metres

    # -- initial state ----------------------------------------------------------------------

    def _initialize_episode(self, key, data, model):
        target_key, joints_key = jax.random.split(key)
        # Turn.initialize_episode: a target angle U[-pi, pi) on the tip's orbit (0 = straight up).
        angle = base.uniform(target_key, -jnp.pi, jnp.pi)
        target = self._hinge_xz + self._target_orbit * jnp.stack([jnp.sin(angle), jnp.cos(angle)])

        # _set_random_joint_angles: redraw all joints until the pose has no contact (ncon == 0).
        def propose(k):
            return randomizers.randomize_limited_and_rotational_joints(k, data.qpos, self.mj_model)

        def collision_free(qpos):
            # Contacts depend on positions only: kinematics + collision, not a full forward.
            posed = mjx.collision(model, mjx.kinematics(model, data.replace(qpos=qpos)))
            return randomizers.count_contacts(posed) == 0

        qpos, _ = randomizers.rejection_sample(
            joints_key, propose, collision_free, _MAX_INIT_ATTEMPTS
        )
        return data.replace(qpos=qpos), {"target": target}

    def _info_from_dm_control(self, physics, task):
        del task
        return {"target": physics.named.model.site_pos["target", ["x", "z"]].copy()}

    # -- Physics helpers named as in dm_control's finger.Physics ----------------------------

    def _sensor(self, data, name):
        return data.sensordata[self._sensors[name]]

    def _spinner_xz(self, data):
        return data.sensordata[self._spinner][jnp.array([0, 2])]

    def _tip_position(self, data):
        """(x, z) of the spinner's tip relative to the hinge."""
        return data.sensordata[self._tip][jnp.array([0, 2])] - self._spinner_xz(data)

    def _bounded_position(self, data):
        """Finger joint angles, with the spinner's hinge angle replaced by its tip position."""
        joints = jnp.concatenate([self._sensor(data, "proximal"), self._sensor(data, "distal")])
        return jnp.concatenate([joints, self._tip_position(data)])

    def _velocity(self, data):
        names = ("proximal_velocity", "distal_velocity", "hinge_velocity")
        return jnp.concatenate([self._sensor(data, name) for name in names])

    def _touch_signals(self, data):
        return jnp.log1p(jnp.concatenate([data.sensordata[s] for s in self._touch]))

    def _target_position(self, data, info):
        """(x, z) of the target relative to the hinge; dm_control reads the moved site's sensor."""
        return info["target"] - self._spinner_xz(data)

    def _to_target(self, data, info):
        return self._target_position(data, info) - self._tip_position(data)

    def _dist_to_target(self, data, info):
        """Signed distance from the tip to the target circle's edge; negative is inside."""
        return jnp.linalg.norm(self._to_target(data, info)) - _TARGET_RADIUS

    # -- Task.get_observation / get_reward --------------------------------------------------

    def _get_obs(self, data, info):
        return {
            "position": self._bounded_position(data),
            "velocity": self._velocity(data),
            "touch": self._touch_signals(data),
            "target_position": self._target_position(data, info),
            "dist_to_target": self._dist_to_target(data, info),
        }

    def _get_reward(self, data, action, info):
        del action
        return (self._dist_to_target(data, info) <= 0).astype(jnp.float32)
