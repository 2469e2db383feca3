"""JAX twins of dm_control's initial-state randomisers, and bounded rejection sampling.

`randomize_limited_and_rotational_joints` mirrors `dm_control.suite.utils.randomizers` rule for
rule (including its quirk for free joints, whose quaternion components are drawn from U[0, 1)).
The joint structure is read from the host `mujoco.MjModel` at trace time, so the per-joint rules
compile to straight-line code.

dm_control finds collision-free configurations with unbounded (humanoid) or 1000-try (finger)
Python loops. `rejection_sample` is the on-device version: a `lax.while_loop` with an iteration
cap; under `vmap` it runs until every element of the batch has accepted (or hit the cap).
"""

from __future__ import annotations

from typing import Callable, TypeVar

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

Candidate = TypeVar("Candidate")

# finger's dm_control loop gives up after this many tries; we use it as the default cap everywhere.
DEFAULT_MAX_ATTEMPTS = 1000


def random_limited_quaternion(key: jax.Array, limit: float) -> jax.Array:
    """A rotation by U[0, limit) about a uniformly random axis (randomizers.random_limited_quaternion)."""
    axis_key, angle_key = jax.random.split(key)
    axis = jax.random.normal(axis_key, (3,))
    axis = axis / jnp.linalg.norm(axis)
    angle = jax.random.uniform(angle_key) * limit
    # mju_axisAngle2Quat
    return jnp.concatenate([jnp.cos(angle / 2)[None], axis * jnp.sin(angle / 2)])


def randomize_limited_and_rotational_joints(
    key: jax.Array, qpos: jax.Array, mj_model: mujoco.MjModel
) -> jax.Array:
    """Returns `qpos` with every joint randomised by dm_control's rules.

    - limited hinge/slide: U[range]; limited ball: random_limited_quaternion(range max);
    - unlimited hinge: U[-pi, pi]; unlimited ball: uniform on the unit 3-sphere;
    - free: orientation = normalised U[0, 1)^4 (dm_control's documented quirk), position kept.
    """
    keys = jax.random.split(key, max(mj_model.njnt, 1))
    for joint_id in range(mj_model.njnt):
        adr = int(mj_model.jnt_qposadr[joint_id])
        # int(): numpy ints do not compare equal to mjtJoint members inside `in (...)` tests.
        joint_type = int(mj_model.jnt_type[joint_id])
        range_min, range_max = (float(v) for v in mj_model.jnt_range[joint_id])
        k = keys[joint_id]
        if mj_model.jnt_limited[joint_id]:
            if joint_type in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
                qpos = qpos.at[adr].set(jax.random.uniform(k, minval=range_min, maxval=range_max))
            elif joint_type == mujoco.mjtJoint.mjJNT_BALL:
                qpos = qpos.at[adr : adr + 4].set(random_limited_quaternion(k, range_max))
        else:
            if joint_type == mujoco.mjtJoint.mjJNT_HINGE:
                qpos = qpos.at[adr].set(jax.random.uniform(k, minval=-jnp.pi, maxval=jnp.pi))
            elif joint_type == mujoco.mjtJoint.mjJNT_BALL:
                quat = jax.random.normal(k, (4,))
                qpos = qpos.at[adr : adr + 4].set(quat / jnp.linalg.norm(quat))
            elif joint_type == mujoco.mjtJoint.mjJNT_FREE:
                quat = jax.random.uniform(k, (4,))
                qpos = qpos.at[adr + 3 : adr + 7].set(quat / jnp.linalg.norm(quat))
    return qpos


def count_contacts(data: mjx.Data) -> jax.Array:
    """MuJoCo's `data.ncon`: candidate contacts closer than their margin.

    MJX keeps one slot per candidate pair; C keeps a contact when dist < margin. MJX stores
    `includemargin = margin - gap`, which equals the margin for every dm_control model (no gaps).
    """
    contact = data._impl.contact
    if contact.dist.size == 0:
        return jnp.zeros((), jnp.int32)
    return jnp.sum(contact.dist < contact.includemargin).astype(jnp.int32)


def rejection_sample(
    key: jax.Array,
    propose: Callable[[jax.Array], Candidate],
    accept: Callable[[Candidate], jax.Array],
    max_attempts: int = DEFAULT_MAX_ATTEMPTS,
) -> tuple[Candidate, jax.Array]:
    """Draws `propose(key_i)` until `accept` is true, at most `max_attempts` times.

    Returns `(candidate, attempts)`. If the cap is hit the last proposal is returned; callers that
    care can check `attempts == max_attempts` (dm_control would loop forever or raise).
    """

    if max_attempts < 1:
        raise ValueError(f"max_attempts must be at least 1, got {max_attempts}")

    # `accept` runs in the body and its verdict is carried: under `vmap` the loop's predicate is
    # batched, and JAX then evaluates the predicate again inside the body, so a test in the predicate
    # (humanoid's collision detection) would be compiled twice.
    def body(carry):
        key, _, attempts, _ = carry
        key, sub = jax.random.split(key)
        candidate = propose(sub)
        return key, candidate, attempts + 1, jnp.asarray(accept(candidate), jnp.bool_)

    def cond(carry):
        _, _, attempts, accepted = carry
        return jnp.logical_and(attempts < max_attempts, jnp.logical_not(accepted))

    empty = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), jax.eval_shape(propose, key))
    start = (key, empty, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.bool_))
    _, candidate, attempts, _ = jax.lax.while_loop(cond, body, start)
    return candidate, attempts
