"""Many runs in one compiled program, as rows beside the seed axis.

    plan(configs)              -> which runs share a program: lists of indices into `configs`
    build_pack(configs)        -> PackParts: the shared env, the groups, each run's rows
    make_packed_train(parts)   -> PackedProgram: init, chunk and evaluation of every group at once

Runs share a *group* when their learners have one structure: the same algorithm, batch size, buffer
and static learner settings (network sizes, critic counts, BOXD's n and k), so that they differ at
most in hyperparameter leaves (learning rates, noise scales, dropout, ...), their annealing schedule,
their seeds and their task. A group's rows are its runs' seeds one after another, and each row
carries its own hyperparameters, schedule and task. Groups share a *program* when they agree on
everything else: one physics model (one task, or tasks of one domain as an `envs.tasksets.TaskSet`),
the steps, the warm-up, the evaluation, the physics and the numerics. Each step then steps every
group's envs as one batch, so host physics is one call, and updates each group with its own learner.

A run's rows are bitwise what the run alone computes: seed s's streams come from PRNGKey(s), a row's
learner is initialised from its own seed and settings (`lax.map`), a task set steps a row as its
task alone, and every update is vmapped row by row (tests/test_pack.py).

The state of a packed program is a tuple of `TrainState`s, one a group, sharing the step counter's
value; the rows of one run, cut out of its group's state (`PackedProgram.run_state`), are that
run's own `TrainState`, the very state a `train.py` run of it checkpoints.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import envs
from boxd_mjx.agents import registry
from boxd_mjx.agents import schedule as schedule_lib
from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.training import build as build_lib
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training import scoring
from boxd_mjx.training import sharding as sharding_lib
from boxd_mjx.training import step as step_lib
from boxd_mjx.training.build import Parts
from boxd_mjx.training.config import ConfigError, TrainConfig
from boxd_mjx.training.program import compile_once, numerics, platform_compiler_options
from boxd_mjx.training.sharding import REPLICATED, SEEDS
from boxd_mjx.training.state import (ENV_STREAM, EVAL_STREAM, INIT_STREAM, RUN_STREAM, STATE_SPECS,
                                     SeedState, StepCarry, TrainState, seed_key)
from envs import wrappers as env_wrappers
from envs.tasksets import TASK_KEY

# Fields that are a run's own: its rows (seeds, task), where it writes, and how it was started.
RUN_FIELDS = frozenset({"seeds", "task", "name", "out", "resume"})
# Fields a group's learner is made of: equal structure is checked on the learners themselves.
GROUP_FIELDS = frozenset({"algo", "batch_size", "buffer_size", "boxd_fuse", "preset", "schedule",
                          *(setting for algo in ALL_LEARNERS for setting in registry.default_settings(algo)
                            if setting in build_lib.FIELDS)})


def program_key(config: TrainConfig) -> tuple:
    """What runs of one program must share: every field but a run's and a group's own, and the
    physics model (the task's domain)."""
    shared = {k: v for k, v in config.identity().items() if k not in RUN_FIELDS | GROUP_FIELDS}
    shared["devices"] = config.devices  # the mesh, which identity() leaves to the machine
    return (envs.domain_of(config.task), tuple(sorted((k, repr(v)) for k, v in shared.items())))


def group_key(config: TrainConfig, learner: Any) -> tuple:
    """What runs of one group must share: the algorithm, the batch, the buffer and the learner's
    structure (its config's tree: static fields, sizes and reductions, not the hyperparameter leaves)."""
    return (config.algo, config.batch_size, config.buffer_size, jax.tree.structure(learner.config))


def plan(configs: Sequence[TrainConfig]) -> list[list[int]]:
    """The runs (settled configs) grouped into programs, in order of first appearance; a program
    whose runs' tasks cannot share one physics model is split by task."""
    programs: dict[tuple, list[int]] = {}
    for index, config in enumerate(configs):
        programs.setdefault(program_key(config), []).append(index)
    packs = []
    for members in programs.values():
        tasks = list(dict.fromkeys(configs[i].task for i in members))
        try:
            if len(tasks) > 1:
                envs.make_task_set(tasks)  # the model check, on MJX physics (cheap to build)
            packs.append(members)
        except ValueError:
            packs.extend([i for i in members if configs[i].task == task] for task in tasks)
    return packs


@struct.dataclass
class Rows:
    """Per-row inputs of a group's init, real rows only (host arrays, leading row axis)."""

    seeds: np.ndarray  # [R] uint32
    learner_configs: Any  # the learners' configs, every leaf stacked [R, ...]
    schedules: Any  # stacked schedules [R], or None for single-policy learners
    tasks: np.ndarray  # [R] int32, indices into PackParts.tasks


@dataclasses.dataclass(frozen=True)
class Group:
    """Runs of one learner structure: `parts` (from its first run, over the pack's env) gives the learner
    and the group's settings; `members` index `PackParts.configs`; `member_rows[i]` are member i's rows."""

    parts: Parts
    members: tuple[int, ...]
    member_rows: tuple[slice, ...]
    rows: Rows
    layout: sharding_lib.SeedLayout  # the rows over the devices, padded by copies of the last row


@dataclasses.dataclass(frozen=True)
class PackParts:
    """Every part of one packed program."""

    configs: tuple[TrainConfig, ...]  # settled, one a run
    tasks: tuple[str, ...]  # the tasks of the program's physics model, in index order
    env: Any  # batched over every row of every group, time limit, fresh auto-reset
    eval_env: Any  # one plain env (a task set if several tasks), for evaluation
    groups: tuple[Group, ...]
    obs_size: int
    action_size: int

    def locate(self, member: int) -> tuple[int, slice]:
        """(group index, rows in that group) of run `member`."""
        for index, group in enumerate(self.groups):
            if member in group.members:
                return index, group.member_rows[group.members.index(member)]
        raise IndexError(member)


def _stack(trees: Sequence[Any]) -> Any:
    return jax.tree.map(lambda *leaves: np.stack([np.asarray(x) for x in leaves]), *trees)


def build_pack(configs: Sequence[TrainConfig], *, raw_env: Any = None, platform: Optional[str] = None) -> PackParts:
    """The parts of one program for `configs` (their runs must share a program: see `plan`).
    `raw_env`, the unwrapped env of the runs' tasks (a task set for several), defaults to the one
    the configs name (tests inject their own)."""
    configs = tuple(build_lib.settle(c, platform) for c in configs)
    if len({program_key(c) for c in configs}) != 1:
        raise ConfigError("these runs cannot share one program: " + ", ".join(f"{c.task} / {c.algo}" for c in configs))
    first = configs[0]
    tasks = tuple(dict.fromkeys(c.task for c in configs))
    raw = raw_env
    if raw is None and len(tasks) == 1:
        raw = envs.make(first.task, solver=first.solver, backend=first.backend)
    elif raw is None:
        raw = envs.make_task_set(tasks, solver=first.solver, backend=first.backend)
    env = env_wrappers.wrap(raw, episode_length=first.time_limit, batched=True)

    learners = [build_lib.make_learner(c) for c in configs]
    by_group: dict[tuple, list[int]] = {}
    for index, (config, learner) in enumerate(zip(configs, learners)):
        by_group.setdefault(group_key(config, learner), []).append(index)
    groups = []
    for members in by_group.values():
        parts = build_lib.build(configs[members[0]], env=env, eval_env=raw, learner=learners[members[0]],
                                platform=platform)
        seeds, tasks_of_rows, member_rows, row_configs, row_schedules = [], [], [], [], []
        for index in members:
            config, start = configs[index], len(seeds)
            seeds += config.seed_list
            member_rows.append(slice(start, len(seeds)))
            tasks_of_rows += [tasks.index(config.task)] * len(config.seed_list)
            row_configs += [learners[index].config] * len(config.seed_list)
            if parts.schedule is not None:
                row_schedules += [schedule_lib.parse_schedule(config.schedule)] * len(config.seed_list)
        rows = Rows(seeds=np.asarray(seeds, np.uint32), learner_configs=_stack(row_configs),
                    schedules=_stack(row_schedules) if row_schedules else None,
                    tasks=np.asarray(tasks_of_rows, np.int32))
        groups.append(Group(parts=parts, members=tuple(members), member_rows=tuple(member_rows), rows=rows,
                            layout=sharding_lib.make_layout(seeds, first.devices)))
    return PackParts(configs=configs, tasks=tasks, env=env, eval_env=raw, groups=tuple(groups),
                     obs_size=int(env.observation_size), action_size=int(env.action_size))


# ---------------------------------------------------------------------------------------------
# The program
# ---------------------------------------------------------------------------------------------


def concat_rows(trees: Sequence[Any]) -> Any:
    """Pytrees of one structure joined along their leading (row) axis; one tree as it is."""
    return trees[0] if len(trees) == 1 else jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)


