"""The training program: act, step, store and update for every seed in one compiled `lax` loop.

`make_train(config)` does the static set-up in Python (env, learner, shapes, schedule) and returns a
`TrainProgram` of pure functions over named dataclass carries, PureJaxRL style:

    init_fn(seed_ints)        -> TrainState               seed i's part depends on seed_ints[i] alone
    chunk_fn(state, n)        -> TrainState, ChunkStats   n more steps of every seed
    evaluate_fn(state)        -> returns[seeds, episodes] deterministic task policy
    init / run_chunk / evaluate: the same, jitted (run_chunk donates `state`)

One loop iteration (`train_step`), for all seeds at once:
    1. choose the acting policy (dual learners: the annealing schedule, Eq. 9, per seed)
    2. act: uniform random for the first `warmup` steps, else the learner's exploring policy
    3. step the env; the auto-reset wrapper restarts a finished episode from a fresh initial state
    4. add (obs, action, reward, true next obs, terminated = done & ~truncation) to the buffer
    5. after warm-up, one learner update per env step; non-finite results freeze that seed

The per-seed pieces (learner init/act/update, buffer add/sample, schedule draw, finiteness) are
written for one seed and `jax.vmap`ped over the leading seed axis; the env alone is stepped as one
batch of all seeds (envs.wrappers.wrap(..., batched=True)), so its auto-reset `lax.cond(any(done))`
stays a real branch taken once per episode rather than a reset computed every step. The batched env
is also what a host-physics callback (issue 6) wants.

Several devices (`boxd_mjx.sharding`): the seed axis of every carried leaf is split over a 1-D mesh
of the devices (`config.devices`, default all), padded with discarded copies of the last seed to a
multiple of the device count. The jitted `init` / `run_chunk` / `evaluate` run the pure functions
below under `shard_map`, so each device runs the one-device program on its block of seeds; the host
loop gathers stats, returns and checkpoints to host arrays of the real seeds only.

Design choices:
- **Update gating.** The step counter `TrainState.step` is one unbatched scalar shared by all seeds,
  and the loop index is unbatched too, so `step >= warmup` is an unbatched predicate and
  `lax.cond(learning, vmap(update), skip)` runs one branch. (Had the counter been a per-seed,
  vmapped value, vmap would turn the cond into a select that runs the update during warm-up as well.)
  A test checks the compiled program keeps the `cond`. Random-vs-policy actions are gated the same way.
  `gating="select"` trades these conds (and the freeze's, below) for selects: on a GPU each cond
  waits on the host for its predicate, while a select computes both sides (the update also runs,
  unused, during warm-up). The two agree to float rounding; a test checks it.
  `warmup` and the schedule's `T` are unbatched leaves of `TrainState` too, not baked-in constants,
  so runs that differ only in step budget or warm-up share one compiled program.
- **Compile once.** The chunk length `n` is a traced argument of a `fori_loop`, so every chunk, the
  last partial one included, runs the same executable; `run` compiles it ahead of time and calls the
  compiled object, which cannot silently recompile.
- **Donation.** `run_chunk` donates its input state, so the buffers (the bulk of the memory) are
  updated in place and never copied; callers must use only the returned state.
- **Non-finite values.** After each update, every seed's losses, its new learner state and its env
  step are checked. A seed's first non-finite value freezes its learner at its last finite state
  (later updates are discarded), and records the step and a reason code; the other seeds go on
  untouched, and the frozen seed keeps being evaluated with its last finite policy (so IQM is not
  biased by dropping it). The host reports it with seed and step; with `nonfinite="stop"` it ends
  the run without writing a checkpoint for that chunk, so the last good checkpoint remains.
- **XLA:CPU options.** On the CPU every program is compiled without XLA's YNNPACK fusions
  (`CPU_COMPILER_OPTIONS`, where this jaxlib has the option): on the 2-core CPU they made the
  10-seed BOXD-TD3 update about 20 % slower (docs/performance.md).
- **Precision and random bits.** Each program body runs under `numerics(config.matmul_precision)`:
  `jax.default_matmul_precision` and `jax.threefry_partitionable(False)`, both baked into the traced
  program whoever calls it.
- **Keys.** Seed s's streams all come from PRNGKey(s) (fold_in of a stream id), so a seed's run does
  not depend on which other seeds share the program, nor on which device runs it; evaluation keys
  depend on (seed, step) only, so evaluating never perturbs training. The seed's integer travels in
  its state (`SeedState.seed`), so every function is a function of its block of seeds alone.
"""
from __future__ import annotations

import collections
import contextlib
import dataclasses
import datetime
import functools
import json
import os
import platform
import signal
import sys
import threading
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct
from tqdm import tqdm

from boxd_mjx import buffer as buffer_lib
from boxd_mjx import checkpoint as checkpoint_lib
from boxd_mjx import config as config_lib
from boxd_mjx import evaluation
from boxd_mjx import metrics as metrics_lib
from boxd_mjx import policy as policy_lib
from boxd_mjx import rundir as rundir_lib
from boxd_mjx import sharding as sharding_lib
from boxd_mjx.config import TrainConfig
from boxd_mjx.sharding import REPLICATED, SEEDS
from boxd_mjx.types import Learner

# Independent PRNG streams of one seed, all derived from PRNGKey(seed).
INIT_STREAM, ENV_STREAM, RUN_STREAM, EVAL_STREAM = 0, 1, 2, 3

# Reason codes of a seed's first non-finite value (a bitmask).
NONFINITE_LOSS, NONFINITE_PARAMS, NONFINITE_ENV = 1, 2, 4
NONFINITE_REASONS = {NONFINITE_LOSS: "loss", NONFINITE_PARAMS: "parameters", NONFINITE_ENV: "env observation/reward"}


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


@struct.dataclass
class TrainState:
    """The carry of the whole program: all seeds, and the env-step counter they share."""

    seeds: SeedState  # leading seed axis on every leaf
    step: jax.Array  # [] int32, unbatched: steps every seed has taken so far
    # Run constants as unbatched leaves rather than baked-in constants, so runs that differ only
    # in their step budget or warm-up share one compiled program (and the compile cache).
    warmup: jax.Array  # [] int32, steps of uniform-random acting before updates start
    total_steps: jax.Array  # [] int32, T of the annealing schedule


# How TrainState is laid out over the devices: the seed axis split, the shared scalars replicated.
STATE_SPECS = TrainState(seeds=SEEDS, step=REPLICATED, warmup=REPLICATED, total_steps=REPLICATED)


