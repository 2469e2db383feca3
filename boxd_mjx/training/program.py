"""The compiled training program: `make_train(parts) -> TrainProgram`, PureJaxRL style.

`make_train` does the static set-up in Python and returns pure functions of named dataclasses:

    init_fn(seed_ints, warmup, schedule_horizon)
                              -> TrainState               seed i's part depends on seed_ints[i] alone
    chunk_fn(state, n)        -> TrainState, ChunkStats   n more steps of every seed (a fori_loop of
                                                          step.train_step; n is traced: one program)
    evaluate_fn(state)        -> EpisodeScores            the deterministic task policy's returns
                                                          [seeds, episodes], and success flags on
                                                          goal tasks (None elsewhere)

and the same jitted over the devices (`init`, `run_chunk`, which donates its state, `evaluate`):
each device runs the pure function on its block of seeds under `shard_map` (`boxd_mjx.training.sharding`).

Keys: all of seed s's streams come from PRNGKey(s), so a seed's run depends neither on the seeds
beside it nor on the device that runs it; evaluation keys depend on (seed, step) only.
Numerics: every body runs under the run's matmul precision and JAX's non-partitionable threefry
(`numerics`), and on the CPU compiles without XLA's YNNPACK fusions (docs/performance.md).
"""
from __future__ import annotations

import contextlib
import dataclasses
import functools
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from boxd_mjx.agents.types import Learner
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training import scoring
from boxd_mjx.training import sharding as sharding_lib
from boxd_mjx.training import step as step_lib
from boxd_mjx.training.build import Parts, build
from boxd_mjx.training.config import TrainConfig
from boxd_mjx.training.sharding import REPLICATED, SEEDS
from boxd_mjx.training.state import (ENV_STREAM, EVAL_STREAM, INIT_STREAM, RUN_STREAM, STATE_SPECS, ChunkStats, SeedState,
                            StepCarry, TrainState, seed_key)


@contextlib.contextmanager
def numerics(precision: str):
    """What every traced body runs under: the run's matmul precision, and JAX's non-partitionable
    threefry layout (the same distribution as the partitionable one, other bits)."""
    with jax.default_matmul_precision(precision), jax.threefry_partitionable(False):
        yield


# No YNNPACK fusions on XLA:CPU (an empty list of fusion types): slower than XLA's own here.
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