def split_rows(tree: Any, sizes: Sequence[int]) -> list[Any]:
    """`concat_rows`' inverse: consecutive blocks of `sizes` rows."""
    if len(sizes) == 1:
        return [tree]
    bounds = np.cumsum([0, *sizes])
    return [jax.tree.map(lambda x: x[a:b], tree) for a, b in zip(bounds[:-1], bounds[1:])]


def packed_step(groups: Sequence[Parts], env: Any, step: jax.Array, warmup: jax.Array, schedule_horizon: jax.Array,
                carries: Sequence[StepCarry]) -> tuple[StepCarry, ...]:
    """Step `step` of every row of every group: each group acts, all envs step as one batch, each
    group stores and updates (`boxd_mjx.step`'s phases; with one group, `step.train_step` itself)."""
    carries, actings = zip(*[step_lib.begin(g, step, warmup, schedule_horizon, c) for g, c in zip(groups, carries)])
    env_in = concat_rows([c.seeds.env for c in carries])
    action = concat_rows([a.action for a in actings])
    if groups[0].config.overlap:  # every group's update runs during the one physics step
        updates = [step_lib.overlapped_update(g, a) for g, a in zip(groups, actings)]
        env_out, overlapped = step_lib.env_step(
            env, env_in, action, alongside=lambda *inputs: [u(*i) for u, i in zip(updates, inputs)],
            inputs=tuple((c.seeds.learner, c.prefetch.rows) for c in carries))
    else:
        (env_out, _), overlapped = step_lib.env_step(env, env_in, action), [None] * len(groups)
    env_states = split_rows(env_out, [a.action.shape[0] for a in actings])
    return tuple(step_lib.finish(g, step, c, a, e, o)
                 for g, c, a, e, o in zip(groups, carries, actings, env_states, overlapped))


