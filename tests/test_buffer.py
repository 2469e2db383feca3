"""The on-device replay buffer: ring order, wraparound, uniform sampling of the filled part, memory."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from boxd_mjx.training import buffer as B


def transition(i: int, obs_size: int = 3, action_size: int = 2) -> B.Transition:
    """Transition number i: every field encodes i, so a slot's content says what was written there."""
    return B.Transition(
        obs=jnp.full((obs_size,), i, jnp.float32),
        action=jnp.full((action_size,), -i, jnp.float32),
        reward=jnp.asarray(i, jnp.float32),
        next_obs=jnp.full((obs_size,), i + 0.5, jnp.float32),
        terminated=jnp.asarray(i % 2, jnp.float32),
        truncated=jnp.asarray(i % 3 == 0, jnp.float32),
    )


def fill(buffer, count, start=0):
    add = jax.jit(B.add)
    for i in range(start, start + count):
        buffer = add(buffer, transition(i))
    return buffer


def test_init_shapes_and_empty():
    buffer = B.init(7, 3, 2)
    assert buffer.obs.shape == (7, 3) and buffer.next_obs.shape == (7, 3)
    assert buffer.action.shape == (7, 2)
    assert buffer.reward.shape == buffer.terminated.shape == buffer.truncated.shape == (7,)
    assert int(buffer.size) == 0 and int(buffer.position) == 0 and buffer.capacity == 7


def test_add_stores_every_field_in_order():
    buffer = fill(B.init(5, 3, 2), 3)
    assert int(buffer.size) == 3 and int(buffer.position) == 3
    np.testing.assert_array_equal(buffer.reward[:3], [0, 1, 2])
    np.testing.assert_array_equal(buffer.obs[2], [2, 2, 2])
    np.testing.assert_array_equal(buffer.next_obs[1], [1.5, 1.5, 1.5])
    np.testing.assert_array_equal(buffer.action[2], [-2, -2])
    np.testing.assert_array_equal(buffer.terminated[:3], [0, 1, 0])
    np.testing.assert_array_equal(buffer.truncated[:3], [1, 0, 0])
    np.testing.assert_array_equal(buffer.reward[3:], [0, 0])  # untouched


def test_wraparound_overwrites_oldest():
    buffer = fill(B.init(4, 3, 2), 6)  # writes 0..5 into 4 slots
    assert int(buffer.size) == 4 and int(buffer.position) == 2
    # Slots 0, 1 were overwritten by 4, 5; slots 2, 3 still hold 2, 3.
    np.testing.assert_array_equal(buffer.reward, [4, 5, 2, 3])
    np.testing.assert_array_equal(buffer.obs[:, 0], [4, 5, 2, 3])
    buffer = fill(buffer, 3, start=6)
    assert int(buffer.position) == 1 and int(buffer.size) == 4
    np.testing.assert_array_equal(buffer.reward, [8, 5, 6, 7])


def test_sample_returns_consistent_batch_from_filled_part_only():
    buffer = fill(B.init(100, 3, 2), 10)
    batch = jax.jit(B.sample, static_argnums=2)(buffer, jax.random.PRNGKey(0), 4096)
    ids = np.asarray(batch.reward)
    assert batch.obs.shape == (4096, 3) and batch.action.shape == (4096, 2) and batch.terminated.shape == (4096,)
    assert set(ids.tolist()) <= set(range(10)), "sampled an unfilled slot"
    assert set(ids.tolist()) == set(range(10))
    # Fields of one sample come from the same slot.
    np.testing.assert_array_equal(batch.obs[:, 0], ids)
    np.testing.assert_array_equal(batch.next_obs[:, 0], ids + 0.5)
    np.testing.assert_array_equal(batch.action[:, 0], -ids)
    np.testing.assert_array_equal(batch.terminated, ids % 2)


def test_sample_is_uniform_over_filled_slots():
    size, draws = 37, 37 * 400
    buffer = B.init(64, 1, 1).replace(size=jnp.asarray(size, jnp.int32))
    idx = np.asarray(jax.jit(B.sample_indices, static_argnums=2)(buffer, jax.random.PRNGKey(1), draws))
    assert idx.min() >= 0 and idx.max() < size
    counts = np.bincount(idx, minlength=size)
    assert scipy.stats.chisquare(counts).pvalue > 1e-3