@dataclasses.dataclass(frozen=True)
class TrainProgram:
    """What `make_train` builds: the parts and the pure and jitted functions over them.

    The pure functions work on any number of seeds (one device's block); the jitted ones run them on
    the padded seed list `layout.run_seeds`, split over `layout.mesh`. `host_state` / `place_state`
    convert between that and host arrays of the real seeds only (what checkpoints hold)."""

    parts: Parts
    metric_names: tuple[str, ...]  # the learner's metrics, as logged to train.csv
    # Pure functions of a block of seeds (`jax.jit(chunk_fn, donate_argnums=0)` is the one-device program):
    init_fn: Callable[[jax.Array, jax.Array, jax.Array], TrainState]
    chunk_fn: Callable[[TrainState, jax.Array], tuple[TrainState, ChunkStats]]
    evaluate_fn: Callable[[TrainState], scoring.EpisodeScores]
    # The same over all devices, jitted with the layout's shardings; run_chunk donates its state:
    init: Callable[[jax.Array, jax.Array, jax.Array], TrainState]
    run_chunk: Callable[[TrainState, jax.Array], tuple[TrainState, ChunkStats]]
    evaluate: Callable[[TrainState], scoring.EpisodeScores]
    with_success: bool = False  # the evaluation scores episodes by success too (goal tasks: the PointMazes)
    compiler_options: Optional[dict] = None  # what every program above was compiled with
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    # The parts, by name.
    config = property(lambda self: self.parts.config)
    layout = property(lambda self: self.parts.layout)
    seeds = property(lambda self: self.parts.layout.seeds)  # the real seeds, as configured
    env = property(lambda self: self.parts.env)
    eval_env = property(lambda self: self.parts.eval_env)
    learner = property(lambda self: self.parts.learner)
    obs_size = property(lambda self: self.parts.obs_size)
    action_size = property(lambda self: self.parts.action_size)

    def seed_array(self) -> jax.Array:
        """The padded seed integers, placed on the devices: `init`'s first argument."""
        return self.layout.place(np.asarray(self.layout.run_seeds, np.uint32), SEEDS)

    def init_args(self, config: Optional[TrainConfig] = None) -> tuple[jax.Array, jax.Array, jax.Array]:
        """`init`'s arguments, placed: the padded seeds, and `config`'s warm-up and schedule horizon
        (default: the program's own config). A program serves any config that differs from its own
        only in these, or in its steps: they are leaves of the state, not constants of the program."""
        config = self.config if config is None else config
        return self.seed_array(), self.steps_array(config.warmup), self.steps_array(config.schedule_horizon)

    def initial_state(self, config: Optional[TrainConfig] = None) -> TrainState:
        """Every seed's initial state on the devices, for `config` (see `init_args`)."""
        return self.init(*self.init_args(config))

    def abstract_state(self) -> TrainState:
        """Shapes, dtypes and shardings of the TrainState as run (padded seeds), without allocating it."""
        if "abstract" not in self._compiled:
            abstract = self._abstract(len(self.layout.run_seeds))
            shardings = jax.tree_util.tree_broadcast(self.layout.shardings(STATE_SPECS), abstract)
            self._compiled["abstract"] = jax.tree_util.tree_map(
                lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), abstract, shardings)
        return self._compiled["abstract"]

    def saved_abstract_state(self) -> TrainState:
        """Shapes and dtypes of the state of the real seeds only: what a checkpoint holds."""
        return self._abstract(len(self.seeds))

    def _abstract(self, num_seeds: int) -> TrainState:
        scalar = jax.ShapeDtypeStruct((), jnp.int32)
        abstract = jax.eval_shape(self.init_fn, jax.ShapeDtypeStruct((num_seeds,), jnp.uint32), scalar, scalar)
        for path, leaf in jax.tree_util.tree_flatten_with_path(abstract.seeds)[0]:
            if leaf.ndim == 0 or leaf.shape[0] != num_seeds:  # it could not be split by seed
                raise ValueError(f"SeedState{jax.tree_util.keystr(path)} has shape {leaf.shape}, "
                                 f"without the leading seed axis ({num_seeds})")
        return abstract

    def compiled(self) -> tuple[Callable, Callable]:
        return compile_once(self)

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

    # --- the runs the host loop serves: one here (a packed program serves several: pack.PackedProgram)
    def gather(self, outputs: Any) -> Any:
        """The program's outputs as host arrays (waiting for them); `member_rows` picks a run's."""
        return sharding_lib.to_host(outputs)

    def member_seeds(self, member: int) -> list[int]:
        return list(self.seeds)

    def member_learner(self, member: int) -> Learner:
        return self.learner

    def member_layout(self, member: int) -> sharding_lib.SeedLayout:
        return self.layout

    def member_abstract_state(self, member: int) -> TrainState:
        return self.saved_abstract_state()

    def member_states(self, state: TrainState) -> list[TrainState]:
        return [self.host_state(state)]

    def member_rows(self, tree: Any, member: int) -> Any:
        return self.host_seeds(tree)

    def per_group(self, state: TrainState, fn: Callable[[Learner, TrainState], Any]) -> Any:
        return fn(self.learner, state)

    def place_members(self, states: list[TrainState]) -> TrainState:
        return self.place_state(states[0])

    def describe(self) -> str:
        return self.layout.describe()

    def check_buffers_fit(self) -> str:
        """Before compiling: the replay buffers of each device's seeds against its free memory
        (MemoryError naming what to lower); the report line."""
        layout = self.layout
        report = buffer_lib.check_fits(layout.seeds_per_device, self.config.buffer_size, self.obs_size,
                                       self.action_size)
        return report if layout.num_devices == 1 else f"per device: {report}"

    def steps_array(self, n: int) -> jax.Array:
        """A chunk length (or a TrainState scalar), placed as `run_chunk` takes it."""
        return jax.device_put(np.int32(n), self.layout.replicated)

    def buffer_bytes(self) -> int:
        """Replay memory of all seeds run (padding included), over all devices."""
        return buffer_lib.memory_bytes(len(self.layout.run_seeds), self.config.buffer_size, self.obs_size,
                                       self.action_size)


