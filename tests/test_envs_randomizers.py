"""Bounded rejection sampling: dm_control's draw-until-accepted loop, batched, with its test compiled once."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import randomizers


def _propose(key):
    return jax.random.uniform(key, (3,))


def _accept(x):
    return jnp.sin(x[0]) > 0.7  # sin: an op that appears nowhere else in the program


def _python_loop(key, max_attempts):
    """The reference: split, propose, test, as dm_control's Python loop, with the cap."""
    for attempt in range(1, max_attempts + 1):
        key, sub = jax.random.split(key)
        candidate = _propose(sub)
        if bool(_accept(candidate)) or attempt == max_attempts:
            return np.asarray(candidate), attempt


@pytest.mark.parametrize("max_attempts", [1, 3, 1000])
def test_batched_draws_are_the_python_loops(max_attempts):
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    sample = jax.jit(jax.vmap(lambda k: randomizers.rejection_sample(k, _propose, _accept, max_attempts)))
    candidates, attempts = sample(keys)
    for i, key in enumerate(keys):
        expected, tries = _python_loop(key, max_attempts)
        np.testing.assert_array_equal(candidates[i], expected)
        assert int(attempts[i]) == tries
    if max_attempts == 1000:
        assert len(set(np.asarray(attempts).tolist())) > 1  # rows accepted at different tries


def test_the_test_is_compiled_once_under_vmap():
    # A batched loop predicate is evaluated again inside the loop's body, so a test there (humanoid's
    # collision detection) would be compiled twice; rejection_sample carries its verdict instead.
    sample = jax.vmap(lambda k: randomizers.rejection_sample(k, _propose, _accept))
    text = jax.jit(sample).lower(jax.random.split(jax.random.PRNGKey(0), 4)).as_text()
    assert text.count("stablehlo.sine") == 1


def test_at_least_one_attempt():
    with pytest.raises(ValueError, match="max_attempts must be at least 1"):
        randomizers.rejection_sample(jax.random.PRNGKey(0), _propose, _accept, 0)