@struct.dataclass
class ChunkStats:
    """Per-seed sums over one chunk; the host turns them into means for train.csv."""

    metric_sums: dict  # learner metric -> sum over the steps whose update was kept
    updates: jax.Array  # [] int32, updates kept
    policy_steps: jax.Array  # [] int32, steps acted by a learned policy (after warm-up)
    explore_steps: jax.Array  # [] int32, of those, steps acted by the explore policy
    episodes: jax.Array  # [] int32, episodes finished
    return_sum: jax.Array  # [] float32, sum of the finished episodes' returns


@struct.dataclass
class _LoopCarry:
    seed: SeedState
    stats: ChunkStats
    batch: Any = None  # this step's minibatch, gathered at the end of the step before (`carried_batch`)


@dataclasses.dataclass(frozen=True)
class TrainProgram:
    """What `make_train` builds: the static set-up and the pure/jitted functions over it.

    The pure functions work on any number of seeds (one device's block); the jitted ones run them on
    the padded seed list `layout.run_seeds`, split over `layout.mesh`. `host_state` / `place_state`
    convert between that and host arrays of the real seeds only (what checkpoints hold)."""

    config: TrainConfig
    seeds: tuple[int, ...]  # the real seeds, as configured
    layout: sharding_lib.SeedLayout
    env: Any
    eval_env: Any
    learner: Learner
    obs_size: int
    action_size: int
    metric_names: tuple[str, ...]  # the learner's metrics, as logged to train.csv
    # Pure functions of a block of seeds (re-jit them with other shardings or inside a benchmark;
    # `jax.jit(chunk_fn, donate_argnums=0)` is the unsharded one-device program):
    init_fn: Callable[[jax.Array], TrainState]  # seed ints [S] -> initial state
    chunk_fn: Callable[[TrainState, jax.Array], tuple[TrainState, ChunkStats]]  # (state, n) -> n steps on
    evaluate_fn: Callable[[TrainState], jax.Array]  # state -> returns [S, episodes]
    # The same over all devices, jitted with the layout's shardings; run_chunk donates its state:
    init: Callable[[jax.Array], TrainState]
    run_chunk: Callable[[TrainState, jax.Array], tuple[TrainState, ChunkStats]]
    evaluate: Callable[[TrainState], jax.Array]
    compiler_options: Optional[dict] = None  # what every program above was compiled with
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    def seed_array(self) -> jax.Array:
        """The padded seed integers, placed on the devices: `init`'s argument."""
        return self.layout.place(np.asarray(self.layout.run_seeds, np.uint32), SEEDS)

    def abstract_state(self) -> TrainState:
        """Shapes, dtypes and shardings of the TrainState as run (padded seeds), without allocating it."""
        if "abstract" not in self._compiled:
            abstract = self._abstract(len(self.layout.run_seeds))
            shardings = jax.tree_util.tree_broadcast(self.layout.shardings(STATE_SPECS), abstract)
            self._compiled["abstract"] = jax.tree_util.tree_map(
                lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shardings)
        return self._compiled["abstract"]

    def saved_abstract_state(self) -> TrainState:
        """Shapes and dtypes of the state of the real seeds only: what a checkpoint holds, whatever
        the device count."""
        return self._abstract(len(self.seeds))

    def _abstract(self, num_seeds: int) -> TrainState:
        abstract = jax.eval_shape(self.init_fn, jax.ShapeDtypeStruct((num_seeds,), jnp.uint32))
        for path, leaf in jax.tree_util.tree_flatten_with_path(abstract.seeds)[0]:
            if leaf.ndim == 0 or leaf.shape[0] != num_seeds:  # it could not be split by seed
                raise ValueError(f"SeedState{jax.tree_util.keystr(path)} has shape {leaf.shape}, "
                                 f"without the leading seed axis ({num_seeds})")
        return abstract

    def compiled(self) -> tuple[Callable, Callable]:
        """(run_chunk, evaluate) compiled ahead of time for this program's state, once per program.

        The executables accept only these exact shapes, so a chunk can never silently recompile."""
        if "run_chunk" not in self._compiled:
            abstract = self.abstract_state()
            steps = jax.ShapeDtypeStruct((), jnp.int32, sharding=self.layout.replicated)
            self._compiled["run_chunk"] = self.run_chunk.lower(abstract, steps).compile()
            self._compiled["evaluate"] = self.evaluate.lower(abstract).compile()
        return self._compiled["run_chunk"], self._compiled["evaluate"]

    # --- host <-> devices ---------------------------------------------------------------------
    def host_state(self, state: TrainState) -> TrainState:
        """`state` as host numpy arrays of the real seeds only (padding dropped)."""
        host = sharding_lib.to_host(state)
        return host.replace(seeds=self.layout.trim(host.seeds))

    def place_state(self, host: TrainState) -> TrainState:
        """The inverse of `host_state`: pads the seeds and places the state with this run's shardings."""
        return self.layout.place(host.replace(seeds=self.layout.pad(host.seeds)), STATE_SPECS)

    def host_seeds(self, tree: Any) -> Any:
        """Per-seed outputs (stats, returns) as host arrays of the real seeds only."""
        return self.layout.trim(sharding_lib.to_host(tree))

    def steps_array(self, n: int) -> jax.Array:
        """A chunk length, placed as `run_chunk` takes it."""
        return jax.device_put(np.int32(n), self.layout.replicated)

    def buffer_bytes(self) -> int:
        """Replay memory of all seeds run (padding included), over all devices."""
        return buffer_lib.memory_bytes(len(self.layout.run_seeds), self.config.buffer_size, self.obs_size, self.action_size)


# ---------------------------------------------------------------------------------------------
# Building the env and learner from the config
# ---------------------------------------------------------------------------------------------


def make_envs(config: TrainConfig) -> tuple[Any, Any]:
    """(training env: all seeds as one batch, time limit, fresh auto-reset; evaluation env: plain)."""
    import envs

    raw = envs.make(config.task, **env_settings(config))
    return envs.wrappers.wrap(raw, episode_length=config.episode_length, batched=True), raw


def env_settings(config: TrainConfig) -> dict[str, Any]:
    return {"solver": config.solver, "backend": config_lib.resolved_backend(config)}


def make_learner(config: TrainConfig) -> Learner:
    from boxd_mjx import learners

    return learners.make_learner(config.algo, **config_lib.learner_settings(config))


def make_schedule(config: TrainConfig) -> Any:
    from boxd_mjx import schedule

    return schedule.parse_schedule(config.schedule)


def seed_key(seed: jax.Array | int) -> jax.Array:
    """The root key of one seed: PRNGKey(seed), independent of which other seeds run beside it."""
    return jax.random.PRNGKey(seed)


def _is_finite_tree(tree: Any) -> jax.Array:
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)
              if jnp.issubdtype(jnp.asarray(x).dtype, jnp.inexact)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.asarray(True)


