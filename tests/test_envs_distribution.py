"""Initial-state distributions: many resets of ours against dm_control's, per dimension.

Two-sample Kolmogorov-Smirnov tests per observation dimension and per qpos entry (dm_control's
`physics.data.qpos` after reset; a randomised joint need not show in the observation, e.g. a root
position), Holm-corrected over all of them together at family-wise level 0.01. Negative controls
on the same samples show the test has power: a sample scaled by 1.5 (a wrong range) and a sample
with the randomisation removed must both be rejected. Level, sample size and seed:
`envs.parity.DISTRIBUTION_*`; `python -m envs.parity --distributions` prints the same checks.
"""

import numpy as np

from envs import parity

# Each of cheetah's 200 resets settles for 200 physics steps: about a minute of MJX on 2 CPU cores,
# so cheetah runs with -m slow. In CI the two tasks below check the sampling and the test's power;
# cheetah's settling reset runs in test_envs_smoke (MJX, batched; through auto-reset with -m slow)
# and test_envs_host (host physics, batch against loop bitwise).
FAST_DMC_TASKS = ("cartpole-balance", "point_mass-easy")
_SAMPLES = {}  # name -> (ours, dm_control, dimension labels), shared by the two tests of a task


def _samples(name, handle):
    """(n, obs_dim + nq) arrays: each reset's observation, then its qpos."""
    if name not in _SAMPLES:
        n, seed = parity.DISTRIBUTION_SAMPLES, parity.DISTRIBUTION_SEED
        # The wrapped, batched reset is the one the smoke tests compile.
        ours = np.concatenate(handle.initial_states(n, seed), axis=1)
        ref = np.concatenate(parity.initial_states_dm_control(name, n, seed), axis=1)
        nq = handle.env.mj_model.nq
        labels = [f"obs {i}" for i in range(ours.shape[1] - nq)] + [f"qpos {i}" for i in range(nq)]
        _SAMPLES[name] = ours, ref, labels
    return _SAMPLES[name]


def test_initial_state_distribution_matches(dmc_task, env_handle):
    ours, ref, labels = _samples(dmc_task, env_handle(dmc_task))
    check = parity.distribution_check(ours, ref)
    assert not check["rejected"], (
        f"{dmc_task}: {[labels[i] for i in check['rejected']]} differ; "
        f"{labels[check['worst_dim']]}: Holm p={check['min_adjusted_p']:.1e}"
    )


def test_distribution_test_catches_wrong_range_and_missing_randomisation(dmc_task, env_handle):
    ours, ref, _ = _samples(dmc_task, env_handle(dmc_task))
    check = parity.distribution_check(ours, ref)
    assert check["wrong_range_rejected"]
    assert check["not_random_rejected"]


def test_holm_correction():
    np.testing.assert_allclose(parity.holm(np.array([0.01, 0.04, 0.03])), [0.03, 0.06, 0.06])
