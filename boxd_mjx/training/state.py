"""What the training program carries: named dataclasses, one leading seed axis on every per-seed leaf.

`TrainState` is what a chunk takes and returns (and what a checkpoint holds: its field names are the
checkpoint's array paths, so they do not change). `ChunkStats` are a chunk's per-seed sums, and
`StepCarry` is what one step hands the next inside a chunk.
"""
from __future__ import annotations

from typing import Any

import jax
from flax import struct

from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training.sharding import REPLICATED, SEEDS

# Independent PRNG streams of one seed, all derived from PRNGKey(seed).
INIT_STREAM, ENV_STREAM, RUN_STREAM, EVAL_STREAM = 0, 1, 2, 3
# The observe hook's key of a step: fold_in of the step's update key (no other stream draws from it).
OBSERVE_FOLD = 1

# Reason codes of a seed's first non-finite value (a bitmask).
NONFINITE_LOSS, NONFINITE_PARAMS, NONFINITE_ENV = 1, 2, 4
NONFINITE_REASONS = {NONFINITE_LOSS: "loss", NONFINITE_PARAMS: "parameters", NONFINITE_ENV: "env observation/reward"}


def seed_key(seed: jax.Array | int) -> jax.Array:
    """The root key of one seed: PRNGKey(seed), independent of which other seeds run beside it."""
    return jax.random.PRNGKey(seed)


@struct.dataclass
class ChunkStats:
    """Per-seed sums over the chunk in progress (since the last evaluation); the host turns them into
    means for train.csv. Summed step by step on the device, so they do not depend on how the host
    splits a chunk into pieces, and checkpointed with the seed, so a resume mid-chunk goes on summing."""

    metric_sums: dict  # learner metric -> sum over the steps whose update was kept
    updates: jax.Array  # [] int32, updates kept
    policy_steps: jax.Array  # [] int32, steps acted by a learned policy (after warm-up)
    explore_steps: jax.Array  # [] int32, of those, steps acted by the explore policy
    episodes: jax.Array  # [] int32, episodes finished
    return_sum: jax.Array  # [] float32, sum of the finished episodes' returns


@struct.dataclass
class SeedState:
    """Everything one seed carries from step to step. Under the trainer, each leaf has a leading seed axis."""

    learner: Any  # the learner's state (for BOXD: both learners)
    env: Any  # brax State of the auto-resetting, time-limited env
    buffer: buffer_lib.ReplayBuffer
    schedule: Any  # the annealing schedule (numeric leaves), or None for single-policy learners
    key: jax.Array  # this seed's PRNG key for the training loop
    seed: jax.Array  # [] uint32, the seed's integer (evaluation keys derive from it)
    episode_return: jax.Array  # [] float32, return of the episode in progress
    failed_step: jax.Array  # [] int32, step of the first non-finite value; -1 while healthy
    failed_reason: jax.Array  # [] int32, NONFINITE_* bitmask of that step
    chunk: ChunkStats  # the sums train.csv's next row is made of


@struct.dataclass
class TrainState:
    """The carry of the whole program: all seeds, and the env-step counter they share."""

    seeds: SeedState  # leading seed axis on every leaf
    step: jax.Array  # [] int32, unbatched: steps every seed has taken so far
    # Run constants as unbatched leaves rather than baked-in constants, so runs that differ only
    # in their step budget or warm-up share one compiled program (and the compile cache).
    warmup: jax.Array  # [] int32, steps of uniform-random acting before updates start
    schedule_horizon: jax.Array  # [] int32, T of the annealing schedule


# How TrainState is laid out over the devices: the seed axis split, the shared scalars replicated.
STATE_SPECS = TrainState(seeds=SEEDS, step=REPLICATED, warmup=REPLICATED, schedule_horizon=REPLICATED)


@struct.dataclass
class Prefetch:
    """The next step's minibatch, gathered at the end of the step before: slot indices and rows."""

    idx: jax.Array  # [batch] int32
    rows: Any  # types.Batch of those slots as the buffer held them


@struct.dataclass
class StepCarry:
    """What one step hands the next within a chunk."""

    seeds: SeedState
    prefetch: Prefetch


@struct.dataclass
class StepOutcome:
    """What a learner's `observe` hook sees after each step of its seed (see `types.Learner`)."""

    transition: buffer_lib.Transition  # as stored in the buffer
    episode_done: jax.Array  # [] bool, the step ended an episode (termination or time limit)
    episode_return: jax.Array  # [] float32, that episode's return where done
    step: jax.Array  # [] int32, the env step just taken (counting from 0); the same for every seed
    learning: jax.Array  # [] bool, warm-up is over; the same for every seed
    key: jax.Array  # this seed's key for this step's hook (drawn from no other stream's keys)
