"""Observation/reward parity and one-step dynamics parity against dm_control.

From states dm_control reaches under random actions (several seeds):
- `from_dm_control(env, physics)` must say what dm_control's time step says:
  obs max |Δ| <= 1e-4 * (1 + |ref|), reward |Δ| <= 1e-4;
- our `step` from such a state, with the same action, must land where dm_control's `step` lands,
  within the per-task tolerance stated below (error = max |Δ| / (1 + |ref|) over qpos and qvel).
`python -m envs.parity` prints the median/max table quoted in envs/README.md.
"""

import jax
import numpy as np
import pytest

import envs
from conftest import CI_TASKS, dmc_tasks_under_test
from envs import parity

OBS_TOLERANCE = 1e-4
REWARD_TOLERANCE = 1e-4
SEEDS = (0, 1, 2)
OBS_STEPS = 100  # random-action steps per seed for the obs/reward check (cheap: no physics)
DYNAMICS_STEPS = 40  # per seed for the one-step check (one jitted step per state)

# One-step tolerance per (task, solver): the largest scaled (qpos, qvel) error allowed after one
# control step from a dm_control state. float32 MJX against float64 C sits near 1e-6..1e-4;
# the bound leaves room over the maxima measured in envs/README.md. Tasks not listed use DEFAULT.
DEFAULT_DYNAMICS_TOLERANCE = 1e-3
# humanoid: 2.8e-3 on 1 of 600 states (envs/README.md) from float32 arithmetic in the contact
# solve; float64 MJX gives at most 2.7e-4 on the same states.
DYNAMICS_TOLERANCE = {
    (f"humanoid-{task}", solver): 5e-3
    for task in ("stand", "walk", "run")
    for solver in ("fast", "faithful")
}


def test_obs_and_reward_parity(dmc_task, env_handle):
    env = env_handle(dmc_task).env
    errors = parity.rollout_parity(env, dmc_task, SEEDS, OBS_STEPS)
    assert max(errors.obs) <= OBS_TOLERANCE, f"obs error {max(errors.obs):.2e}"
    assert max(errors.reward) <= REWARD_TOLERANCE, f"reward error {max(errors.reward):.2e}"


# Every (task, solver) pair; CI (-m "not slow") runs the default solver on each CI task and the
# other solvers on FAITHFUL_CI_TASK only (the solver settings are numbers fed to the same MJX code,
# and cheetah's contacts are where they matter), since each pair compiles a step of its own.
FAITHFUL_CI_TASK = "cheetah-run"
DYNAMICS_CASES = [
    pytest.param(task, solver, marks=() if task in CI_TASKS and (
        solver == envs.DEFAULT_SOLVER or task == FAITHFUL_CI_TASK) else pytest.mark.slow)
    for task in dmc_tasks_under_test()
    for solver in sorted(envs.SOLVER_SETTINGS)
]


@pytest.mark.parametrize("task,solver", DYNAMICS_CASES)
def test_one_step_dynamics_parity(task, solver, env_handle):
    handle = env_handle(task, solver)
    errors = parity.rollout_parity(handle.env, task, SEEDS, DYNAMICS_STEPS, handle.step)
    tolerance = DYNAMICS_TOLERANCE.get((task, solver), DEFAULT_DYNAMICS_TOLERANCE)
    worst = max(errors.step_state)
    assert worst <= tolerance, (
        f"{task}/{solver}: one-step error median {np.median(errors.step_state):.1e}, "
        f"max {worst:.1e} > {tolerance:.0e}"
    )
    assert max(errors.step_reward) <= 10 * tolerance


_STEEP_CAPSULE_XML = """
<mujoco>
  <worldbody>
    <geom name="floor" type="plane" size="5 5 .1"/>
    <body pos="0 0 .18" euler="20 10 0">
      <freejoint/>
      <geom type="capsule" size=".05 .15" friction=".7"/>
    </body>
  </worldbody>
</mujoco>
"""


def test_plane_capsule_contact_frame_is_mujocos():
    """A capsule 22 degrees from the floor normal: MJX alone picks the tangent (0, 1, 0), MuJoCo C
    the projected capsule axis; with the pyramidal cone that changes the friction forces."""
    import mujoco

    from envs import base

    mj_model = mujoco.MjModel.from_xml_string(_STEEP_CAPSULE_XML)
    mj_data = mujoco.MjData(mj_model)
    # Sliding fast into the floor, so friction saturates on the pyramid's edges; without the
    # correction MJX's qacc is off by 109 here.
    mj_data.qvel[:3] = [3.0, -2.0, -0.5]
    mujoco.mj_forward(mj_model, mj_data)
    assert mj_data.ncon == 1
    physics = base.MjxPhysics(mj_model)
    data = jax.jit(physics.forward)(physics.put(mj_data))
    contact = data._impl.contact
    slot = int(np.argmin(np.asarray(contact.dist)))
    np.testing.assert_allclose(
        np.asarray(contact.frame[slot]).ravel(), mj_data.contact[0].frame, atol=1e-5
    )
    np.testing.assert_allclose(np.asarray(data.qacc), mj_data.qacc, rtol=1e-3, atol=1e-3)
