"""On-device ring replay buffer: one per seed, carried (and donated) through the training scan.

Every field is a fixed-capacity device array, so the buffer is an ordinary pytree that lives in the
`lax.scan` carry; the trainer vmaps `init`/`add`/`sample` over seeds, giving each array a leading
seed axis. Adding overwrites the oldest transition once full; sampling draws `batch_size` indices
uniformly from the filled part and gathers them, so it costs O(batch), never O(capacity).

Terminations and time-limit truncations are stored separately: a truncation still bootstraps, so
the learner only ever sees `terminated`, but the flag is kept for algorithms that need episode
boundaries (n-step returns, per-episode bandits).
"""
from __future__ import annotations

import os
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents.types import Batch

# obs, action, reward, next_obs, terminated, truncated are all float32.
_BYTES_PER_FLOAT = 4


@struct.dataclass
class Transition:
    """One environment step as stored in the buffer (unbatched: no leading capacity axis)."""

    obs: jax.Array  # [obs_size]
    action: jax.Array  # [action_size]
    reward: jax.Array  # []
    next_obs: jax.Array  # [obs_size], the true next observation (pre-reset on episode end)
    terminated: jax.Array  # [] 1.0 where the episode truly ended: no bootstrap
    truncated: jax.Array  # [] 1.0 where a time limit cut the episode: still bootstraps


@struct.dataclass
class ReplayBuffer:
    """A ring buffer of `capacity` transitions. `position` is the next slot to write."""

    obs: jax.Array  # [capacity, obs_size]
    action: jax.Array  # [capacity, action_size]
    reward: jax.Array  # [capacity]
    next_obs: jax.Array  # [capacity, obs_size]
    terminated: jax.Array  # [capacity]
    truncated: jax.Array  # [capacity]
    position: jax.Array  # [] int32, next slot to write
    size: jax.Array  # [] int32, number of filled slots (<= capacity)

    @property
    def capacity(self) -> int:
        return self.reward.shape[-1]


def init(capacity: int, obs_size: int, action_size: int) -> ReplayBuffer:
    """An empty buffer. Shapes are static; call under `jax.vmap` for one buffer per seed."""
    zeros = lambda *shape: jnp.zeros(shape, jnp.float32)
    return ReplayBuffer(
        obs=zeros(capacity, obs_size),
        action=zeros(capacity, action_size),
        reward=zeros(capacity),
        next_obs=zeros(capacity, obs_size),
        terminated=zeros(capacity),
        truncated=zeros(capacity),
        position=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def add(buffer: ReplayBuffer, transition: Transition) -> ReplayBuffer:
    """Writes one transition at `position`, overwriting the oldest once full."""
    slot = buffer.position
    write = lambda store, value: store.at[slot].set(jnp.asarray(value, store.dtype))
    return buffer.replace(
        obs=write(buffer.obs, transition.obs),
        action=write(buffer.action, transition.action),
        reward=write(buffer.reward, transition.reward),
        next_obs=write(buffer.next_obs, transition.next_obs),
        terminated=write(buffer.terminated, transition.terminated),
        truncated=write(buffer.truncated, transition.truncated),
        position=(slot + 1) % buffer.capacity,
        size=jnp.minimum(buffer.size + 1, buffer.capacity),
    )


def sample_indices(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> jax.Array:
    """`batch_size` slot indices drawn uniformly, with replacement, from the filled part."""
    # maximum(size, 1) keeps an empty buffer from asking randint for an empty range; the trainer
    # only samples after at least one add.
    return jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1), jnp.int32)


