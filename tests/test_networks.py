"""The LAPACK-free orthogonal init (jax's matrices, orthonormal, no LAPACK call under vmap) and the
dropout masks' generator."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import networks, registry


@pytest.mark.parametrize("shape", [(23, 256), (256, 256), (256, 6), (256, 1), (5, 5), (3, 4, 7)])
def test_orthogonal_equals_jax_initializer(shape):
    key = jax.random.PRNGKey(7)
    for scale in (1.0, float(np.sqrt(2.0))):
        ours = networks.orthogonal(scale)(key, shape)
        theirs = jax.nn.initializers.orthogonal(scale)(key, shape)  # unbatched: safe on the CPU
        assert ours.shape == theirs.shape and ours.dtype == jnp.float32
        np.testing.assert_allclose(ours, theirs, atol=2e-5)


def test_orthogonal_is_orthonormal_on_the_short_side():
    tall = networks.orthogonal(2.0)(jax.random.PRNGKey(0), (64, 16))
    wide = networks.orthogonal(1.0)(jax.random.PRNGKey(1), (16, 64))
    np.testing.assert_allclose(tall.T @ tall, 4.0 * np.eye(16), atol=1e-5)
    np.testing.assert_allclose(wide @ wide.T, np.eye(16), atol=1e-5)


def test_orthogonal_rejects_vectors():
    with pytest.raises(ValueError, match="rank >= 2"):
        networks.orthogonal()(jax.random.PRNGKey(0), (8,))


def test_vmapped_boxd_init_has_no_lapack_call_and_returns():
    # Two seeds of BOXD-TD3: two learners' critic ensembles, vmapped. With jax's QR initializer this
    # lowered to concurrent LAPACK kernels that deadlocked XLA's 2-thread CPU pool.
    learner = registry.make_learner("boxd-td3", hidden_sizes=(32, 32))
    # No LLVM optimisation (as conftest's test_jit): it halves the compile, and neither the lowered
    # text checked below nor the threading of the kernels that deadlocked depends on it.
    init = jax.jit(jax.vmap(lambda k: learner.init(k, 5, 2, learner.config)),
                   compiler_options={"xla_backend_optimization_level": 0})
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    assert "lapack" not in init.lower(keys).as_text().lower()
    state = jax.block_until_ready(init(keys))
    leaves = jax.tree_util.tree_leaves(state)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in leaves if jnp.issubdtype(x.dtype, jnp.floating))


# --- dropout masks ------------------------------------------------------------------------------------


def test_dropout_bits_are_uniform_and_independent_across_units_rows_samples_and_keys():
    """The masks' generator (a counter hash keyed by jax.random): uniform bits, a drop rate equal to
    `rate`, no correlation between neighbouring units, rows, samples, members or keys (each within
    five standard errors), and a key's draws are its own."""
    shape = (2, 2, 256, 512)  # BOXD's explore target: members, samples, batch, units
    bits = np.asarray(networks.dropout_bits(jax.random.PRNGKey(0), shape))
    n = bits.size
    np.testing.assert_array_equal(bits, np.asarray(networks.dropout_bits(jax.random.PRNGKey(0), shape)))
    other = np.asarray(networks.dropout_bits(jax.random.PRNGKey(1), shape))
    for byte in (bits >> 24, bits & 0xFF):  # high and low bits: a chi-square over 256 values
        counts = np.bincount(byte.ravel().astype(np.int64), minlength=256)
        chi2 = np.sum((counts - n / 256) ** 2 / (n / 256))
        assert abs(chi2 - 255) < 5 * np.sqrt(2 * 255), chi2
    for rate in (0.001, 0.1, 0.5):
        kept = np.asarray(networks.dropout(jnp.ones(shape), rate, jnp.asarray(bits))) > 0
        dropped = 1.0 - kept.mean()
        assert abs(dropped - rate) < 5 * np.sqrt(rate * (1 - rate) / n), (rate, dropped)
    masks = (bits < 2**31).astype(np.float64)  # rate 0.5: the most sensitive to correlation
    other_masks = (other < 2**31).astype(np.float64)
    pairs = {"units": (masks[..., 1:], masks[..., :-1]), "rows": (masks[:, :, 1:], masks[:, :, :-1]),
             "samples": (masks[:, 1], masks[:, 0]), "members": (masks[1], masks[0]), "keys": (masks, other_masks)}
    for what, (a, b) in pairs.items():
        corr = np.corrcoef(a.ravel(), b.ravel())[0, 1]
        assert abs(corr) < 5 / np.sqrt(a.size), (what, corr)


def test_dropout_keeps_every_unit_at_rate_zero_and_rescales_the_kept():
    bits = networks.dropout_bits(jax.random.PRNGKey(2), (64, 64))
    x = jnp.full((64, 64), 2.0)
    np.testing.assert_array_equal(networks.dropout(x, 0.0, bits), x)
    out = np.asarray(networks.dropout(x, 0.25, bits))
    np.testing.assert_allclose(np.unique(out), [0.0, 2.0 / 0.75], rtol=1e-6)
