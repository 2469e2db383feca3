"""One training step of every seed, as named functions; `train_step` composes them.

    choose_policy  dual learners: explore or task policy per seed, by the annealing schedule (Eq. 9)
    act            uniform random during warm-up, else the learner's own acting rule
    before_update  the learner's own pre-update hook, if it has one (types.Learner.before_update)
    env_step       one batched env step of all seeds (auto-reset included)
    store          the transition, with the true next observation, into each seed's buffer
    update         one learner update per env step on the minibatch prefetched for this step
    freeze         a seed's first non-finite value freezes its learner at its last finite state (unless
                   `nonfinite` is off, which skips the check)
    observe        the learner's own per-step hook, if it has one (types.Learner.observe)
    tally          per-seed sums for train.csv

The per-seed pieces are written for one seed and `jax.vmap`ped; the env alone is stepped as one
batch of all seeds, so its auto-reset stays a real branch, taken once per episode. The step
counter is unbatched and shared by all seeds, so `learning` (warm-up is over) is one scalar.

Gating is by select: the policy's action and the update are computed at every step, warm-up
included, and a select keeps what applies. A conditional would skip that work during warm-up, but
on a GPU each conditional waits for its predicate on the host (docs/performance.md).

The minibatch of step t is gathered at the end of step t-1 (`prefetch`), so that no step's gather
reads the buffer its own add writes (XLA would then copy the buffer every step). Without
`overlap` it is drawn as if after step t's add (the paper's order), and `complete` puts step t's
transition into it; with `overlap` it is the buffer before that add, so the update need not wait
for the env and runs while host physics (`--backend mujoco`) steps.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp

from boxd_mjx.agents import networks as nets
from boxd_mjx.agents.types import Learner
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training.state import (NONFINITE_ENV, NONFINITE_LOSS, NONFINITE_PARAMS, OBSERVE_FOLD, ChunkStats, Prefetch,
                                     SeedState, StepCarry, StepOutcome)
from envs import wrappers as env_wrappers


class StepKeys(NamedTuple):
    next: jax.Array  # the seed's key for the next step
    choose: jax.Array
    act: jax.Array
    update: jax.Array


def step_keys(key: jax.Array) -> StepKeys:
    """The keys of one step, per seed, from each seed's carried key [S, 2]."""
    keys = jax.vmap(lambda k: jax.random.split(k, 4))(key)
    return StepKeys(keys[:, 0], keys[:, 1], keys[:, 2], keys[:, 3])


def choose_policy(schedule: Any, seeds: SeedState, key: jax.Array, step: jax.Array,
                  schedule_horizon: jax.Array) -> jax.Array:
    """[S] bool: which seeds act by their explore policy (always False for single-policy learners)."""
    if schedule is None:
        return jnp.zeros(seeds.key.shape[:1], bool)
    choose = lambda s, k: s.choose_explore(k, step, schedule_horizon)
    return jax.vmap(choose)(seeds.schedule, key)


def act(learner: Learner, seeds: SeedState, key: jax.Array, explore: jax.Array, learning: jax.Array) -> jax.Array:
    """[S, A] actions: the learner's exploring action after warm-up, uniform in [-1, 1] before."""
    policy = jax.vmap(lambda state, obs, k, e: learner.act(state, obs, k, False, explore=e))(
        seeds.learner, seeds.env.obs, key, explore)
    uniform = jax.vmap(lambda k: jax.random.uniform(k, policy.shape[1:], jnp.float32, -1.0, 1.0))(key)
    return jnp.where(learning, policy, uniform)


def env_step(env: Any, env_state: Any, action: jax.Array, alongside: Optional[Callable] = None,
             inputs: Any = ()) -> tuple[Any, Any]:
    """(the env state after one step of every seed, `alongside(*inputs)` or None).

    The previous step's `done` is consumed here: zeroing it keeps an env that carries `done` through
    `step` from resetting again. `alongside` runs between the two halves of the physics step (the
    barriers order it there), so a host-physics step runs on host threads meanwhile."""
    env_in = env_state.replace(done=jnp.zeros_like(env_state.done))
    if alongside is None:
        return env.step(env_in, action), None
    pending = env_wrappers.step_begin(env, env_in, action)
    inputs, pending = jax.lax.optimization_barrier((inputs, pending))
    result = alongside(*inputs)
    result, pending = jax.lax.optimization_barrier((result, pending))
    return env_wrappers.step_end(env, pending), result


