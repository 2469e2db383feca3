"""Cartpole, task `balance`: dm_control.suite.cartpole ported to MJX (one of our two test tasks).

Reference: dm_control/suite/cartpole.py, class `Balance(swing_up=False, sparse=False)`.
A cart on a rail carries one hinged pole; the reward is smooth (upright * centred * small control
* small angular velocity). The model uses the RK4 integrator with contacts disabled, so dm_control's
step is `mj_step` then `mj_step1` (handled in base.MjxPhysics).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import base, rewards

# Initial state of `balance` (Balance.initialize_episode with swing_up=False).
_CART_INIT_RANGE = 0.1  # metres: slider ~ U(-0.1, 0.1)
_POLE_INIT_RANGE = 0.034  # radians: hinge ~ U(-0.034, 0.034)
_INIT_VELOCITY_STD = 0.01  # qvel ~ 0.01 * N(0, 1), to break symmetry

# Smooth reward (Balance._get_reward with sparse=False).
_CENTERED_MARGIN = 2.0  # metres of cart offset over which `centered` decays
_CONTROL_MARGIN = 1.0  # control units
_ANGULAR_VELOCITY_MARGIN = 5.0  # rad/s

# Bodies: 0 world, 1 cart, 2.. poles (dm_control indexes xmat[2:]).
_FIRST_POLE_BODY = 2


class Balance(base.DMCEnv):
    """cartpole-balance: keep a near-upright pole balanced for 1000 steps of 10 ms."""

    DOMAIN = "cartpole"
    TASK = "balance"
    MODEL_EDITS = (base.disable_energy_flag(),)
    TIME_LIMIT = 10.0  # seconds; 1000 control steps of one 0.01 s RK4 physics step

    def _setup(self) -> None:
        self._slider = self.joint_qpos_address("slider")

    def _initialize_episode(self, key, data, model):
        del model
        cart_key, pole_key, vel_key = jax.random.split(key, 3)
        nv = self.mj_model.nv
        qpos = data.qpos.at[self._slider].set(
            base.uniform(cart_key, -_CART_INIT_RANGE, _CART_INIT_RANGE)
        )
        qpos = qpos.at[1:].set(base.uniform(pole_key, -_POLE_INIT_RANGE, _POLE_INIT_RANGE, (nv - 1,)))
        qvel = _INIT_VELOCITY_STD * jax.random.normal(vel_key, (nv,))
        return data.replace(qpos=qpos, qvel=qvel), {}

    # Physics helpers named as in dm_control's cartpole.Physics.
    def _cart_position(self, data):
        return data.qpos[self._slider]

    @staticmethod
    def _pole_angle_cosine(data):
        return data.xmat[_FIRST_POLE_BODY:, 2, 2]  # 'zz'

    def _get_obs(self, data, info):
        del info
        zz_xz = jnp.stack([data.xmat[_FIRST_POLE_BODY:, 2, 2], data.xmat[_FIRST_POLE_BODY:, 0, 2]], -1)
        bounded_position = jnp.concatenate([self._cart_position(data)[None], zz_xz.ravel()])
        return {"position": bounded_position, "velocity": data.qvel}

    def _get_reward(self, data, action, info):
        del info
        upright = (self._pole_angle_cosine(data) + 1) / 2
        centered = rewards.tolerance(self._cart_position(data), margin=_CENTERED_MARGIN)
        centered = (1 + centered) / 2
        small_control = rewards.tolerance(
            action, margin=_CONTROL_MARGIN, value_at_margin=0, sigmoid="quadratic"
        )[0]
        small_control = (4 + small_control) / 5
        angular_vel = data.qvel[1:]
        small_velocity = rewards.tolerance(angular_vel, margin=_ANGULAR_VELOCITY_MARGIN).min()
        small_velocity = (1 + small_velocity) / 2
        return upright.mean() * small_control * small_velocity * centered
