"""envs.TASKS, envs.make's errors, Brax registration, and each model against dm_control's."""

import brax.envs
import numpy as np
import pytest

import envs
from envs import parity

AVAILABLE = envs.available_tasks()

PAPER_TASKS = (
    "cheetah-run", "finger-turn_hard", "fish-swim", "hopper-hop", "hopper-stand", "humanoid-run",
    "humanoid-stand", "humanoid-walk", "quadruped-run", "quadruped-walk", "walker-run",
)

# Model fields that define the physics; every one must equal dm_control's compiled model unless a
# documented MJX edit (envs/README.md) changes it.
MODEL_FIELDS = (
    "body_mass", "body_inertia", "body_pos", "body_quat", "jnt_type", "jnt_range", "jnt_limited",
    "dof_damping", "dof_armature", "jnt_stiffness", "geom_type", "geom_size", "geom_friction",
    "geom_pos", "geom_quat", "actuator_gear", "actuator_ctrlrange", "actuator_gainprm",
    "actuator_biasprm", "sensor_type", "qpos0",
)
OPTION_FIELDS = ("timestep", "integrator", "cone", "jacobian", "solver", "tolerance", "gravity")


def test_task_lists():
    assert envs.TASKS == PAPER_TASKS
    assert envs.TEST_TASKS == ("cartpole-balance", "point_mass-easy")
    assert envs.HARD_TASKS == ("dog-run", "dog-stand", "dog-trot", "dog-walk")
    assert envs.SPARSE_TASKS == ("pointmaze-large", "pointmaze-medium")
    assert envs.ALL_TASKS == envs.TASKS + envs.HARD_TASKS + envs.SPARSE_TASKS + envs.TEST_TASKS
    assert set(envs.dm_control_tasks()).isdisjoint(envs.SPARSE_TASKS)
    assert set(AVAILABLE) >= {"cartpole-balance", "point_mass-easy", "cheetah-run"}


def test_make_unknown_name_lists_valid_names():
    with pytest.raises(ValueError, match="unknown task 'cheetah-walk'") as info:
        envs.make("cheetah-walk")
    for name in envs.ALL_TASKS:
        assert name in str(info.value)


def test_make_not_ported_yet():
    missing = [name for name in envs.ALL_TASKS if name not in AVAILABLE]
    if not missing:
        pytest.skip("every task is ported")
    with pytest.raises(ValueError, match="not ported yet"):
        envs.make(missing[0])


@pytest.mark.parametrize(
    "config, key",
    [
        (dict(solvr="fast"), "solvr"),
        (dict(solver="fastest"), "solver"),
        (dict(solver=4), "solver"),
        (dict(backend="mujoco_c"), "backend"),
    ],
)
def test_make_bad_config_names_the_key(config, key):
    with pytest.raises(ValueError, match=key):
        envs.make("point_mass-easy", **config)


def test_custom_solver_setting():
    setting = envs.SolverSetting("two", iterations=2, ls_iterations=3)
    env = envs.make("point_mass-easy", solver=setting)
    assert (env.mj_model.opt.iterations, env.mj_model.opt.ls_iterations) == (2, 3)
    faithful = envs.make("point_mass-easy", solver="faithful")
    assert (faithful.mj_model.opt.iterations, faithful.mj_model.opt.ls_iterations) == (100, 50)


def test_registered_with_brax(dmc_task):
    env = brax.envs.get_environment(dmc_task, solver="faithful")
    assert isinstance(env, envs.DMCEnv) and env.name == dmc_task and env.backend == "mjx"


def test_model_and_timing_match_dm_control(dmc_task):
    """Same compiled model (bar documented edits), substeps, episode length and sizes."""
    env = envs.make(dmc_task, solver="faithful")
    dm_env = parity.load_dm_control(dmc_task, seed=0)
    ref = dm_env.physics.model.ptr
    for field in MODEL_FIELDS:
        np.testing.assert_array_equal(getattr(env.mj_model, field), getattr(ref, field), field)
    for field in OPTION_FIELDS:
        np.testing.assert_array_equal(getattr(env.mj_model.opt, field), getattr(ref.opt, field), field)
    assert env.mj_model.opt.iterations == ref.opt.iterations
    assert env.n_substeps == dm_env._n_sub_steps  # pylint: disable=protected-access
    assert env.episode_length == dm_env._step_limit == envs.names.EPISODE_LENGTHS[dmc_task]
    obs_dim = sum(int(np.prod(spec.shape)) for spec in dm_env.observation_spec().values())
    assert env.observation_size == obs_dim
    assert env.action_size == dm_env.action_spec().shape[0]
    # dm_control's action spec is the actuator ctrlrange; ours clips to it.
    np.testing.assert_allclose(env._ctrl_lower, dm_env.action_spec().minimum, rtol=1e-6)
    np.testing.assert_allclose(env._ctrl_upper, dm_env.action_spec().maximum, rtol=1e-6)


def test_auto_backend_follows_the_measured_crossover():
    """`auto` picks MuJoCo C up to the measured crossover (H100: 1000 envs), MJX above it; on the
    CPU always MuJoCo C; an unknown platform gets MJX."""
    assert envs.auto_backend(10, "gpu") == "mujoco"
    assert envs.auto_backend(1000, "cuda") == "mujoco"
    assert envs.auto_backend(1001, "gpu") == "mjx"
    assert envs.auto_backend(10_000, "cpu") == "mujoco"
    assert envs.auto_backend(1, "tpu") == "mjx"
    assert envs.auto_backend(1, "some-accelerator") == "mjx"