def store(seeds: SeedState, action: jax.Array, env_state: Any) -> tuple[buffer_lib.ReplayBuffer, buffer_lib.Transition]:
    """Each seed's buffer with this step's transition added. A finished episode's next observation
    is the pre-reset one (`final_obs`); a time limit is a truncation, never a termination."""
    done = env_state.done.astype(jnp.float32)
    truncated = env_state.info["truncation"].astype(jnp.float32)
    next_obs = jnp.where(done[:, None] > 0, env_state.info["final_obs"], env_state.obs)
    transition = buffer_lib.Transition(obs=seeds.env.obs, action=action, reward=env_state.reward, next_obs=next_obs,
                                       terminated=done * (1.0 - truncated), truncated=truncated)
    return jax.vmap(buffer_lib.add)(seeds.buffer, transition), transition


def sample_key(update_key: jax.Array) -> jax.Array:
    """The key that draws the minibatch of the update `update_key` drives: its first split half."""
    return jax.random.split(update_key)[0]


def prefetch(buffer: buffer_lib.ReplayBuffer, keys: StepKeys, batch_size: int, overlap: bool) -> Prefetch:
    """The minibatch of the step that `keys` belong to, gathered from `buffer` before that step: as
    if after its add (completed by `complete`), or with `overlap` from the buffer as it is."""
    def one(seed_buffer, key):
        if overlap:
            idx = buffer_lib.sample_indices(seed_buffer, sample_key(key), batch_size)
            return Prefetch(idx=idx, rows=buffer_lib.rows(seed_buffer, idx))
        idx, rows = buffer_lib.sample_before_add(seed_buffer, sample_key(key), batch_size)
        return Prefetch(idx=idx, rows=rows)

    return jax.vmap(one)(buffer, keys.update)


def complete(fetched: Prefetch, buffer: buffer_lib.ReplayBuffer, transition: buffer_lib.Transition) -> Any:
    """The prefetched rows with this step's transition where an index is the slot it was written to."""
    return jax.vmap(buffer_lib.complete_sample)(fetched.idx, fetched.rows, buffer.position, transition)


def before_update(learner: Learner, seeds: SeedState, step: jax.Array) -> SeedState:
    """`seeds` with the learner's pre-update hook (`types.Learner.before_update`) applied to the
    seeds still healthy; unchanged if it has none. `step` stays unbatched under the vmap, so a
    learner's `lax.cond` on it is a real branch. What it returns is what the update starts from and
    what `freeze` falls back to."""
    if learner.before_update is None:
        return seeds
    # The hook leaves frozen seeds alone itself: a select after its branch would keep the old state
    # alive past it, and XLA would then copy the whole state on every step the branch is not taken.
    hooked = jax.vmap(learner.before_update, in_axes=(0, None, 0))(seeds.learner, step, seeds.failed_step < 0)
    return seeds.replace(learner=hooked)


def update(learner: Learner, learner_state: Any, batch: Any, key: jax.Array, learning: jax.Array,
           update_index: Optional[jax.Array] = None) -> tuple[Any, dict]:
    """Every seed's learner updated on its batch; metrics are zero during warm-up (the state is
    dropped then by `freeze`). `update_index`, if given, reaches every seed's batch unbatched
    (`types.Batch.update_index`)."""
    def one(state, seed_batch, k):
        if update_index is not None:
            seed_batch = seed_batch.replace(update_index=update_index)
        new_state, metrics = learner.update(state, seed_batch, jax.random.split(k)[1])
        return new_state, {name: jnp.asarray(value, jnp.float32) for name, value in metrics.items()}

    new_state, metrics = jax.vmap(one)(learner_state, batch, key)
    return new_state, {name: jnp.where(learning, value, 0.0) for name, value in metrics.items()}