def compile_once(program: Any) -> tuple[Callable, Callable]:
    """(run_chunk, evaluate) of `program` (a TrainProgram or a pack.PackedProgram) compiled ahead of
    time for its state, once per program. The executables accept only these exact shapes, so a chunk
    can never silently recompile."""
    if "run_chunk" not in program._compiled:
        abstract = program.abstract_state()
        steps = jax.ShapeDtypeStruct((), jnp.int32, sharding=program.layout.replicated)
        program._compiled["run_chunk"] = program.run_chunk.lower(abstract, steps).compile()
        program._compiled["evaluate"] = program.evaluate.lower(abstract).compile()
    return program._compiled["run_chunk"], program._compiled["evaluate"]


def make_train(parts: Parts | TrainConfig, compiler_options: Optional[dict] = None,
               platform_options: bool = True) -> TrainProgram:
    """The training program of `parts` (a TrainConfig is built first): the pure functions of
    `make_init`, `make_chunk` and `make_evaluate`, and the same jitted over the devices.
    `compiler_options` go to every `jax.jit` (tests lower XLA's optimisation level), over the
    platform's own (`platform_compiler_options`) unless `platform_options` is False."""
    if isinstance(parts, TrainConfig):
        parts = build(parts)
    metric_names = learner_metric_names(parts)
    init_fn, chunk_fn = make_init(parts, metric_names), make_chunk(parts)
    evaluate_fn, with_success = make_evaluate(parts)
    layout = parts.layout
    platform = dict(platform_compiler_options(layout.mesh.devices.ravel()[0].platform)) if platform_options else {}
    jit = {"compiler_options": {**platform, **(compiler_options or {})} or None}
    return TrainProgram(
        parts=parts, metric_names=metric_names, init_fn=init_fn, chunk_fn=chunk_fn, evaluate_fn=evaluate_fn,
        init=layout.compile_fn(init_fn, (SEEDS, REPLICATED, REPLICATED), STATE_SPECS, **jit),
        run_chunk=layout.compile_fn(chunk_fn, (STATE_SPECS, REPLICATED), (STATE_SPECS, SEEDS), donate_argnums=0, **jit),
        evaluate=layout.compile_fn(evaluate_fn, (STATE_SPECS,), SEEDS, **jit),
        with_success=with_success, compiler_options=jit["compiler_options"],
    )


def _init_learner(parts: Parts) -> Callable[[jax.Array], Any]:
    """One seed's initial learner state, from its integer seed alone."""
    learner = parts.learner
    return lambda seed: learner.init(jax.random.fold_in(seed_key(seed), INIT_STREAM), parts.obs_size,
                                     parts.action_size, learner.config)


def _empty_buffer(parts: Parts) -> buffer_lib.ReplayBuffer:
    return buffer_lib.init(parts.config.buffer_size, parts.obs_size, parts.action_size)


def learner_metric_names(parts: Parts) -> tuple[str, ...]:
    """The learner's metrics, as train.csv logs them, from its update traced for shapes only."""
    seed = jnp.zeros((), jnp.uint32)
    abstract_batch = jax.eval_shape(lambda: buffer_lib.sample(_empty_buffer(parts), jax.random.PRNGKey(0), 1))
    _, metric_shapes = jax.eval_shape(parts.learner.update, jax.eval_shape(_init_learner(parts), seed),
                                      abstract_batch, jax.random.PRNGKey(0))
    return tuple(sorted(metric_shapes))


