"""Dog, tasks `stand`, `walk`, `trot`, `run`: dm_control.suite.dog ported to MJX and MuJoCo C.

Reference: dm_control/suite/dog.py, classes `Stand` and `Move(move_speed)`. A 73-hinge dog with
38 filtered position-free actuators (`general`, dyntype filter, so `act` is state) on a floor is
rewarded for torso and pelvis heights, upright skull, torso and pelvis, and paw contact forces up
to its body weight; the move tasks multiply in a forward-speed term (walk 1, trot 3, run 9 m/s).
Episodes are 15 s of 0.015 s control steps (3 physics steps of 0.005 s) = 1000 steps.

Model: dm_control builds it with `make_model(floor_size=15 * speed, remove_ball=True)`: the ball,
target, walls and their cameras are removed; stand uses walk's floor. We call the same function.
On the `mujoco` backend the host steps that model unchanged. MJX needs two edits (envs/README.md
gives their measured cost):
- `no_ellipsoid_box_contacts`: MJX has no (ELLIPSOID, BOX) collision function. The dog has 181
  such geom pairs that pass MuJoCo's filters (teeth, skull and torso ellipsoids against the
  scapula, paw, skull and jaw boxes); the edit moves the boxes to a second contype bit, which
  removes exactly those pairs and keeps every other pair.
- `no_noslip`: dog.xml sets `noslip_iterations="4"`; MJX has no noslip solver and silently skips
  it. The edit sets 0, so the MJX model says what MJX computes.

Initial state (Stand.initialize_episode): the reference pose with the root turned to a uniform
azimuth, root velocities x, y and yaw ~ N(0, 2^2), every actuator state uniform in its ctrlrange.
No contact check, no settling steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from envs import base, rewards

_TIME_LIMIT = 15.0  # seconds (dm_control's _DEFAULT_TIME_LIMIT)

# Horizontal speeds (m/s) at which the move reward is 1 (up to twice as fast).
_WALK_SPEED = 1.0
_TROT_SPEED = 3.0
_RUN_SPEED = 9.0

# Upright reward is 1 while each local z-axis is within this many degrees of the world z.
_MIN_UPRIGHT_COSINE = math.cos(math.radians(30))

# Stand reward is 1 at torso and pelvis heights of at least this fraction of the reference pose's.
_STAND_HEIGHT_FRACTION = 0.9

# initialize_episode: root velocities qvel[0] (x), qvel[1] (y), qvel[5] (yaw) ~ N(0, this^2).
_ROOT_VELOCITY_SCALE = 2.0
_RANDOM_ROOT_DOFS = (0, 1, 5)

# Bodies whose local z-axes form `z_projection`, in dm_control's order.
_Z_PROJECTION_BODIES = ("skull", "torso", "pelvis")
# Sensors of the observation, in dm_control's order.
_INERTIAL_SENSORS = ("accelerometer", "velocimeter", "gyro")
_FOOT_FORCE_SENSORS = ("foot_L", "foot_R", "hand_L", "hand_R")
_TOUCH_SENSORS = ("palm_L", "palm_R", "sole_L", "sole_R")


def no_ellipsoid_box_contacts() -> base.ModelEdit:
    """Removes every (ellipsoid, box) collision pair and no other pair.

    dog.xml uses contype/conaffinity 0 or 1 only. Boxes move to bit 2 (1 -> 2), ellipsoids keep
    bit 1, every other geom gets both (1 -> 3). A pair collides when `contype_a & conaffinity_b`
    or `contype_b & conaffinity_a` is non-zero, so every pair keeps its old answer except
    ellipsoid-box, whose bits no longer meet.
    """

    def apply(spec: mujoco.MjSpec) -> None:
        for geom in spec.geoms:
            assert geom.contype in (0, 1) and geom.conaffinity in (0, 1), (
                "the edit assumes contype/conaffinity in {0, 1}"
            )
            if geom.type == mujoco.mjtGeom.mjGEOM_BOX:
                scale = 2
            elif geom.type == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
                scale = 1
            else:
                scale = 3
            geom.contype *= scale
            geom.conaffinity *= scale

    return base.ModelEdit(
        name="no_ellipsoid_box_contacts",
        reason="MJX has no (ELLIPSOID, BOX) collision function; the dog's 181 such pairs "
        "(teeth/skull/torso ellipsoids against scapula/paw/skull/jaw boxes) are removed, every "
        "other pair is kept.",
        apply=apply,
    )


def no_noslip() -> base.ModelEdit:
    """noslip_iterations 4 -> 0: MJX has no noslip solver (it ignores the option)."""

    def apply(spec: mujoco.MjSpec) -> None:
        spec.option.noslip_iterations = 0

    return base.ModelEdit(
        name="no_noslip",
        reason="dog.xml sets noslip_iterations=4; MJX has no noslip solver and skips it silently, "
        "so the MJX model states 0.",
        apply=apply,
    )


class Dog(base.DMCEnv):
    """The shared dog task; subclasses set `MOVE_SPEED` (0 means stand, without the move term)."""

    DOMAIN = "dog"
    MODEL_EDITS = (no_ellipsoid_box_contacts(), no_noslip())
    TIME_LIMIT = _TIME_LIMIT
    CONTROL_TIMESTEP = 0.015  # seconds: 3 physics steps of 0.005 s
    MOVE_SPEED: float = 0.0
    FLOOR_SPEED: float = 0.0  # the speed dm_control sizes the floor for (stand: walk's)

    def _xml_and_assets(self):
        return base.dm_control_model(self.DOMAIN, floor_size=_TIME_LIMIT * self.FLOOR_SPEED)

    def _setup(self) -> None:
        m = self.mj_model
        assert m.nu == m.na, "every dog actuator has a filter state"
        assert m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE and m.jnt_dofadr[0] == 0
        hinges = np.flatnonzero(m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE)
        self._hinge_qpos = jnp.asarray(m.jnt_qposadr[hinges])
        self._hinge_qvel = jnp.asarray(m.jnt_dofadr[hinges])
        self._root_quat = slice(int(m.jnt_qposadr[0]) + 3, int(m.jnt_qposadr[0]) + 7)
        self._torso = self.body_id("torso")
        self._torso_pelvis = jnp.asarray([self._torso, self.body_id("pelvis")])
        self._z_bodies = jnp.asarray([self.body_id(name) for name in _Z_PROJECTION_BODIES])
        self._torso_linvel = self.sensor_slice("torso_linvel")
        self._inertial = self._sensor_index(_INERTIAL_SENSORS)
        self._foot_forces = self._sensor_index(_FOOT_FORCE_SENSORS)
        self._touch = self._sensor_index(_TOUCH_SENSORS)
        self._act_lower, self._act_upper = (jnp.asarray(v, jnp.float32) for v in m.actuator_ctrlrange.T)
        # initialize_episode measures these on the reference pose every episode; they are the same
        # each time, so they are measured once here (float64 MuJoCo C, as dm_control).
        reference = mujoco.MjData(m)
        mujoco.mj_kinematics(m, reference)
        heights = reference.xpos[np.asarray(self._torso_pelvis), 2] * _STAND_HEIGHT_FRACTION
        self._stand_height = tuple(float(h) for h in heights)
        self._body_weight = float(-m.opt.gravity[2] * m.body_subtreemass[self._torso])

    def _sensor_index(self, names) -> jax.Array:
        """sensordata entries of the named sensors, concatenated in the given order."""
        return jnp.asarray(
            np.concatenate([np.arange(s.start, s.stop) for s in map(self.sensor_slice, names)]),
            jnp.int32,
        )

    # -- initialize_episode -----------------------------------------------------------------

    def _initialize_episode(self, key, data, model):
        del model
        azimuth_key, velocity_key, act_key = jax.random.split(key, 3)
        azimuth = base.uniform(azimuth_key, 0.0, 2 * math.pi)
        orientation = jnp.stack(
            [jnp.cos(azimuth / 2), 0.0 * azimuth, 0.0 * azimuth, jnp.sin(azimuth / 2)]
        )
        qpos = data.qpos.at[self._root_quat].set(orientation)
        root_velocity = _ROOT_VELOCITY_SCALE * jax.random.normal(velocity_key, (3,))
        qvel = data.qvel.at[jnp.asarray(_RANDOM_ROOT_DOFS)].set(root_velocity)
        act = base.uniform(act_key, self._act_lower, self._act_upper, self._act_lower.shape)
        return data.replace(qpos=qpos, qvel=qvel, act=act), {}

    # -- Physics helpers, named as in dm_control's dog.Physics -------------------------------

    def torso_pelvis_height(self, data):
        return data.xpos[self._torso_pelvis, 2]

    def z_projection(self, data):
        """Rows 'zx', 'zy', 'zz' of the skull, torso and pelvis frames, (3, 3)."""
        return data.xmat[self._z_bodies, 2, :]

    def upright(self, data):
        return self.z_projection(data)[:, 2]

    def center_of_mass_velocity(self, data):
        return data.sensordata[self._torso_linvel]

    def torso_com_velocity(self, data):
        """Centre-of-mass velocity in the torso frame."""
        return self.center_of_mass_velocity(data) @ data.xmat[self._torso]

    def joint_angles(self, data):
        return data.qpos[self._hinge_qpos]

    def joint_velocities(self, data):
        return data.qvel[self._hinge_qvel]

    # -- Task -------------------------------------------------------------------------------

    def _get_obs(self, data, info):
        del info
        return {
            "joint_angles": self.joint_angles(data),
            "joint_velocites": self.joint_velocities(data),  # dm_control's spelling
            "torso_pelvis_height": self.torso_pelvis_height(data),
            "z_projection": self.z_projection(data).ravel(),
            "torso_com_velocity": self.torso_com_velocity(data),
            "inertial_sensors": data.sensordata[self._inertial],
            "foot_forces": data.sensordata[self._foot_forces],
            "touch_sensors": data.sensordata[self._touch],
            "actuator_state": data.act,
        }

    def _reward_factors(self, data) -> list[jax.Array]:
        """Stand.get_reward_factors (and Move's forward term), each a scalar or a vector."""
        heights = self.torso_pelvis_height(data)
        factors = [
            rewards.tolerance(heights[i], bounds=(h, float("inf")), margin=h)
            for i, h in enumerate(self._stand_height)  # torso, pelvis
        ]
        factors.append(
            rewards.tolerance(
                self.upright(data),
                bounds=(_MIN_UPRIGHT_COSINE, float("inf")),
                sigmoid="linear",
                margin=_MIN_UPRIGHT_COSINE + 1,
                value_at_margin=0,
            )
        )
        factors.append(
            rewards.tolerance(
                data.sensordata[self._touch].sum(),
                bounds=(self._body_weight, float("inf")),
                margin=self._body_weight,
                sigmoid="linear",
                value_at_margin=0.9,
            )
        )
        if self.MOVE_SPEED > 0:
            forward = rewards.tolerance(
                self.torso_com_velocity(data)[0],
                bounds=(self.MOVE_SPEED, 2 * self.MOVE_SPEED),
                margin=max(1.0, self.MOVE_SPEED),
                value_at_margin=0,
                sigmoid="linear",
            )
            factors.append((4 * forward + 1) / 5)
        return factors

    def _get_reward(self, data, action, info):
        del action, info
        return jnp.prod(jnp.concatenate([jnp.ravel(f) for f in self._reward_factors(data)]))


class Stand(Dog):
    """dog-stand: stand upright at the reference pose's height."""

    TASK = "stand"
    FLOOR_SPEED = _WALK_SPEED


class Walk(Dog):
    """dog-walk: move forward at 1 to 2 m/s while standing."""

    TASK = "walk"
    MOVE_SPEED = FLOOR_SPEED = _WALK_SPEED


class Trot(Dog):
    """dog-trot: move forward at 3 to 6 m/s while standing."""

    TASK = "trot"
    MOVE_SPEED = FLOOR_SPEED = _TROT_SPEED


class Run(Dog):
    """dog-run: move forward at 9 to 18 m/s while standing."""

    TASK = "run"
    MOVE_SPEED = FLOOR_SPEED = _RUN_SPEED