@dataclasses.dataclass(frozen=True)
class PackedProgram:
    """The pure and jitted functions of a packed program (see `program.TrainProgram`, its
    one-run counterpart). States are tuples of `TrainState`s, one a group, padding rows included."""

    parts: PackParts
    metric_names: tuple[tuple[str, ...], ...]  # per group
    init_fn: Callable
    chunk_fn: Callable
    evaluate_fn: Callable
    init: Callable
    run_chunk: Callable
    evaluate: Callable
    compiler_options: Optional[dict] = None
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    @property
    def groups(self) -> tuple[Group, ...]:
        return self.parts.groups

    # The parts, by name, as a TrainProgram has them.
    layout = property(lambda self: self.parts.groups[0].layout)  # the mesh every group shares
    env = property(lambda self: self.parts.env)
    obs_size = property(lambda self: self.parts.obs_size)
    action_size = property(lambda self: self.parts.action_size)

    @property
    def with_success(self) -> bool:
        return "success" in jax.eval_shape(self.parts.eval_env.reset, jax.random.PRNGKey(0)).info

    def init_inputs(self) -> tuple:
        """`init`'s arguments: every group's padded rows, placed on the devices."""
        return tuple(g.layout.place(g.layout.pad(g.rows), SEEDS) for g in self.groups)

    def initial_state(self, config: Optional[TrainConfig] = None) -> tuple[TrainState, ...]:
        """Every row's initial state on the devices (the warm-up and horizon are every run's own)."""
        return self.init(self.init_inputs())

    def abstract_state(self) -> tuple[TrainState, ...]:
        if "abstract" not in self._compiled:
            abstract = jax.eval_shape(self.init_fn, self.init_inputs())
            self._compiled["abstract"] = tuple(
                jax.tree_util.tree_map(lambda x, s: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), state,
                                       jax.tree_util.tree_broadcast(g.layout.shardings(STATE_SPECS), state))
                for g, state in zip(self.groups, abstract))
        return self._compiled["abstract"]

    def compiled(self) -> tuple[Callable, Callable]:
        return compile_once(self)

    def steps_array(self, n: int) -> jax.Array:
        return jax.device_put(np.int32(n), self.layout.replicated)

    # --- the runs the host loop serves, each its own rows of one group ------------------------------
    def gather(self, outputs: Any) -> Any:
        """The program's outputs as host arrays (waiting for them); `member_rows` picks a run's."""
        return sharding_lib.to_host(outputs)

    def member_rows(self, per_group: Sequence[Any], member: int) -> Any:
        """Run `member`'s rows of per-group, per-row outputs (stats, scores), as host arrays."""
        group, rows = self.parts.locate(member)
        return jax.tree.map(lambda x: np.asarray(x)[rows], sharding_lib.to_host(per_group[group]))

    def member_seeds(self, member: int) -> list[int]:
        return list(self.parts.configs[member].seed_list)

    def member_learner(self, member: int) -> Any:
        return self.groups[self.parts.locate(member)[0]].parts.learner

    def member_layout(self, member: int) -> sharding_lib.SeedLayout:
        return self.groups[self.parts.locate(member)[0]].layout

    def member_abstract_state(self, member: int) -> TrainState:
        """Shapes and dtypes of run `member`'s own TrainState: what its checkpoint holds."""
        group, rows = self.parts.locate(member)
        count = rows.stop - rows.start
        state = jax.eval_shape(self.init_fn, tuple(g.rows for g in self.groups))[group]
        seeds = jax.tree.map(lambda x: jax.ShapeDtypeStruct((count,) + x.shape[1:], x.dtype), state.seeds)
        return _without_task(state.replace(seeds=seeds))

    def member_states(self, states: Sequence[TrainState]) -> list[TrainState]:
        """Every run's own TrainState, as host arrays: what a run of it alone carries and
        checkpoints (a task set's task index, which that run has no use for, left out)."""
        hosts = [sharding_lib.to_host(state) for state in states]
        out = []
        for member in range(len(self.parts.configs)):
            group, rows = self.parts.locate(member)
            host = hosts[group]
            out.append(_without_task(host.replace(seeds=jax.tree.map(lambda x: x[rows], host.seeds))))
        return out

    def per_group(self, states: Sequence[TrainState], fn: Callable[[Any, TrainState], Any]) -> tuple:
        """`fn(learner, state)` of every group's state: per-group, per-row outputs for `member_rows`."""
        return tuple(fn(g.parts.learner, s) for g, s in zip(self.groups, states))

    def place_members(self, runs: Sequence[TrainState]) -> tuple[TrainState, ...]:
        """Every group's state on the devices from its runs' own states (host arrays, in member order)."""
        placed = []
        for group in self.groups:
            states = [runs[m] for m in group.members]
            seeds = jax.tree.map(lambda *xs: np.concatenate(xs), *[s.seeds for s in states])
            if len(self.parts.tasks) > 1:  # the rows' tasks, as init gave them
                seeds = seeds.replace(env=seeds.env.replace(info={**seeds.env.info, TASK_KEY: group.rows.tasks}))
            host = states[0].replace(seeds=group.layout.pad(seeds))
            placed.append(group.layout.place(host, STATE_SPECS))
        return tuple(placed)

    def describe(self) -> str:
        groups = ", ".join(f"{g.parts.config.algo} ({len(g.rows.seeds)} rows)" for g in self.groups)
        devices = self.layout.mesh.devices.ravel()
        return (f"{len(self.parts.configs)} runs in {len(self.groups)} group{'s' if len(self.groups) != 1 else ''} "
                f"of one program: {groups}; on {len(devices)} {devices[0].platform} device"
                f"{'s' if len(devices) != 1 else ''}")

    def check_buffers_fit(self) -> str:
        """Before compiling: every group's replay buffers on one device against its free memory (the
        largest buffer size stands for all where they differ); the report line."""
        rows = sum(g.layout.seeds_per_device for g in self.groups)
        capacity = max(g.parts.config.buffer_size for g in self.groups)
        report = buffer_lib.check_fits(rows, capacity, self.obs_size, self.action_size)
        return report if self.layout.num_devices == 1 else f"per device: {report}"