# ---------------------------------------------------------------------------------------------
# The program
# ---------------------------------------------------------------------------------------------


@contextlib.contextmanager
def numerics(precision: str):
    """What every traced program body of the trainer runs under: the run's matmul precision, and
    JAX's non-partitionable threefry layout (the default of the JAX versions the paper's code ran on;
    the same distribution, other bits than jax >= 0.5's default, and on the 2-core CPU a 10-seed
    BOXD-TD3 update 305 -> 211 ms, docs/performance.md)."""
    with jax.default_matmul_precision(precision), jax.threefry_partitionable(False):
        yield


# No YNNPACK fusions on XLA:CPU (an empty list of fusion types): its fused dots and reductions
# (LayerNorm's sums among them) made the update slower than XLA's own dots and loop fusions
# (measured on the 2-core CPU, docs/performance.md).
CPU_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


@functools.cache
def platform_compiler_options(platform: str) -> tuple[tuple[str, str], ...]:
    """The compiler options the trainer adds on `platform`: `CPU_COMPILER_OPTIONS` on the CPU where
    this jaxlib knows them (a trial compile), else none."""
    if platform != "cpu":
        return ()
    try:
        probe = jax.device_put(jnp.zeros((), jnp.float32), jax.devices(platform)[0])
        jax.jit(lambda x: x + 1, compiler_options=CPU_COMPILER_OPTIONS).lower(probe).compile()
    except Exception:  # noqa: BLE001 - an XLA without the option: compile as it would
        return ()
    return tuple(CPU_COMPILER_OPTIONS.items())


