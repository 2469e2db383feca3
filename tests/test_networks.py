"""The LAPACK-free orthogonal init: jax's matrices, orthonormal, and no LAPACK call under vmap."""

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