def _without_task(state: TrainState) -> TrainState:
    info = {k: v for k, v in state.seeds.env.info.items() if k != TASK_KEY}
    return state.replace(seeds=state.seeds.replace(env=state.seeds.env.replace(info=info)))


def _metric_names(parts: PackParts, group: Group) -> tuple[str, ...]:
    """A group's learner metrics, as train.csv logs them, from its update traced for shapes only."""
    learner = group.parts.learner
    state = jax.eval_shape(lambda: learner.init(jax.random.PRNGKey(0), parts.obs_size, parts.action_size,
                                                jax.tree.map(lambda x: x[0], group.rows.learner_configs)))
    batch = jax.eval_shape(lambda: buffer_lib.sample(
        buffer_lib.init(group.parts.config.buffer_size, parts.obs_size, parts.action_size), jax.random.PRNGKey(0), 1))
    return tuple(sorted(jax.eval_shape(learner.update, state, batch, jax.random.PRNGKey(0))[1]))


def _make_init_group(parts: PackParts) -> Callable[[Group, Rows, tuple[str, ...]], TrainState]:
    """`init_group(group, rows, metric_names)`: a group's initial state, row i's part from its seed
    and learner config alone (as `program.make_init`; each row plays its own task in a task set)."""
    config, task_set = parts.configs[0], len(parts.tasks) > 1

    def init_group(group: Group, rows: Rows, names: tuple[str, ...]) -> TrainState:
        gparts, learner = group.parts, group.parts.learner
        num_rows = rows.seeds.shape[0]

        def init_learner(args):
            seed, learner_config = args
            return learner.init(jax.random.fold_in(seed_key(seed), INIT_STREAM), parts.obs_size, parts.action_size,
                                learner_config)

        env_keys = jax.vmap(lambda s: jax.random.fold_in(seed_key(s), ENV_STREAM))(rows.seeds)
        seeds = SeedState(
            learner=jax.lax.map(init_learner, (rows.seeds, rows.learner_configs)),
            env=parts.env.reset_task(env_keys, rows.tasks) if task_set else parts.env.reset(env_keys),
            buffer=jax.vmap(lambda _: buffer_lib.init(gparts.config.buffer_size, parts.obs_size, parts.action_size))(
                rows.seeds),
            schedule=rows.schedules,
            key=jax.vmap(lambda s: jax.random.fold_in(seed_key(s), RUN_STREAM))(rows.seeds),
            seed=rows.seeds.astype(jnp.uint32),
            episode_return=jnp.zeros((num_rows,), jnp.float32),
            failed_step=jnp.full((num_rows,), -1, jnp.int32),
            failed_reason=jnp.zeros((num_rows,), jnp.int32),
            chunk=step_lib.zero_stats(num_rows, names),
        )
        return TrainState(seeds=seeds, step=jnp.zeros((), jnp.int32), warmup=jnp.asarray(config.warmup, jnp.int32),
                          schedule_horizon=jnp.asarray(config.schedule_horizon, jnp.int32))

    return init_group