def make_train(
    config: TrainConfig,
    env: Any = None,
    eval_env: Any = None,
    learner: Optional[Learner] = None,
    schedule: Any = None,
    compiler_options: Optional[dict] = None,
    platform_options: bool = True,
) -> TrainProgram:
    """Builds the training program for `config`.

    `env` must take a batch of seeds (reset: keys [S, 2]; step: actions [S, A]) with a time limit
    and auto-reset; `eval_env` is a single, unwrapped env. They, `learner` and `schedule` default to
    what the config names; tests and benchmarks inject their own. `compiler_options` go to every
    `jax.jit` (tests lower XLA's optimisation level to compile faster), over the platform's own
    (`platform_compiler_options`) unless `platform_options` is False."""
    config = config_lib.resolve(config)
    if env is None or eval_env is None:
        made_env, made_eval_env = make_envs(config)
        env = made_env if env is None else env
        eval_env = made_eval_env if eval_env is None else eval_env
    learner = make_learner(config) if learner is None else learner
    if not learner.dual:
        schedule = None
    elif schedule is None:
        schedule = make_schedule(config)

    obs_size, action_size = int(env.observation_size), int(env.action_size)
    batch_size = config.batch_size
    precision = config.matmul_precision
    layout = sharding_lib.make_layout(config.seed_list, config.devices)
    per_seed = jax.vmap
    select = config.gating == "select"  # gate act and update by select instead of cond (TrainConfig.gating)

    # --- per-seed pieces (vmapped over the seed axis below) -------------------------------------
    def init_learner(seed: jax.Array) -> Any:
        return learner.init(jax.random.fold_in(seed_key(seed), INIT_STREAM), obs_size, action_size, learner.config)

    def env_reset_key(seed: jax.Array) -> jax.Array:
        return jax.random.fold_in(seed_key(seed), ENV_STREAM)

    def empty_buffer(seed: jax.Array) -> buffer_lib.ReplayBuffer:
        del seed
        return buffer_lib.init(config.buffer_size, obs_size, action_size)

    def policy_action(learner_state, obs, key, explore):
        return learner.act(learner_state, obs, key, False, explore=explore)

    def random_action(key):
        return jax.random.uniform(key, (action_size,), jnp.float32, -1.0, 1.0)

    def choose_explore(seed_schedule, key, step, total_steps):
        return seed_schedule.choose_explore(key, step, total_steps)

    def update_learner(learner_state, replay, key):
        return learn(learner_state, sample_for_update(replay, key), key)

    def sample_key(key):
        """The key that draws the minibatch of the update `key` drives: its first split half."""
        return jax.random.split(key)[0]

    def sample_for_update(replay, key):
        """The minibatch of the update that `key` drives."""
        return buffer_lib.sample(replay, sample_key(key), batch_size)

    def learn(learner_state, batch, key):
        """The learner's update on `batch`, with the second split half of `key`."""
        new_state, metrics = learner.update(learner_state, batch, jax.random.split(key)[1])
        metrics = {name: jnp.asarray(value, jnp.float32) for name, value in metrics.items()}
        return new_state, metrics

    def step_keys(key):
        """(next, choose, act, update) keys of one step, per seed."""
        keys = per_seed(lambda k: jax.random.split(k, 4))(key)
        return keys[:, 0], keys[:, 1], keys[:, 2], keys[:, 3]

    def carried_batch(seed_state):
        """The minibatch of the step `seed_state` is about to take, gathered now and carried into it,
        so that no step's gather reads the buffer that step's add writes (XLA then copied each
        sampled buffer field every step). With `overlap` it is the whole minibatch (the update does
        not see this step's transition); with select gating, the indices and rows of a sample after
        this step's add, completed with its transition in the step (buffer.sample_before_add).
        With cond gating the sample stays inside the update's branch: None."""
        update_keys = step_keys(seed_state.key)[3]
        if config.overlap:
            return per_seed(sample_for_update)(seed_state.buffer, update_keys)
        if select:
            return per_seed(lambda b, k: buffer_lib.sample_before_add(b, sample_key(k), batch_size))(
                seed_state.buffer, update_keys)
        return None

    # The metrics' names come from the learner; their zeros are a skipped update's output.
    abstract_learner = jax.eval_shape(init_learner, jnp.zeros((), jnp.uint32))
    abstract_buffer = jax.eval_shape(empty_buffer, jnp.zeros((), jnp.uint32))
    _, metric_shapes = jax.eval_shape(update_learner, abstract_learner, abstract_buffer, jax.random.PRNGKey(0))
    metric_names = tuple(sorted(metric_shapes))

    def empty_stats(num_seeds: int) -> ChunkStats:
        zeros = jnp.zeros((num_seeds,), jnp.float32)
        counts = jnp.zeros((num_seeds,), jnp.int32)
        return ChunkStats(
            metric_sums={name: zeros for name in metric_names}, updates=counts, policy_steps=counts,
            explore_steps=counts, episodes=counts, return_sum=zeros,
        )

    # --- one step of every seed -----------------------------------------------------------------
    def train_step(step: jax.Array, warmup: jax.Array, total_steps: jax.Array, carry: _LoopCarry) -> _LoopCarry:
        seed, stats = carry.seed, carry.stats
        num_seeds = seed.key.shape[0]
        next_key, choose_key, act_key, update_key = step_keys(seed.key)
        learning = step >= warmup  # unbatched: one branch runs (module docstring)

        # CHOOSE THE ACTING POLICY
        if schedule is not None:
            explore = per_seed(choose_explore, in_axes=(0, 0, None, None))(seed.schedule, choose_key, step, total_steps)
        else:
            explore = jnp.zeros((num_seeds,), bool)

        # ACT
        def act_policy():
            return per_seed(policy_action)(seed.learner, seed.env.obs, act_key, explore)

        def act_random():
            return per_seed(random_action)(act_key)

        if select:
            action = jnp.where(learning, act_policy(), act_random())
        else:
            action = jax.lax.cond(learning, act_policy, act_random)

        # STEP THE ENV, STORE, UPDATE (once per env step after warm-up)
        # The env is one batch of all seeds, so the auto-reset's cond stays a real branch. The
        # previous step's done is consumed here: zeroing it keeps an env that carries `done`
        # through `step` (as envs.base.DMCEnv does) from re-triggering the reset on every step.
        env_in = seed.env.replace(done=jnp.zeros_like(seed.env.done))

        def skip(learner_state, replay, key):
            return learner_state, {name: jnp.zeros((num_seeds,), jnp.float32) for name in metric_names}

        def gated(update_fn, learner_state, data):
            """`update_fn` after warm-up. With select, it runs during warm-up too: its result is then
            dropped by the freeze's select below, and its metrics are zeroed here."""
            if not select:
                return jax.lax.cond(learning, per_seed(update_fn), skip, learner_state, data, update_key)
            new_state, metrics = per_seed(update_fn)(learner_state, data, update_key)
            return new_state, {name: jnp.where(learning, value, 0.0) for name, value in metrics.items()}

        def store(replay, env_state):
            done = env_state.done.astype(jnp.float32)
            truncated = env_state.info["truncation"].astype(jnp.float32)
            next_obs = jnp.where(done[:, None] > 0, env_state.info["final_obs"], env_state.obs)
            transition = buffer_lib.Transition(
                obs=seed.env.obs,
                action=action,
                reward=env_state.reward,
                next_obs=next_obs,
                terminated=done * (1.0 - truncated),
                truncated=truncated,
            )
            return per_seed(buffer_lib.add)(replay, transition), done, next_obs, transition

        if config.overlap:
            # The update samples the buffer as it stood before this step's transition, so it does
            # not wait for the env: the barriers put it between the two halves of the step, and a
            # host-physics step (--backend mujoco) runs on host threads meanwhile.
            from envs import wrappers as env_wrappers

            # The minibatch was gathered at the end of the previous step, after its add (or at
            # the chunk's start), and is carried: read inside this step, the buffer would be read
            # before the add writes it, and XLA then copies it whole every step (a test checks).
            pending = env_wrappers.step_begin(env, env_in, action)
            learner_in, batch, pending = jax.lax.optimization_barrier((seed.learner, carry.batch, pending))
            new_learner, metrics = gated(learn, learner_in, batch)
            new_learner, metrics, pending = jax.lax.optimization_barrier((new_learner, metrics, pending))
            env_state = env_wrappers.step_end(env, pending)
            replay, done, next_obs, _ = store(seed.buffer, env_state)
        else:
            env_state = env.step(env_in, action)
            replay, done, next_obs, transition = store(seed.buffer, env_state)
            if select:  # the carried sample, completed with this step's transition
                idx, rows = carry.batch
                batch = per_seed(buffer_lib.complete_sample)(idx, rows, seed.buffer.position, transition)
                new_learner, metrics = gated(learn, seed.learner, batch)
            else:
                new_learner, metrics = gated(update_learner, seed.learner, replay)
        env_finite = jnp.all(jnp.isfinite(next_obs), axis=-1) & jnp.isfinite(env_state.reward)

        # NON-FINITE CHECK: a failing seed keeps its last finite learner state
        # During warm-up no update counts (with cond it did not run, with select it is dropped, and
        # `gated` zeroes its metrics either way), so only its parameters need the `~learning`.
        reason = (
            jnp.where(per_seed(_is_finite_tree)(metrics), 0, NONFINITE_LOSS)
            | jnp.where(per_seed(_is_finite_tree)(new_learner) | ~learning, 0, NONFINITE_PARAMS)
            | jnp.where(env_finite, 0, NONFINITE_ENV)
        ).astype(jnp.int32)
        healthy = seed.failed_step < 0
        keep = healthy & (reason == 0)
        first_failure = healthy & (reason != 0)
        kept = keep & learning  # the seeds whose update of this step is applied

        keep_kept = functools.partial(buffer_lib.select_rows, kept)

        if select:  # a select over every parameter, every step
            new_learner = keep_kept(new_learner, seed.learner)
        else:  # unbatched predicate: the select runs only once some seed has failed
            new_learner = jax.lax.cond(jnp.all(keep), lambda new, old: new, keep_kept, new_learner, seed.learner)

        # LOG: per-seed sums over the chunk
        episode_return = seed.episode_return + env_state.reward
        stats = ChunkStats(
            metric_sums={name: total + jnp.where(kept, metrics[name], 0.0) for name, total in stats.metric_sums.items()},
            updates=stats.updates + kept.astype(jnp.int32),
            policy_steps=stats.policy_steps + learning.astype(jnp.int32),
            explore_steps=stats.explore_steps + (learning & explore).astype(jnp.int32),
            episodes=stats.episodes + done.astype(jnp.int32),
            return_sum=stats.return_sum + done * episode_return,
        )
        seed = seed.replace(
            learner=new_learner,
            env=env_state,
            buffer=replay,
            key=next_key,
            episode_return=jnp.where(done > 0, 0.0, episode_return),
            failed_step=jnp.where(first_failure, step, seed.failed_step).astype(jnp.int32),
            failed_reason=jnp.where(first_failure, reason, seed.failed_reason).astype(jnp.int32),
        )
        return _LoopCarry(seed=seed, stats=stats, batch=carried_batch(seed))

    # --- the whole program --------------------------------------------------------------------
    def init_fn(seed_ints: jax.Array) -> TrainState:
        """Every seed's initial state; seed i's part depends on the integer seed_ints[i] alone."""
        with numerics(precision):
            num_seeds = seed_ints.shape[0]
            seed_state = SeedState(
                # lax.map, not vmap: one seed's init is then the same program whatever the seed
                # count, so its weights are bitwise those of a run of that seed alone (a vmapped
                # init's matmuls may round differently at another batch size).
                learner=jax.lax.map(init_learner, seed_ints),
                env=env.reset(per_seed(env_reset_key)(seed_ints)),
                buffer=per_seed(empty_buffer)(seed_ints),
                schedule=None if schedule is None else jax.tree_util.tree_map(
                    lambda x: jnp.broadcast_to(x, (num_seeds,) + jnp.shape(x)), schedule
                ),
                key=per_seed(lambda s: jax.random.fold_in(seed_key(s), RUN_STREAM))(seed_ints),
                seed=seed_ints.astype(jnp.uint32),
                episode_return=jnp.zeros((num_seeds,), jnp.float32),
                failed_step=jnp.full((num_seeds,), -1, jnp.int32),
                failed_reason=jnp.zeros((num_seeds,), jnp.int32),
            )
            return TrainState(
                seeds=seed_state,
                step=jnp.zeros((), jnp.int32),
                warmup=jnp.asarray(config.warmup, jnp.int32),
                total_steps=jnp.asarray(config.schedule_horizon, jnp.int32),
            )

    def chunk_fn(state: TrainState, num_steps: jax.Array) -> tuple[TrainState, ChunkStats]:
        """`num_steps` (traced: any value, one compiled program) iterations of every seed."""
        with numerics(precision):
            num_steps = jnp.asarray(num_steps, jnp.int32)
            start = state.step
            carry = _LoopCarry(seed=state.seeds, stats=empty_stats(state.seeds.key.shape[0]),
                               batch=carried_batch(state.seeds))
            body = lambda i, c: train_step(start + i, state.warmup, state.total_steps, c)
            carry = jax.lax.fori_loop(0, num_steps, body, carry)
            return state.replace(seeds=carry.seed, step=start + num_steps), carry.stats

    evaluate_seeds = evaluation.make_evaluate(eval_env, learner.act, config.eval_episodes, config.horizon)

    def evaluate_fn(state: TrainState) -> jax.Array:
        """Returns [seeds, episodes]; episode keys depend only on (seed, step), not on training."""
        with numerics(precision):
            keys = per_seed(lambda s: jax.random.fold_in(jax.random.fold_in(seed_key(s), EVAL_STREAM), state.step))(
                state.seeds.seed
            )
            return evaluate_seeds(state.seeds.learner, keys)

    device_platform = layout.mesh.devices.ravel()[0].platform
    platform_defaults = dict(platform_compiler_options(device_platform)) if platform_options else {}
    jit_options = {"compiler_options": {**platform_defaults, **(compiler_options or {})} or None}
    return TrainProgram(
        config=config,
        seeds=layout.seeds,
        layout=layout,
        env=env,
        eval_env=eval_env,
        learner=learner,
        obs_size=obs_size,
        action_size=action_size,
        metric_names=metric_names,
        init_fn=init_fn,
        chunk_fn=chunk_fn,
        evaluate_fn=evaluate_fn,
        init=layout.compile_fn(init_fn, (SEEDS,), STATE_SPECS, **jit_options),
        run_chunk=layout.compile_fn(chunk_fn, (STATE_SPECS, REPLICATED), (STATE_SPECS, SEEDS), donate_argnums=0,
                                    **jit_options),
        evaluate=layout.compile_fn(evaluate_fn, (STATE_SPECS,), SEEDS, **jit_options),
        compiler_options=jit_options["compiler_options"],
    )


