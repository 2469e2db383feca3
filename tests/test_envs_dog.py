"""The dog tasks (envs/dog.py) against dm_control, on both backends.

dog is the largest model (nq 80, nv 79, 38 actuators, 223-dim obs); MJX allocates 6,092 contact
slots for it, so an MJX dog step takes about 4 minutes to compile and 1.3 s to run on a 2-core
CPU. The fast selection therefore checks the MJX edit on the model (no compile) and one task on
the host backend; everything else, the traced MJX step included, is `-m slow`.

- Host backend (dm_control's unedited model and solver in MuJoCo C): obs and reward through
  `envs.from_dm_control` within 1e-4 (1 + |ref|) and 1e-4; one control step within float32
  rounding of dm_control's; the initial-state distribution by per-dimension KS tests.
- MJX: the edit removes exactly the (ellipsoid, box) pairs; all four tasks reset and step; one MJX
  step against one MuJoCo C step on the same edited model (what MJX adds on top of the edits):
  equal to float32 rounding while no ellipsoid touches, far off at a third of the states where one
  does. What the edits and MJX cost against dm_control is measured by
  `python -m envs.parity --edit-cost --edit-cost-backend mjx` (envs/README.md).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import dog, parity


OBS_TOLERANCE = 1e-4
REWARD_TOLERANCE = 1e-4
# One host step from a dm_control state: only the float32 rounding of the state separates the two
# (measured max 2.4e-6 over 45 states, envs/README.md).
HOST_STEP_TOLERANCE = 1e-4
# One MJX step (float32) against MuJoCo C (float64) on the same edited model. Where no ellipsoid
# touches anything they agree to float32 rounding (the first state after a reset: 2.3e-5); MJX's
# approximate ellipsoid collisions (false contacts, envs/README.md) put 35 % of 600 states above
# 1e-3 (max 5e2), so the slow test bounds the median and that share, not the maximum.
MJX_STEP_TOLERANCE = 1e-3
MJX_CONTACT_FREE_TOLERANCE = 1e-4
MJX_STEP_SHARE_ABOVE = 0.5
MJX_REWARD_TOLERANCE = 1e-2  # measured max 2.8e-3 over 600 states
MJX_PARITY_STATES = 8
# The MJX tests compile with XLA's default options, not conftest's `test_jit` (no LLVM
# optimisation): on the dog that did not shorten the compiles (reset 5, step 12 minutes at load
# 5-6, against about 4 each), and the unoptimised step then ran for over 15 minutes on 9 states.
# Contact slots MJX allocates for the edited dog (every candidate pair, 1-4 contacts each).
MJX_CONTACT_SLOTS = 6092


def _pair_matrix(model: mujoco.MjModel) -> np.ndarray:
    """[i, j]: geoms i and j pass MuJoCo's contype/conaffinity test."""
    ct, ca = model.geom_contype, model.geom_conaffinity
    return ((ct[:, None] & ca[None, :]) | (ct[None, :] & ca[:, None])) != 0


def test_edit_removes_exactly_the_ellipsoid_box_pairs():
    xml, assets = envs.base.dm_control_model("dog", floor_size=15)
    original = envs.base.load_model(xml, assets)
    edited = envs.base.load_model(xml, assets, (dog.no_ellipsoid_box_contacts(),))
    with pytest.raises(NotImplementedError, match="ELLIPSOID.*BOX"):
        mujoco.mjx.put_model(original)
    mujoco.mjx.put_model(edited)  # loads
    before, after = _pair_matrix(original), _pair_matrix(edited)
    is_ellipsoid = original.geom_type == mujoco.mjtGeom.mjGEOM_ELLIPSOID
    is_box = original.geom_type == mujoco.mjtGeom.mjGEOM_BOX
    ellipsoid_box = np.outer(is_ellipsoid, is_box) | np.outer(is_box, is_ellipsoid)
    assert before[ellipsoid_box].any()  # the model has such pairs to remove
    assert not after[ellipsoid_box].any()
    np.testing.assert_array_equal(after[~ellipsoid_box], before[~ellipsoid_box])
    # Nothing else about the geoms changes.
    for field in ("geom_type", "geom_size", "geom_friction", "geom_condim", "geom_priority", "geom_margin"):
        np.testing.assert_array_equal(getattr(edited, field), getattr(original, field), field)