def make_init(parts: Parts, metric_names: tuple[str, ...]) -> Callable[[jax.Array, jax.Array, jax.Array], TrainState]:
    """`init_fn(seed_ints, warmup, schedule_horizon)`: every seed's initial state (module docstring)."""
    config, init_learner = parts.config, _init_learner(parts)

    def init_fn(seed_ints: jax.Array, warmup: jax.Array, schedule_horizon: jax.Array) -> TrainState:
        """Every seed's initial state; seed i's part depends on the integer seed_ints[i] alone. The
        run's warm-up and schedule horizon T are the state's scalars."""
        with numerics(config.matmul_precision):
            num_seeds = seed_ints.shape[0]
            seeds = SeedState(
                # lax.map, not vmap: one seed's init is the same program whatever the seed count, so
                # its weights are bitwise those of a run of that seed alone.
                learner=jax.lax.map(init_learner, seed_ints),
                env=parts.env.reset(jax.vmap(lambda s: jax.random.fold_in(seed_key(s), ENV_STREAM))(seed_ints)),
                buffer=jax.vmap(lambda s: _empty_buffer(parts))(seed_ints),
                schedule=None if parts.schedule is None else jax.tree_util.tree_map(
                    lambda x: jnp.broadcast_to(x, (num_seeds,) + jnp.shape(x)), parts.schedule),
                key=jax.vmap(lambda s: jax.random.fold_in(seed_key(s), RUN_STREAM))(seed_ints),
                seed=seed_ints.astype(jnp.uint32),
                episode_return=jnp.zeros((num_seeds,), jnp.float32),
                failed_step=jnp.full((num_seeds,), -1, jnp.int32),
                failed_reason=jnp.zeros((num_seeds,), jnp.int32),
                chunk=step_lib.zero_stats(num_seeds, metric_names),
            )
            return TrainState(seeds=seeds, step=jnp.zeros((), jnp.int32), warmup=jnp.asarray(warmup, jnp.int32),
                              schedule_horizon=jnp.asarray(schedule_horizon, jnp.int32))

    return init_fn


def make_chunk(parts: Parts) -> Callable[[TrainState, jax.Array], tuple[TrainState, ChunkStats]]:
    """`chunk_fn(state, n)`: n more steps of every seed, a `fori_loop` of `step.train_step`; with
    the state, the sums of the chunk so far (`state.seeds.chunk`, which the host clears after each
    evaluation: `cleared`)."""
    config = parts.config

    def chunk_fn(state: TrainState, num_steps: jax.Array) -> tuple[TrainState, ChunkStats]:
        """`num_steps` (traced: any value, one compiled program) steps of every seed."""
        with numerics(config.matmul_precision):
            first = step_lib.prefetch(state.seeds.buffer, step_lib.step_keys(state.seeds.key), config.batch_size,
                                      config.overlap)
            start = state.step
            body = lambda i, carry: step_lib.train_step(parts, start + i, state.warmup, state.schedule_horizon, carry)
            carry = jax.lax.fori_loop(0, jnp.asarray(num_steps, jnp.int32), body,
                                      StepCarry(seeds=state.seeds, prefetch=first))
            return state.replace(seeds=carry.seeds, step=start + jnp.asarray(num_steps, jnp.int32)), carry.seeds.chunk

    return chunk_fn


def make_evaluate(parts: Parts) -> tuple[Callable[[TrainState], scoring.EpisodeScores], bool]:
    """(`evaluate_fn(state)`: the deterministic task policy's returns and success flags [seeds,
    episodes], whether the task scores success: the goal tasks, the PointMazes)."""
    config = parts.config
    evaluate_seeds = scoring.make_evaluate_episodes(parts.eval_env, parts.learner.act, config.eval_episodes,
                                                    config.horizon)
    with_success = "success" in jax.eval_shape(parts.eval_env.reset, jax.random.PRNGKey(0)).info

    def evaluate_fn(state: TrainState) -> scoring.EpisodeScores:
        """Returns and success flags [seeds, episodes]; episode keys depend only on (seed, step)."""
        with numerics(config.matmul_precision):
            eval_key = lambda s: jax.random.fold_in(jax.random.fold_in(seed_key(s), EVAL_STREAM), state.step)
            return evaluate_seeds(state.seeds.learner, jax.vmap(eval_key)(state.seeds.seed))

    return evaluate_fn, with_success