# ---------------------------------------------------------------------------------------------
# The host loop: chunks of eval_every steps, then evaluate, log, checkpoint
# ---------------------------------------------------------------------------------------------


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped the run after writing a checkpoint of `step`."""

    def __init__(self, signum: int, step: int, run_dir: str):
        super().__init__(f"interrupted by {signal.Signals(signum).name} at step {step:,}: a checkpoint of that step "
                         f"is in {run_dir}; continue with: python train.py --resume {run_dir}")
        self.signum, self.step, self.run_dir = signum, step, run_dir

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # 130 for SIGINT, 143 for SIGTERM


class StopSignals:
    """SIGINT and SIGTERM ask the host loop to stop at the end of the running piece (it then writes a
    checkpoint of that step). A second signal stops at once, as Python's default does. Handlers are
    installed only in the main thread (elsewhere signals cannot be caught) and restored after."""

    def __init__(self):
        self.signum: Optional[int] = None
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # the second one: stop now
            self.restore()
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\n{signal.Signals(signum).name}: stopping after the running piece and writing a checkpoint "
              "(again to stop at once)", file=sys.stderr, flush=True)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


# Seconds of training per piece: the progress bar's refresh, and how soon a stop signal is acted on.
PIECE_SECONDS = 2.0
FIRST_PIECE_STEPS = 10  # before any rate is measured


def piece_length(pace: "Pace", start: int, end: int, max_steps: int) -> int:
    """Steps of the next piece from `start`: about PIECE_SECONDS at the measured rate of its phase,
    at most `max_steps` and never past `end`. Results do not depend on it."""
    rate = pace.rate("warmup" if start < pace.warmup else "update")
    steps = FIRST_PIECE_STEPS if rate is None else int(PIECE_SECONDS / max(rate, 1e-9))
    return max(1, min(steps, max_steps, end - start))


class NonFiniteError(RuntimeError):
    """With nonfinite="stop": a seed went non-finite; the run ended with its last good checkpoint kept."""


@dataclasses.dataclass
class RunResult:
    run_dir: str
    summary: dict
    state: Optional[TrainState]  # the final training state on the devices, padding included (None if not kept)
    program: Optional[TrainProgram] = None

    def host_state(self) -> TrainState:
        """The final state as host arrays of the real seeds only (as a checkpoint holds it)."""
        return self.program.host_state(self.state)


def chunk_plan(start: int, total: int, every: int) -> list[int]:
    """Chunk lengths from `start` to `total`, each ending on a multiple of `every` or at `total`.

    Resuming from any checkpoint (always at a chunk end) replays the very same chunk boundaries."""
    lengths, step = [], start
    while step < total:
        end = min((step // every + 1) * every, total)
        lengths.append(end - step)
        step = end
    return lengths


class Pace:
    """Seconds per step of warm-up and of updating, measured apart, and the ETA they give.

    An updating step costs many times a warm-up step (on the CPU, ~20x for boxd-td3), so one average
    rate over both would promise a run ends hours before it does. A piece of training that straddles
    the end of warm-up is split with the warm-up rate already measured."""

    def __init__(self, warmup: int, total: int, eval_every: int):
        self.warmup, self.total, self.eval_every = warmup, total, eval_every
        self.seconds = {"warmup": 0.0, "update": 0.0}
        self.steps = {"warmup": 0, "update": 0}
        self.eval_s: Optional[float] = None  # the last evaluation's duration

    def _split(self, start: int, length: int) -> tuple[int, int]:
        warm = int(min(max(self.warmup - start, 0), length))
        return warm, length - warm

    def rate(self, phase: str) -> Optional[float]:
        """Seconds per step of `phase` ('warmup' or 'update'), None before it was measured."""
        return self.seconds[phase] / self.steps[phase] if self.steps[phase] else None

    def add(self, start: int, length: int, seconds: float) -> None:
        warm, update = self._split(start, length)
        if not update:
            phase_s = {"warmup": seconds}
        elif not warm:
            phase_s = {"update": seconds}
        elif self.rate("warmup") is not None:
            warm_s = min(warm * self.rate("warmup"), seconds)
            phase_s = {"warmup": warm_s, "update": seconds - warm_s}
        else:
            return  # a straddling first piece: no rate to split it with, so it teaches nothing
        for phase, t in phase_s.items():
            self.seconds[phase] += t
            self.steps[phase] += warm if phase == "warmup" else update

    def eta(self, step: int, evals_done_at_step: bool = True) -> Optional[float]:
        """Seconds left from `step`: the remaining warm-up and updating steps at their own measured
        rates, plus one evaluation per remaining chunk end. None while a needed rate is unmeasured."""
        warm, update = self._split(step, self.total - step)
        seconds = 0.0
        for phase, n in (("warmup", warm), ("update", update)):
            if n:
                rate = self.rate(phase)
                if rate is None:
                    return None
                seconds += n * rate
        evals = len(chunk_plan(step, self.total, self.eval_every)) + (0 if evals_done_at_step else 1)
        return seconds + evals * (self.eval_s or 0.0)

    def seed_steps_per_s(self, num_seeds: int) -> dict[str, Optional[float]]:
        """{'warmup': ..., 'update': ...} seed-steps/s, None where unmeasured."""
        rates = {phase: self.rate(phase) for phase in ("warmup", "update")}
        return {phase: num_seeds / rate if rate else None for phase, rate in rates.items()}


def _auto_run_name(config: TrainConfig) -> str:
    return f"{config.task}_{config.algo}_{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"


def prepare_run_dir(config: TrainConfig) -> tuple[str, TrainConfig, bool]:
    """(run_dir, config, resuming). For a resume, checks the config against the run's config.json."""
    if config.resume is not None:
        run_dir = config.resume
        config_path = os.path.join(run_dir, metrics_lib.CONFIG_FILE)
        if not os.path.isdir(run_dir):
            raise checkpoint_lib.CheckpointError(f"--resume {run_dir!r}: no such run directory")
        if not os.path.exists(config_path):
            raise checkpoint_lib.CheckpointError(f"--resume {run_dir!r}: no {metrics_lib.CONFIG_FILE} there, not a run directory")
        with open(config_path) as f:
            saved = config_lib.resolve(TrainConfig.from_dict(json.load(f)))  # resolved already, unless written before auto
        # "auto" on resume means what the run chose when it started, on whichever machine that was.
        config = config.replace(**{name: getattr(saved, name) for name in config_lib.AUTO_FIELDS
                                   if getattr(config, name) == "auto"})
        # Likewise an (n, k) left to the preset is the one the run's preset gave.
        config = config.replace(**{name: getattr(saved, name) for name in ("boxd_n", "boxd_k")
                                   if getattr(config, name) is None})
        mismatches = checkpoint_lib.config_mismatches(saved.identity(), config.identity())
        if mismatches:
            raise config_lib.ConfigError(
                f"--resume {run_dir!r}: the config differs from the run's {metrics_lib.CONFIG_FILE} "
                "(drop these flags to resume as it was):\n  " + "\n  ".join(mismatches)
            )
        return run_dir, config, True
    config = config_lib.resolve(config)
    run_dir = os.path.join(config.out, config.name or _auto_run_name(config))
    if config.name is None:
        base, suffix = run_dir, 1
        while os.path.exists(run_dir):
            run_dir, suffix = f"{base}-{suffix}", suffix + 1
    elif os.path.exists(run_dir) and os.listdir(run_dir):
        holder = rundir_lib.holder_of(run_dir)
        if holder is not None:
            raise rundir_lib.RunLockedError(
                f"--name {config.name!r}: {run_dir} is in use by process {holder['pid']} on {holder['host']}")
        raise config_lib.ConfigError(
            f"--name {config.name!r}: {run_dir} already holds a run; use --resume {run_dir} to continue it, "
            "or choose another --name"
        )
    try:
        os.makedirs(run_dir, exist_ok=True)
        if not os.access(run_dir, os.W_OK):
            raise PermissionError(f"{run_dir} is not writable")
    except OSError as error:
        raise config_lib.ConfigError(f"--out {config.out!r}: cannot create the run directory {run_dir} ({error})") from None
    metrics_lib.write_json(os.path.join(run_dir, metrics_lib.CONFIG_FILE), config.replace(resume=None).to_dict())
    return run_dir, config, False