def test_host_dog_run_matches_dm_control():
    """The fast representative: dog-run on the host backend, obs/reward and one step."""
    env = envs.make("dog-run", backend="mujoco")
    assert (env.observation_size, env.action_size) == (223, 38)
    assert (env.n_substeps, env.episode_length) == (3, 1000)
    # The host steps dm_control's model: noslip on, ellipsoid-box pairs in.
    assert env._physics.host_model.opt.noslip_iterations == 4
    assert env.mj_model.opt.noslip_iterations == 0
    errors = parity.rollout_parity(env, "dog-run", [0], 12, jax.jit(env.step))
    assert max(errors.obs) <= OBS_TOLERANCE, max(errors.obs)
    assert max(errors.reward) <= REWARD_TOLERANCE, max(errors.reward)
    assert max(errors.step_state) <= HOST_STEP_TOLERANCE, max(errors.step_state)


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.HARD_TASKS)
def test_host_obs_reward_and_step_parity(name):
    env = envs.make(name, backend="mujoco")
    errors = parity.rollout_parity(env, name, [0, 1, 2], 15, jax.jit(env.step))
    assert max(errors.obs) <= OBS_TOLERANCE, max(errors.obs)
    assert max(errors.reward) <= REWARD_TOLERANCE, max(errors.reward)
    assert max(errors.step_state) <= HOST_STEP_TOLERANCE, max(errors.step_state)
    assert max(errors.step_reward) <= 10 * HOST_STEP_TOLERANCE


@pytest.mark.slow
@pytest.mark.parametrize("name", envs.HARD_TASKS)
def test_model_and_timing_match_dm_control(name):
    env = envs.make(name, backend="mujoco", solver="faithful")
    dm_env = parity.load_dm_control(name, seed=0)
    ref = dm_env.physics.model.ptr
    host = env._physics.host_model
    for field in ("body_mass", "body_inertia", "geom_type", "geom_size", "geom_contype",
                  "geom_conaffinity", "jnt_range", "actuator_ctrlrange", "actuator_dynprm", "qpos0"):
        np.testing.assert_array_equal(getattr(host, field), getattr(ref, field), field)
    assert host.opt.noslip_iterations == ref.opt.noslip_iterations
    assert env.n_substeps == dm_env._n_sub_steps  # pylint: disable=protected-access
    assert env.episode_length == dm_env._step_limit == 1000
    np.testing.assert_array_equal(env.mj_model.geom_size[0], ref.geom_size[0])  # floor size
    obs_dim = sum(int(np.prod(spec.shape)) for spec in dm_env.observation_spec().values())
    assert env.observation_size == obs_dim == 223


@pytest.mark.slow
def test_initial_state_distribution_matches():
    """All four tasks share Stand.initialize_episode; dog-stand stands for them."""
    name = "dog-stand"
    env = envs.make(name, backend="mujoco")
    n, seed = parity.DISTRIBUTION_SAMPLES, parity.DISTRIBUTION_SEED
    ours = np.concatenate(parity.initial_states_ours(env, n, seed), axis=1)
    ref = np.concatenate(parity.initial_states_dm_control(name, n, seed), axis=1)
    check = parity.distribution_check(ours, ref)
    assert not check["rejected"], check
    assert check["tested_dims"] > 38  # the actuator states, root velocities and orientation vary
    assert check["wrong_range_rejected"] and check["not_random_rejected"]


