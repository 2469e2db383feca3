"""Initial-state distributions: many resets of ours against dm_control's, per obs dimension.

Two-sample Kolmogorov-Smirnov tests per observation dimension, Holm-corrected at family-wise level
ALPHA. Negative controls on the same samples show the test has power: a sample scaled by 1.5 (a
wrong range) and a sample with the randomisation removed must both be rejected.
"""

import numpy as np
import pytest

from envs import parity

ALPHA = 0.01  # family-wise error rate per task
# Resets per side. At this size KS (Holm over ~20 dims) detects a CDF gap of about 0.2; a uniform
# range widened 1.5 times opens a gap of 0.33. Kept small: a cheetah reset is 200 physics steps.
N_SAMPLES = 200
WRONG_RANGE_SCALE = 1.5


_SAMPLES = {}  # name -> (ours, dm_control), shared by the two tests of a task


def _samples(name, handle):
    if name not in _SAMPLES:
        # The wrapped, batched reset is the one the smoke tests compile.
        ours = handle.initial_obs(N_SAMPLES, seed=2)
        _SAMPLES[name] = ours, parity.initial_obs_dm_control(name, N_SAMPLES, seed=2)
    return _SAMPLES[name]


def test_initial_state_distribution_matches(dmc_task, env_handle):
    ours, ref = _samples(dmc_task, env_handle(dmc_task))
    result = parity.two_sample_tests(ours, ref, ALPHA)
    worst = int(np.argmin(result.adjusted))
    assert not result.any_rejected, (
        f"{dmc_task}: obs dims {np.flatnonzero(result.rejected).tolist()} differ; "
        f"dim {worst}: Holm p={result.adjusted[worst]:.1e}"
    )


def test_distribution_test_catches_wrong_range_and_missing_randomisation(dmc_task, env_handle):
    ours, ref = _samples(dmc_task, env_handle(dmc_task))
    centre = np.mean(ref, axis=0)
    wrong_range = centre + WRONG_RANGE_SCALE * (ours - centre)
    assert parity.two_sample_tests(wrong_range, ref, ALPHA).any_rejected
    not_random = np.repeat(ours[:1], len(ours), axis=0)
    assert parity.two_sample_tests(not_random, ref, ALPHA).any_rejected


def test_holm_correction():
    np.testing.assert_allclose(parity.holm(np.array([0.01, 0.04, 0.03])), [0.03, 0.06, 0.06])