def _versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "orbax.checkpoint", "mujoco", "mujoco.mjx", "brax"):
        module = sys.modules.get(name)
        if module is not None and hasattr(module, "__version__"):
            versions[name] = str(module.__version__)
    return versions


def _add_stats(total: Optional[ChunkStats], stats: ChunkStats) -> ChunkStats:
    """Host-side sum of two pieces' stats (float sums in float64)."""
    widen = lambda a: np.asarray(a, np.float64) if np.issubdtype(np.asarray(a).dtype, np.floating) else np.asarray(a)
    stats = jax.tree_util.tree_map(widen, stats)
    return stats if total is None else jax.tree_util.tree_map(np.add, total, stats)


def _chunk_means(stats: ChunkStats) -> dict[str, np.ndarray]:
    """Per-seed chunk means for train.csv from host stats (NaN where a chunk had no update or no
    finished episode)."""
    updates = np.asarray(stats.updates, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = {name: np.where(updates > 0, np.asarray(total) / updates, np.nan)
                 for name, total in stats.metric_sums.items()}
        policy = np.asarray(stats.policy_steps, np.float64)
        means["charts/explore_share"] = np.where(policy > 0, np.asarray(stats.explore_steps) / policy, np.nan)
        episodes = np.asarray(stats.episodes, np.float64)
        means["charts/episode_return"] = np.where(episodes > 0, np.asarray(stats.return_sum) / episodes, np.nan)
    means["charts/updates"] = np.asarray(stats.updates)
    return means


def run(
    config: TrainConfig,
    *,
    stop_at_step: Optional[int] = None,
    program: Optional[TrainProgram] = None,
    build: Optional[Callable[[TrainConfig], TrainProgram]] = None,
    log: Callable[[str], None] = print,
    keep_state: bool = True,
) -> RunResult:
    """Trains `config` end to end in a run directory (see `boxd_mjx.metrics` for its files).

    `stop_at_step` ends the loop after the chunk reaching that step, as if the process were killed
    there right after its checkpoint (tests use it). `program` injects a prebuilt `make_train`
    result, `build` a function making one from the (validated) config."""
    config_lib.validate(config)
    requested = config
    run_dir, config, resuming = prepare_run_dir(config)
    lock = rundir_lib.RunLock(run_dir)  # one process per run directory, from here to the exit
    if lock.describe_previous():
        log(lock.describe_previous())
    try:
        return _train(requested, config, run_dir, resuming, stop_at_step=stop_at_step, program=program,
                      build=build, log=log, keep_state=keep_state)
    except BaseException:
        # A fresh run that failed before its first evaluation leaves no half-made directory behind.
        checkpoints = os.path.join(run_dir, checkpoint_lib.CHECKPOINT_DIR)
        if (not resuming and not os.path.exists(os.path.join(run_dir, metrics_lib.EVAL_FILE))
                and not (os.path.isdir(checkpoints) and os.listdir(checkpoints))):
            _remove_run_dir(run_dir)
        raise
    finally:
        lock.release()


def _remove_run_dir(run_dir: str) -> None:
    """Deletes what a failed start wrote (config.json, the lock, an empty checkpoints/), no links."""
    for root, dirs, files in os.walk(run_dir, topdown=False):
        for name in files + dirs:
            path = os.path.join(root, name)
            if os.path.islink(path) or os.path.isfile(path):
                os.unlink(path)
            else:
                os.rmdir(path)
    os.rmdir(run_dir)


def _train(requested: TrainConfig, config: TrainConfig, run_dir: str, resuming: bool, *,
           stop_at_step: Optional[int], program: Optional[TrainProgram],
           build: Optional[Callable[[TrainConfig], TrainProgram]], log: Callable[[str], None],
           keep_state: bool) -> RunResult:
    """The body of `run`, inside the run directory's lock."""
    autos = [f"--{name.replace('_', '-')} {getattr(config, name)}" for name in config_lib.AUTO_FIELDS
             if getattr(requested, name) == "auto"]
    if autos:
        where = "of this run" if resuming else f"for {len(config.seed_list)} seeds on {jax.default_backend()}"
        log(f"auto settings {where}: " + ", ".join(autos))
    if config.algo.startswith("boxd-") and not resuming and None in (requested.boxd_n, requested.boxd_k):
        log(f"BOXD n = {config.boxd_n}, k = {config.boxd_k} (--preset {config.preset}, given flags kept)")
        if requested.boxd_fuse == "auto" and jax.default_backend() != "cpu" and not config_lib.fusable(config):
            log(f"BOXD unfused: n = {config.boxd_n} differs from the base's {config_lib.base_critics(config)} "
                "critics, so the two learners cannot be stacked")
    if program is None:
        program = (build or make_train)(config)
    seeds = list(program.seeds)
    layout = program.layout
    physics = getattr(getattr(program.env, "unwrapped", program.env), "backend", "?")
    log(f"{'resuming' if resuming else 'training'} {config.algo} on {config.task} ({physics} physics), "
        f"seeds {config.seeds}: outputs in {os.path.abspath(run_dir)}")
    log(layout.describe())

    # Memory, before compiling anything: each device holds its own block of seeds' buffers.
    report = buffer_lib.check_fits(layout.seeds_per_device, config.buffer_size, program.obs_size, program.action_size)
    log(report if layout.num_devices == 1 else f"per device: {report}")

    logger = metrics_lib.RunLogger(run_dir, f"{config.task} / {config.algo} ({len(seeds)} seeds)")
    checkpointer = checkpoint_lib.Checkpointer(run_dir, config.identity(), keep=config.keep_checkpoints,
                                               upgrade=config_lib.upgrade)
    saved_abstract = program.saved_abstract_state()  # the real seeds only, whatever the device count
    previous = {"train_s": 0.0, "failed": {}}
    if resuming:
        # Read and verify (hashes) before compiling: a corrupt newest checkpoint falls back to an older one.
        host_state, start_step, previous = checkpointer.restore_verified(
            saved_abstract, strict=config.resume_strict, log=log)
    elif checkpointer.steps():
        raise checkpoint_lib.CheckpointError(f"{checkpointer.directory} already holds checkpoints")

    # Compile once: the chunk (any length) and the evaluation.
    compile_start = time.perf_counter()
    run_chunk, evaluate = program.compiled()
    compile_s = time.perf_counter() - compile_start
    log(f"compiled the training chunk and the evaluation in {compile_s:.1f} s")
    # Before any state is placed: a clear error, not an OOM. Virtual CPU devices share the host's RAM.
    shared = layout.num_devices if jax.default_backend() == "cpu" else 1
    fits = buffer_lib.check_program_fits(run_chunk, copies=shared)
    if fits:
        log(fits)

    if resuming:
        state = program.place_state(host_state)  # onto this run's devices, whichever wrote it
        del host_state
        logger.truncate(start_step)
        log(f"resumed {run_dir} at step {start_step:,}")
    else:
        state, start_step = program.init(program.seed_array()), 0
        # A program may serve configs that differ only in these two leaves (see TrainState).
        state = state.replace(warmup=program.steps_array(config.warmup),
                              total_steps=program.steps_array(config.schedule_horizon))
    failed: dict[str, dict] = dict(previous.get("failed", {}))
    train_s = float(previous.get("train_s", 0.0))
    last_checkpoint = start_step
    status = "running"
    last_iqm = float("nan")

    bar = None
    if config.progress:
        # tqdm's own rate and ETA average warm-up and updating steps; ours (Pace) keeps them apart.
        bar = tqdm(total=config.steps, initial=start_step, unit="step", dynamic_ncols=True, desc=config.algo,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def summarise(step: int, seed_steps_per_s: float) -> dict:
        steps_logged, iqms, iqm_stds = logger.curve()
        final_returns = logger.eval_history.get(step, {})
        return {
            "run_dir": os.path.abspath(run_dir),
            "status": status,
            "task": config.task,
            "algo": config.algo,
            "seeds": seeds,
            "step": step,
            "steps": config.steps,
            "final": {
                "step": int(steps_logged[-1]) if len(steps_logged) else None,
                "iqm": float(iqms[-1]) if len(iqms) else None,
                "iqm_std": float(iqm_stds[-1]) if len(iqm_stds) else None,
                "returns": {str(s): r for s, r in final_returns.items()},
            },
            "best_iqm": float(np.max(iqms)) if len(iqms) else None,
            "failed_seeds": failed,
            "nonfinite_policy": config.nonfinite,
            "timing": {
                "compile_s": compile_s, "train_s": train_s, "seed_steps_per_s": seed_steps_per_s,
                # this process's pieces only (a resumed run measures its own part)
                "warmup_seed_steps_per_s": pace.seed_steps_per_s(len(seeds))["warmup"],
                "update_seed_steps_per_s": pace.seed_steps_per_s(len(seeds))["update"],
                "eval_s": pace.eval_s,
            },
            "buffer_bytes": program.buffer_bytes(),
            "physics_backend": physics,
            "device": str(layout.mesh.devices.ravel()[0]),
            "devices": [str(d) for d in layout.mesh.devices.ravel()],
            "seeds_per_device": layout.seeds_per_device,
            "padding_seeds": layout.padding,
            "versions": _versions(),
            "config": config.to_dict(),
        }

    step = start_step
    seed_steps_per_s = float("nan")
    pace = Pace(config.warmup, config.steps, config.eval_every)

    def show(step: int, evals_done: bool) -> None:
        eta = pace.eta(step, evals_done)
        rate = pace.seed_steps_per_s(len(seeds))
        current = rate["update"] if step > config.warmup and rate["update"] else rate["warmup"]
        bar.set_postfix_str(
            f"{current or float('nan'):,.0f} seed-steps/s, "
            f"ETA {'?' if eta is None else tqdm.format_interval(eta)}, eval IQM {last_iqm:.1f}", refresh=False
        )
        bar.update(step - bar.n)

    stop = StopSignals()
    log(f"training from step {start_step:,}; Ctrl-C (or SIGTERM) stops after the running piece, with a checkpoint")
    try:
        for length in chunk_plan(start_step, config.steps, config.eval_every):
            # TRAIN one chunk, in pieces of about PIECE_SECONDS each (at most progress_every steps;
            # the state is donated: only the returned one is valid). The same executable runs every
            # piece, so the results do not depend on the piece lengths; the stats are sums, added up
            # on the host. One piece stays queued behind the one running, so the device never waits
            # on the host, and a stop signal is acted on within about two pieces.
            tick = time.perf_counter()
            chunk_stats, last, end, queued = None, tick, step + length, collections.deque()
            dispatched_to = step
            while dispatched_to < end or queued:
                while dispatched_to < end and len(queued) < 2 and not stop.requested:
                    piece = piece_length(pace, dispatched_to, end, config.progress_every)
                    state, stats = run_chunk(state, program.steps_array(piece))
                    queued.append((piece, stats))
                    dispatched_to += piece
                if not queued:
                    break
                piece, stats = queued.popleft()
                stats = program.host_seeds(stats)  # the gather blocks until this piece is done
                now = time.perf_counter()
                pace.add(step, piece, now - last)
                step, last = step + piece, now
                chunk_stats = _add_stats(chunk_stats, stats)
                if bar is not None:
                    show(step, evals_done=False)
            if stop.requested:  # SIGINT / SIGTERM: a checkpoint of this exact step, then exit
                train_s += last - tick
                if checkpointer.latest_step() != step:
                    checkpointer.save(step, program.host_state(state), {"train_s": train_s, "failed": failed})
                status = f"interrupted ({stop.name})"
                logger.write_summary(summarise(step, seed_steps_per_s))
                raise Interrupted(stop.signum, step, run_dir)
            elapsed = last - tick
            means = _chunk_means(chunk_stats)
            train_s += elapsed
            seed_steps_per_s = len(seeds) * length / elapsed

            # NON-FINITE seeds, reported once with their seed and step
            failed_step, failed_reason = program.host_seeds((state.seeds.failed_step, state.seeds.failed_reason))
            newly_failed = [i for i, s in enumerate(seeds) if failed_step[i] >= 0 and str(s) not in failed]
            for i in newly_failed:
                reasons = [name for bit, name in NONFINITE_REASONS.items() if failed_reason[i] & bit]
                failed[str(seeds[i])] = {"step": int(failed_step[i]), "reason": ", ".join(reasons)}
                log(f"WARNING: seed {seeds[i]} produced a non-finite {' and '.join(reasons)} at step "
                    f"{int(failed_step[i]):,}; " + ("its learner is frozen at its last finite state, the other "
                    "seeds go on" if config.nonfinite == "freeze" else "stopping the run"))

            # EVALUATE and LOG
            tick = time.perf_counter()
            returns = program.host_seeds(evaluate(state)).mean(axis=1)
            pace.eval_s = time.perf_counter() - tick
            aggregate = logger.log_eval(step, seeds, returns)
            actors = program.host_seeds(policy_lib.actors_of(state.seeds.learner, program.learner.dual))
            policy_lib.export(run_dir, actors, task=config.task, algo=config.algo, seeds=seeds, step=step,
                              obs_size=program.obs_size, action_size=program.action_size,
                              hidden_sizes=config.hidden_sizes)
            last_iqm = aggregate["iqm"]
            means["failed_step"] = failed_step
            logger.log_train(step, seeds, means, {"charts/seed_steps_per_s": seed_steps_per_s})
            logger.plot()

            if newly_failed and config.nonfinite == "stop":
                status = "stopped: non-finite values"
                logger.write_summary(summarise(step, seed_steps_per_s))
                raise NonFiniteError(
                    f"seeds {[seeds[i] for i in newly_failed]} went non-finite "
                    f"({', '.join(f'seed {seeds[i]} at step {int(failed_step[i]):,}' for i in newly_failed)}); "
                    + (f"the last good checkpoint is step {checkpointer.latest_step():,} in {checkpointer.directory}"
                       if checkpointer.latest_step() is not None else "no checkpoint was written before it")
                )

            # CHECKPOINT at the first chunk end past each multiple of checkpoint_every, and at the end
            if step == config.steps or step // config.checkpoint_every > last_checkpoint // config.checkpoint_every:
                checkpointer.save(step, program.host_state(state), {"train_s": train_s, "failed": failed})
                last_checkpoint = step

            status = "finished" if step == config.steps else "running"
            logger.write_summary(summarise(step, seed_steps_per_s))
            if bar is not None:
                show(step, evals_done=True)
            if stop_at_step is not None and step >= stop_at_step:
                break
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
        checkpointer.close()
    if step == config.steps:
        status = "finished"
    summary = summarise(step, seed_steps_per_s)
    logger.write_summary(summary)
    return RunResult(run_dir=run_dir, summary=summary, state=state if keep_state else None, program=program)