def _make_packed_chunk(parts: PackParts) -> Callable:
    """`chunk_fn(states, n)`: n more steps of every row of every group, a `fori_loop` of `packed_step`."""
    groups, config = parts.groups, parts.configs[0]

    def chunk_fn(states: tuple[TrainState, ...], num_steps: jax.Array):
        with numerics(config.matmul_precision):
            first_state, steps = states[0], jnp.asarray(num_steps, jnp.int32)
            carries = tuple(StepCarry(seeds=state.seeds, prefetch=step_lib.prefetch(
                state.seeds.buffer, step_lib.step_keys(state.seeds.key), group.parts.config.batch_size, config.overlap))
                for group, state in zip(groups, states))
            start = first_state.step
            body = lambda i, c: packed_step([g.parts for g in groups], parts.env, start + i, first_state.warmup,
                                            first_state.schedule_horizon, c)
            carries = jax.lax.fori_loop(0, steps, body, carries)
            return (tuple(s.replace(seeds=c.seeds, step=start + steps) for s, c in zip(states, carries)),
                    tuple(c.seeds.chunk for c in carries))

    return chunk_fn


def _make_packed_evaluate(parts: PackParts) -> Callable:
    """`evaluate_fn(states)`: every group's task policies, each row on its own task."""
    config, task_set = parts.configs[0], len(parts.tasks) > 1
    evaluators = [scoring.make_evaluate_episodes(parts.eval_env, g.parts.learner.act, config.eval_episodes,
                                                    config.horizon) for g in parts.groups]

    def evaluate_fn(states: tuple[TrainState, ...]):
        with numerics(config.matmul_precision):
            scores = []
            for evaluate_seeds, state in zip(evaluators, states):
                eval_key = lambda s: jax.random.fold_in(jax.random.fold_in(seed_key(s), EVAL_STREAM), state.step)
                args = (state.seeds.learner, jax.vmap(eval_key)(state.seeds.seed))
                scores.append(evaluate_seeds(*args, state.seeds.env.info[TASK_KEY]) if task_set
                              else evaluate_seeds(*args))
            return tuple(scores)

    return evaluate_fn