@pytest.mark.slow
def test_host_batched_reset_step_and_auto_reset():
    env = envs.wrappers.wrap(envs.make("dog-trot", backend="mujoco"), batched=True)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), 3))
    assert state.obs.shape == (3, 223)
    actions = jnp.full((3, 38), 0.3)
    state = jax.jit(env.step)(state, actions)
    assert np.all(np.isfinite(np.asarray(state.obs))) and state.reward.shape == (3,)
    assert not np.allclose(np.asarray(state.obs[0]), np.asarray(state.obs[1]))


@pytest.mark.slow
def test_mjx_step_traces_on_the_edited_model():
    """The cheap MJX check (30-50 s of tracing on a 2-core CPU, so -m slow; MJX's code path is in
    the fast suite through the other tasks): the edited model loads (put_model), and the whole MJX step traces from a
    dm_control state with the right shapes and no (ellipsoid, box) contact slot. Tracing takes
    30-50 s here; compiling it would take about 4 minutes."""
    env = envs.make("dog-run", backend="mjx")
    physics = parity.load_dm_control("dog-run", seed=0).physics
    state = env.from_dm_control(physics)
    out = jax.eval_shape(env.step, state, jnp.zeros(38))
    assert (out.obs.shape, out.obs.dtype) == ((223,), jnp.float32)
    assert (out.reward.shape, out.reward.dtype) == ((), jnp.float32)
    geom = np.asarray(state.pipeline_state._impl.contact.geom)
    types = {tuple(sorted(pair)) for pair in env.mj_model.geom_type[geom].tolist()}
    ellipsoid_box = tuple(sorted((int(mujoco.mjtGeom.mjGEOM_ELLIPSOID), int(mujoco.mjtGeom.mjGEOM_BOX))))
    assert len(geom) == MJX_CONTACT_SLOTS and ellipsoid_box not in types


@pytest.mark.slow
def test_mjx_load_reset_step_and_one_step_parity():
    """MJX with the edits: reset and step run; one step from dm_control states against MuJoCo C on
    the same edited model: float32 rounding from the reset state (in the air), within 1e-3 at the
    median; MJX's false ellipsoid contacts put some states far off (envs/README.md)."""
    env = envs.make("dog-run")
    assert env.backend == "mjx"
    state = jax.jit(env.reset)(jax.random.PRNGKey(0))
    assert state.obs.shape == (223,)
    step = jax.jit(env.step)
    state = step(state, jnp.zeros(38))
    assert np.all(np.isfinite(np.asarray(state.obs))) and np.isfinite(float(state.reward))
    errors = parity.edit_cost_rollout(env, "dog-run", [0], MJX_PARITY_STATES, step)
    ours = errors[parity.OURS_VS_EDITED_C]
    assert ours.state[0] <= MJX_CONTACT_FREE_TOLERANCE, ours.state  # reset state: in the air
    assert np.median(ours.state) <= MJX_STEP_TOLERANCE, ours.state
    assert np.mean(np.asarray(ours.state) > MJX_STEP_TOLERANCE) <= MJX_STEP_SHARE_ABOVE, ours.state
    assert max(ours.reward) <= MJX_REWARD_TOLERANCE, ours.reward


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n in envs.HARD_TASKS if n != "dog-run"])
def test_mjx_other_tasks_reset_step_and_reward(name):
    """stand, walk, trot on MJX: reset runs, and one step from dm_control's first state (the dog in
    the air, no constraint active) matches MuJoCo C on the edited model, obs and dm_control's
    reward of the task included. The dynamics are dog-run's but for the floor size."""
    env = envs.make(name, backend="mjx")
    state = jax.jit(env.reset)(jax.random.PRNGKey(1))
    assert state.obs.shape == (223,) and np.all(np.isfinite(np.asarray(state.obs)))
    errors = parity.edit_cost_rollout(env, name, [0], 1, jax.jit(env.step))
    ours = errors[parity.OURS_VS_EDITED_C]
    assert max(ours.state) <= MJX_CONTACT_FREE_TOLERANCE, ours.state
    assert max(ours.obs) <= MJX_CONTACT_FREE_TOLERANCE, ours.obs
    assert max(ours.reward) <= REWARD_TOLERANCE, ours.reward