def nonfinite_reason(metrics: dict, learner_state: Any, transition: buffer_lib.Transition,
                     learning: jax.Array) -> jax.Array:
    """[S] int32 NONFINITE_* bitmask of this step: loss, new parameters (after warm-up), env."""
    env_finite = jnp.all(jnp.isfinite(transition.next_obs), axis=-1) & jnp.isfinite(transition.reward)
    return (
        jnp.where(jax.vmap(is_finite_tree)(metrics), 0, NONFINITE_LOSS)
        | jnp.where(jax.vmap(is_finite_tree)(learner_state) | ~learning, 0, NONFINITE_PARAMS)
        | jnp.where(env_finite, 0, NONFINITE_ENV)
    ).astype(jnp.int32)


def freeze(seeds: SeedState, new_learner: Any, reason: jax.Array, learning: jax.Array,
           step: jax.Array) -> tuple[Any, jax.Array, SeedState]:
    """(learner, kept, seeds with failures recorded): the update is kept where the seed is healthy,
    this step is finite and warm-up is over; a seed's first failure records its step and reason."""
    healthy = seeds.failed_step < 0
    first_failure = healthy & (reason != 0)
    kept = healthy & (reason == 0) & learning
    seeds = seeds.replace(failed_step=jnp.where(first_failure, step, seeds.failed_step).astype(jnp.int32),
                          failed_reason=jnp.where(first_failure, reason, seeds.failed_reason).astype(jnp.int32))
    return nets.select(kept, new_learner, seeds.learner), kept, seeds


def observe(learner: Learner, seeds: SeedState, learner_state: Any, transition: buffer_lib.Transition,
            done: jax.Array, episode_return: jax.Array, step: jax.Array, learning: jax.Array,
            update_key: jax.Array) -> Any:
    """The learner's per-step hook (`types.Learner.observe`) for the seeds still healthy; the
    learner state unchanged if it has none. `step` and `learning` stay unbatched under the vmap,
    so a learner's `lax.cond` on the step is a real branch. The hook's key is a fold_in of the
    step's update key, so learners without the hook draw exactly the keys they always did."""
    if learner.observe is None:
        return learner_state
    key = jax.vmap(lambda k: jax.random.fold_in(k, OBSERVE_FOLD))(update_key)
    outcome = StepOutcome(transition=transition, episode_done=done > 0, episode_return=episode_return,
                          step=step, learning=learning, key=key)
    axes = StepOutcome(transition=0, episode_done=0, episode_return=0, step=None, learning=None, key=0)
    observed = jax.vmap(learner.observe, in_axes=(0, axes))(learner_state, outcome)
    return nets.select(seeds.failed_step < 0, observed, learner_state)


def zero_stats(num_seeds: int, metric_names: tuple[str, ...]) -> ChunkStats:
    """A chunk's sums before its first step, for `num_seeds` seeds."""
    zeros, counts = jnp.zeros((num_seeds,), jnp.float32), jnp.zeros((num_seeds,), jnp.int32)
    return ChunkStats(metric_sums={name: zeros for name in metric_names}, updates=counts, policy_steps=counts,
                      explore_steps=counts, episodes=counts, return_sum=zeros)


def tally(stats: ChunkStats, metrics: dict, kept: jax.Array, learning: jax.Array, explore: jax.Array,
          done: jax.Array, episode_return: jax.Array) -> ChunkStats:
    """This step added to the chunk's per-seed sums."""
    return ChunkStats(
        metric_sums={name: total + jnp.where(kept, metrics[name], 0.0) for name, total in stats.metric_sums.items()},
        updates=stats.updates + kept.astype(jnp.int32),
        policy_steps=stats.policy_steps + learning.astype(jnp.int32),
        explore_steps=stats.explore_steps + (learning & explore).astype(jnp.int32),
        episodes=stats.episodes + done.astype(jnp.int32),
        return_sum=stats.return_sum + done * episode_return,
    )


class Acting(NamedTuple):
    """What a step has decided before its env step: the keys, warm-up's end, the acting policy, the action."""

    keys: StepKeys
    learning: jax.Array  # [] bool, unbatched
    explore: jax.Array  # [S] bool
    action: jax.Array  # [S, A]
    update_index: Optional[jax.Array]  # [] int32, unbatched: updates every healthy seed has kept; None: not passed