def make_packed_train(parts: PackParts, compiler_options: Optional[dict] = None,
                      platform_options: bool = True) -> PackedProgram:
    """The program of `parts`: `_make_init_group`, `_make_packed_chunk` and `_make_packed_evaluate`,
    jitted over the devices; `compiler_options` as for `program.make_train`."""
    groups, config = parts.groups, parts.configs[0]
    metric_names = tuple(_metric_names(parts, g) for g in groups)
    init_group = _make_init_group(parts)

    def init_fn(rows: tuple[Rows, ...]) -> tuple[TrainState, ...]:
        with numerics(config.matmul_precision):
            return tuple(init_group(g, r, n) for g, r, n in zip(groups, rows, metric_names))

    chunk_fn, evaluate_fn = _make_packed_chunk(parts), _make_packed_evaluate(parts)
    layout = groups[0].layout
    platform = dict(platform_compiler_options(layout.mesh.devices.ravel()[0].platform)) if platform_options else {}
    jit = {"compiler_options": {**platform, **(compiler_options or {})} or None}
    state_specs = tuple(STATE_SPECS for _ in groups)
    return PackedProgram(
        parts=parts, metric_names=metric_names, init_fn=init_fn, chunk_fn=chunk_fn, evaluate_fn=evaluate_fn,
        init=layout.compile_fn(init_fn, (tuple(SEEDS for _ in groups),), state_specs, **jit),
        run_chunk=layout.compile_fn(chunk_fn, (state_specs, REPLICATED), (state_specs, tuple(SEEDS for _ in groups)),
                                    donate_argnums=0, **jit),
        evaluate=layout.compile_fn(evaluate_fn, (state_specs,), tuple(SEEDS for _ in groups), **jit),
        compiler_options=jit["compiler_options"],
    )
