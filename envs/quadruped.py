"""Quadruped, tasks `walk` and `run`: dm_control.suite.quadruped ported to MJX.

Reference: dm_control/suite/quadruped.py, class `Move(desired_speed)`. A four-legged ant-like body
(16 hinges, 12 filter-activation position actuators) is rewarded for torso-frame forward speed
(walk 0.5 m/s, run 5 m/s) times uprightness. Episodes are 20 s of 0.02 s control steps (4 physics
steps of 0.005 s) = 1000 steps.

Model: dm_control builds it with `make_model(floor_size=time_limit * speed)`: walls, ball, target
site, terrain heightfield and rangefinders are removed, and the floor is 10 m (walk) or 100 m (run)
wide. We call the same function, so the model is dm_control's; it loads in MJX unchanged.

Observations read acceleration-stage sensors (accelerometer, toe force/torque). After a control
step dm_control's sensordata holds them from the last substep's `mj_step2`, and base.MjxPhysics
reproduces exactly that staleness.

Initial state: a uniformly random orientation (normalised N(0, 1)^4), joints at the reference pose,
and the torso lifted from z = 0 in 1 cm steps until MuJoCo finds no contact
(`_find_non_contacting_height`, at most 10,000 steps).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
from dm_control.suite import common
from dm_control.suite import quadruped as dm_quadruped
from mujoco import mjx

from envs import base, randomizers, rewards

# Horizontal speeds (m/s) above which the move reward is 1.
_WALK_SPEED = 0.5
_RUN_SPEED = 5.0

# _find_non_contacting_height: the torso is raised in steps of this many metres, at most this often.
_HEIGHT_STEP = 0.01
_MAX_HEIGHT_STEPS = 10_000

# Toe bodies, in dm_control's _TOES order (used by toe_positions; no walk/run observation).
_TOES = ("toe_front_left", "toe_back_left", "toe_back_right", "toe_front_right")


def _sensor_ids(mj_model: mujoco.MjModel, *sensor_types: mujoco.mjtSensor) -> list[int]:
    """Ids of the sensors of the given types, in id order (dm_control's _get_sensor_names)."""
    wanted = {int(t) for t in sensor_types}
    return [i for i in range(mj_model.nsensor) if int(mj_model.sensor_type[i]) in wanted]


class Move(base.DMCEnv):
    """The shared quadruped task; subclasses set `DESIRED_SPEED`."""

    DOMAIN = "quadruped"
    TIME_LIMIT = 20.0  # seconds
    CONTROL_TIMESTEP = 0.02  # seconds: 4 physics steps of 0.005 s
    DESIRED_SPEED: float = 0.0

    def _xml_and_assets(self):
        # walk() and run() call make_model(floor_size=_DEFAULT_TIME_LIMIT * speed).
        xml = dm_quadruped.make_model(floor_size=self.TIME_LIMIT * self.DESIRED_SPEED)
        return xml.decode(), dict(common.ASSETS)

    def _setup(self) -> None:
        m = self.mj_model
        self._torso = self.body_id("torso")
        self._toes = [self.body_id(name) for name in _TOES]
        self._floor = self.geom_id("floor")
        self._root_qpos = self.joint_qpos_address("root")
        hinges = [j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
        self._hinge_qpos = jnp.asarray(m.jnt_qposadr[hinges])
        self._hinge_qvel = jnp.asarray(m.jnt_dofadr[hinges])
        self._velocimeter = self.sensor_slice("velocimeter")
        self._imu = self._sensordata_index(
            mujoco.mjtSensor.mjSENS_GYRO, mujoco.mjtSensor.mjSENS_ACCELEROMETER
        )
        self._force_torque = self._sensordata_index(
            mujoco.mjtSensor.mjSENS_FORCE, mujoco.mjtSensor.mjSENS_TORQUE
        )

    def _sensordata_index(self, *sensor_types) -> jax.Array:
        """sensordata entries of all sensors of these types, in sensor id order."""
        m = self.mj_model
        ids = _sensor_ids(m, *sensor_types)
        assert ids, f"no sensors of types {sensor_types}"
        return jnp.asarray(
            [k for i in ids for k in range(m.sensor_adr[i], m.sensor_adr[i] + m.sensor_dim[i])],
            jnp.int32,
        )

    # -- initialize_episode -----------------------------------------------------------------

    def _initialize_episode(self, key, data, model):
        orientation = jax.random.normal(key, (4,))
        orientation = orientation / jnp.linalg.norm(orientation)
        return self._find_non_contacting_height(data, model, orientation), {}

    def _find_non_contacting_height(self, data, model, orientation, x_pos=0.0, y_pos=0.0):
        """dm_control's `_find_non_contacting_height`: the first z = 0, 0.01, ... with ncon == 0.

        Each try in dm_control resets the data (joints at the reference pose, zero velocity) and
        sets the root; `data` here is already that reset state. dm_control tries every height from
        0; we start the same upward loop at `_lowest_height_worth_trying`, below which a floor
        contact is certain, so the result is the same height at a few collision calls instead of
        about 80.
        """

        def at_height(steps):
            z = steps.astype(jnp.float32) * _HEIGHT_STEP
            root = jnp.concatenate([jnp.stack([x_pos, y_pos, z]).astype(jnp.float32), orientation])
            qpos = data.qpos.at[self._root_qpos : self._root_qpos + 7].set(root)
            return data.replace(qpos=qpos)

        def collide(d):
            # ncon only needs the geom poses: kinematics, then collision detection.
            return mjx.collision(model, mjx.kinematics(model, d))

        def has_contact(steps):
            return randomizers.count_contacts(collide(at_height(steps))) > 0

        at_zero = collide(at_height(jnp.zeros((), jnp.int32)))
        first = self._lowest_height_worth_trying(at_zero._impl.contact)
        # Carries (the last height tried, whether it touches), so that the test runs in the body: a
        # batched predicate would be evaluated again inside the body (randomizers.rejection_sample).
        def next_height(carry):
            tried, _ = carry
            return tried + 1, has_contact(tried + 1)

        tried, touches = jax.lax.while_loop(
            lambda c: jnp.logical_and(c[1], c[0] + 1 <= _MAX_HEIGHT_STEPS), next_height, (first - 1, jnp.bool_(True))
        )
        return at_height(jnp.where(touches, tried + 1, tried))

    def _lowest_height_worth_trying(self, contact_at_zero) -> jax.Array:
        """The number of height steps below which some floor contact surely remains.

        Raising the body by z moves every floor (plane) contact's signed distance by exactly z and
        leaves body-body distances unchanged, so a floor contact at depth `includemargin - dist`
        persists for every lower z. One step of slack absorbs float rounding; the loop then
        checks the real contacts from there on, so the height found is dm_control's.
        """
        on_floor = jnp.any(contact_at_zero.geom == self._floor, axis=-1)
        depth = jnp.where(on_floor, contact_at_zero.includemargin - contact_at_zero.dist, 0.0)
        steps = jnp.floor(jnp.max(depth, initial=0.0) / _HEIGHT_STEP).astype(jnp.int32) - 1
        return jnp.maximum(steps, 0)

    # -- Physics helpers, named as in dm_control's quadruped.Physics -------------------------

    def torso_upright(self, data):
        return data.xmat[self._torso, 2, 2]  # 'zz'

    def torso_velocity(self, data):
        """Torso velocity in its own frame (velocimeter)."""
        return data.sensordata[self._velocimeter]

    def egocentric_state(self, data):
        """Hinge angles, hinge velocities and actuator activations."""
        return jnp.concatenate(
            [data.qpos[self._hinge_qpos], data.qvel[self._hinge_qvel], data.act]
        )

    def toe_positions(self, data):
        """Toe positions in the torso frame (not observed by walk/run)."""
        torso_to_toe = data.xpos[jnp.asarray(self._toes)] - data.xpos[self._torso]
        return torso_to_toe @ data.xmat[self._torso]

    def force_torque(self, data):
        """Toe force/torque sensors, arcsinh-scaled."""
        return jnp.arcsinh(data.sensordata[self._force_torque])

    def imu(self, data):
        """Gyro and accelerometer readings, in sensor id order (accelerometer first)."""
        return data.sensordata[self._imu]

    # -- Task -------------------------------------------------------------------------------

    def _get_obs(self, data, info):
        del info
        return {
            "egocentric_state": self.egocentric_state(data),
            "torso_velocity": self.torso_velocity(data),
            "torso_upright": self.torso_upright(data),
            "imu": self.imu(data),
            "force_torque": self.force_torque(data),
        }

    def _get_reward(self, data, action, info):
        del action, info
        move_reward = rewards.tolerance(
            self.torso_velocity(data)[0],
            bounds=(self.DESIRED_SPEED, float("inf")),
            margin=self.DESIRED_SPEED,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return _upright_reward(self.torso_upright(data)) * move_reward


def _upright_reward(torso_upright, deviation_angle=0.0):
    """1 when the torso z-axis is within `deviation_angle` degrees of vertical, 0 upside down."""
    deviation = math.cos(math.radians(deviation_angle))
    return rewards.tolerance(
        torso_upright,
        bounds=(deviation, float("inf")),
        sigmoid="linear",
        margin=1 + deviation,
        value_at_margin=0,
    )


class Walk(Move):
    """quadruped-walk: move forward at 0.5 m/s or faster."""

    TASK = "walk"
    DESIRED_SPEED = _WALK_SPEED


class Run(Move):
    """quadruped-run: move forward at 5 m/s or faster."""

    TASK = "run"
    DESIRED_SPEED = _RUN_SPEED