def sample_before_add(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> tuple[jax.Array, Batch]:
    """`sample(add(buffer, t), key, batch_size)` drawn before `t` is known: the same indices, and
    the rows of `buffer` as it is now; `complete_sample` then puts `t` into the rows at the slot the
    add writes. (The trainer gathers a step's minibatch this way at the end of the step before, so
    that the gather never reads the buffer in the step that writes it.)"""
    after = buffer.replace(size=jnp.minimum(buffer.size + 1, buffer.capacity))
    idx = sample_indices(after, key, batch_size)
    return idx, rows(buffer, idx)


def complete_sample(idx: jax.Array, rows: Batch, position: jax.Array, transition: Transition) -> Batch:
    """`rows` from `sample_before_add`, with `transition` where an index is the slot it is written to."""
    fresh = idx == position
    pick = lambda new, old: nets.select(fresh, jnp.asarray(new, old.dtype), old)
    return Batch(
        obs=pick(transition.obs, rows.obs),
        action=pick(transition.action, rows.action),
        reward=pick(transition.reward, rows.reward),
        next_obs=pick(transition.next_obs, rows.next_obs),
        terminated=pick(transition.terminated, rows.terminated),
    )


def rows(buffer: ReplayBuffer, idx: jax.Array) -> Batch:
    """The transitions at slots `idx`, as the learner's `Batch`."""
    return Batch(
        obs=buffer.obs[idx],
        action=buffer.action[idx],
        reward=buffer.reward[idx],
        next_obs=buffer.next_obs[idx],
        terminated=buffer.terminated[idx],
    )


def sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Batch:
    """A uniform minibatch (with replacement) from the filled part, as the learner's `Batch`."""
    return rows(buffer, sample_indices(buffer, key, batch_size))


# ---------------------------------------------------------------------------------------------
# Memory: estimated and checked in Python, before anything is compiled.
# ---------------------------------------------------------------------------------------------


def memory_bytes(num_seeds: int, capacity: int, obs_size: int, action_size: int) -> int:
    """Bytes the buffers of all seeds take on the device."""
    floats_per_slot = 2 * obs_size + action_size + 3  # obs, next_obs, action, reward, term, trunc
    return num_seeds * (capacity * floats_per_slot * _BYTES_PER_FLOAT + 2 * 4)


def available_memory(device: jax.Device | None = None) -> tuple[int | None, str]:
    """Free bytes on `device` (the accelerator allocator's limit less what is in use), falling back
    to the host's available RAM where the device reports no statistics (the CPU). `None` if neither
    is known. Returns the bytes and a word saying where they were measured."""
    device = device or jax.devices()[0]
    try:
        stats = device.memory_stats()
    except Exception:  # some backends raise instead of returning None
        stats = None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"{device.platform} device"
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES"), "host RAM"
    except (ValueError, OSError, AttributeError):
        return None, "unknown"


def format_bytes(n: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    raise AssertionError


def program_bytes(compiled: Any) -> int | None:
    """Device memory one compiled executable needs: arguments + outputs + temporaries, less what
    donation aliases (XLA's memory analysis of the program, per device; None where the backend does
    not report it)."""
    try:
        m = compiled.memory_analysis()
        return int(m.argument_size_in_bytes + m.output_size_in_bytes + m.temp_size_in_bytes
                   - m.alias_size_in_bytes)
    except Exception:  # noqa: BLE001 - not every backend reports it
        return None


def check_program_fits(compiled: Any, available: int | None = None, copies: int = 1) -> str | None:
    """Raises MemoryError if the compiled training chunk needs more than the free memory of a device.

    The buffers' own check (`check_fits`) runs before compiling; this one, after compiling and before
    the first chunk, also counts the chunk's temporaries and every other leaf of its state (at 1000
    humanoid seeds on the H100 the buffers fit and the chunk did not). `copies`: how many devices share
    that memory (virtual CPU devices all live in the host's RAM). Returns a report, or None where the
    need or the free memory is unknown."""
    need = program_bytes(compiled)
    where = "given"
    if available is None:
        available, where = available_memory()
    if need is None or available is None:
        return None
    report = (f"training chunk: {format_bytes(need)} per device (XLA's memory analysis)"
              + (f" x {copies} devices" if copies > 1 else "") + f" of {format_bytes(available)} free ({where})")
    if need * copies > available:
        raise MemoryError(f"{report}: does not fit. Lower --buffer-size, run fewer seeds at once, or spread them "
                          "over more devices (--devices).")
    return report


def check_fits(
    num_seeds: int,
    capacity: int,
    obs_size: int,
    action_size: int,
    available: int | None = None,
    fraction: float = 0.9,
) -> str:
    """Raises MemoryError if all seeds' buffers would take more than `fraction` of the free memory.

    Returns a one-line report to print before compiling. `available` overrides the measurement
    (tests use it)."""
    need = memory_bytes(num_seeds, capacity, obs_size, action_size)
    where = "given"
    if available is None:
        available, where = available_memory()
    report = (
        f"replay buffers: {num_seeds} seeds x {capacity:,} transitions x "
        f"(obs {obs_size}, action {action_size}) = {format_bytes(need)}"
    )
    if available is None:
        return report + " (free memory unknown: not checked)"
    report += f" of {format_bytes(available)} free ({where})"
    if need > fraction * available:
        per_slot = need / (num_seeds * capacity)
        max_capacity = int(fraction * available / (num_seeds * per_slot))
        max_seeds = int(fraction * available / (capacity * per_slot))
        seeds_hint = (f" or run at most {max_seeds} seeds at once" if max_seeds >= 1
                      else "; even one seed's buffer of this size does not fit")
        raise MemoryError(
            f"{report}: does not fit (limit {fraction:.0%} of free memory). "
            f"Lower buffer_size to at most {max_capacity:,}{seeds_hint}."
        )
    return report