def test_sample_after_wraparound_covers_whole_capacity():
    buffer = fill(B.init(8, 3, 2), 20)
    batch = B.sample(buffer, jax.random.PRNGKey(2), 2000)
    assert set(np.asarray(batch.reward).astype(int).tolist()) == set(range(12, 20))


@pytest.mark.parametrize("filled", [0, 1, 5, 7, 8, 19])  # capacity 8: empty, partial, one short, full, wrapped
def test_sample_before_add_then_complete_equals_sample_after_add(filled):
    """What the trainer's select gating does: draw before the add, complete with the transition."""
    buffer = fill(B.init(8, 3, 2), filled)
    new = transition(100)
    key = jax.random.PRNGKey(filled)
    expected = B.sample(B.add(buffer, new), key, 64)
    idx, rows = B.sample_before_add(buffer, key, 64)
    got = B.complete_sample(idx, rows, buffer.position, new)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(expected)):
        np.testing.assert_array_equal(a, b)
    assert np.any(np.asarray(idx) == int(buffer.position)), "the new slot was drawn at least once"


def test_vmapped_buffers_are_independent_per_seed():
    buffers = jax.vmap(lambda _: B.init(4, 3, 2))(jnp.arange(3))
    steps = jax.vmap(B.add)(buffers, jax.vmap(transition)(jnp.arange(3)))
    assert steps.obs.shape == (3, 4, 3)
    np.testing.assert_array_equal(steps.reward[:, 0], [0, 1, 2])
    batch = jax.vmap(B.sample, in_axes=(0, 0, None))(steps, jax.random.split(jax.random.PRNGKey(0), 3), 5)
    np.testing.assert_array_equal(batch.reward, np.repeat([[0], [1], [2]], 5, axis=1))


def test_sampling_cost_does_not_scale_with_capacity():
    """Sampling gathers batch rows; the compiled program never touches the whole buffer."""
    buffer = B.init(50_000, 3, 2)
    hlo = jax.jit(B.sample, static_argnums=2).lower(buffer, jax.random.PRNGKey(0), 8).as_text()
    assert "stablehlo.gather" in hlo and "stablehlo.sort" not in hlo


def test_memory_estimate_and_check():
    per_slot = (2 * 17 + 6 + 3) * 4
    assert B.memory_bytes(10, 1000, 17, 6) == 10 * (1000 * per_slot + 8)
    report = B.check_fits(10, 1000, 17, 6, available=10**9)
    assert "10 seeds" in report and "1,000 transitions" in report
    with pytest.raises(MemoryError, match="buffer_size to at most"):
        B.check_fits(10, 1_000_000, 17, 6, available=10**9)


def test_compiled_program_check_counts_its_donated_state_and_temporaries():
    """XLA's memory analysis of a real compiled program: a donated 4 MB argument counts once, and a
    program needing more than the free memory is refused with what to change."""
    big = jnp.zeros((1024, 1024), jnp.float32)  # 4 MiB
    compiled = jax.jit(lambda x: x * 2.0 + 1.0, donate_argnums=0).lower(big).compile()
    need = B.program_bytes(compiled)
    assert need is not None and 4 * 2**20 <= need < 3 * 4 * 2**20
    assert "4.0 MiB per device" in B.check_program_fits(compiled, available=2**30)
    with pytest.raises(MemoryError, match="does not fit. Lower --buffer-size"):
        B.check_program_fits(compiled, available=2**20)
    with pytest.raises(MemoryError, match="x 4 devices of 10.0 MiB free"):  # 4 virtual CPU devices, one RAM
        B.check_program_fits(compiled, available=10 * 2**20, copies=4)

    class Silent:  # a backend without memory analysis: nothing to check
        def memory_analysis(self):
            raise NotImplementedError

    assert B.program_bytes(Silent()) is None and B.check_program_fits(Silent(), available=1) is None


def test_memory_check_measures_this_machine():
    free, where = B.available_memory()
    assert free is None or free > 0
    assert where in ("host RAM", "cpu device", "gpu device", "unknown") or where.endswith("device")