def begin(parts: Any, step: jax.Array, warmup: jax.Array, schedule_horizon: jax.Array,
          carry: StepCarry) -> tuple[StepCarry, Acting]:
    """The first phases of step `step`: keys, the acting policy and the action of every seed, then
    the learner's pre-update hook (`before_update`: the carry returned holds its result)."""
    seeds = carry.seeds
    keys = step_keys(seeds.key)
    learning = step >= warmup  # unbatched: one value for all seeds
    explore = choose_policy(parts.schedule, seeds, keys.choose, step, schedule_horizon)
    action = act(parts.learner, seeds, keys.act, explore, learning)
    carry = carry.replace(seeds=before_update(parts.learner, seeds, step))
    # One update a step from warm-up's end on, kept by every healthy seed (a failed seed's is dropped).
    update_index = jnp.asarray(step - warmup, jnp.int32) if parts.branch_delays else None
    return carry, Acting(keys=keys, learning=learning, explore=explore, action=action, update_index=update_index)


def overlapped_update(parts: Any, acting: Acting) -> Callable:
    """With `overlap`, the update of the prefetched batch as `env_step`'s `alongside` (its inputs:
    the learner state and the prefetched rows)."""
    return lambda state, batch: update(parts.learner, state, batch, acting.keys.update, acting.learning,
                                       acting.update_index)


def finish(parts: Any, step: jax.Array, carry: StepCarry, acting: Acting, env_state: Any,
           overlapped: Optional[tuple[Any, dict]] = None) -> StepCarry:
    """The phases after the env step: store, update (unless `overlapped` holds its result), freeze,
    observe, tally, and the next step's minibatch."""
    seeds, learner, keys, learning = carry.seeds, parts.learner, acting.keys, acting.learning
    buffer, transition = store(seeds, acting.action, env_state)
    if overlapped is None:
        batch = complete(carry.prefetch, seeds.buffer, transition)
        new_learner, metrics = update(learner, seeds.learner, batch, keys.update, learning, acting.update_index)
    else:
        new_learner, metrics = overlapped

    if parts.config.nonfinite == "off":  # no check: the select below then fuses into the update's own pass
        reason = jnp.zeros_like(seeds.failed_step)
    else:
        reason = nonfinite_reason(metrics, new_learner, transition, learning)
    new_learner, kept, seeds = freeze(seeds, new_learner, reason, learning, step)
    done = env_state.done.astype(jnp.float32)
    episode_return = seeds.episode_return + env_state.reward
    new_learner = observe(learner, seeds, new_learner, transition, done, episode_return, step, learning,
                          keys.update)
    stats = tally(seeds.chunk, metrics, kept, learning, acting.explore, done, episode_return)

    seeds = seeds.replace(learner=new_learner, env=env_state, buffer=buffer, key=keys.next, chunk=stats,
                          episode_return=jnp.where(done > 0, 0.0, episode_return))
    return StepCarry(seeds=seeds,
                     prefetch=prefetch(buffer, step_keys(keys.next), parts.config.batch_size, parts.config.overlap))


def train_step(parts: Any, step: jax.Array, warmup: jax.Array, schedule_horizon: jax.Array, carry: StepCarry) -> StepCarry:
    """Step `step` of every seed: `parts` (a build.Parts) gives the env, learner and schedule."""
    carry, acting = begin(parts, step, warmup, schedule_horizon, carry)
    if parts.config.overlap:  # the update of the prefetched batch runs during the physics step
        env_state, overlapped = env_step(parts.env, carry.seeds.env, acting.action,
                                         alongside=overlapped_update(parts, acting),
                                         inputs=(carry.seeds.learner, carry.prefetch.rows))
    else:
        (env_state, _), overlapped = env_step(parts.env, carry.seeds.env, acting.action), None
    return finish(parts, step, carry, acting, env_state, overlapped)


def is_finite_tree(tree: Any) -> jax.Array:
    """[] bool: every inexact leaf of `tree` is finite."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)
