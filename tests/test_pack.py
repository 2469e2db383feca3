"""Packed programs: many runs as rows of one compiled program, each run's rows computed as the run alone.

Programs are built on the trainer tests' tiny jnp env (trainer_fakes.PointEnv, and a two-task variant
of it as a task set), with the real wrappers and learners, so they compile in seconds."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import trainer_fakes as fakes
import xla_codegen
from boxd_mjx.training import checkpoint as checkpoint_lib, pack, program as program_lib, trainer
from boxd_mjx.training.config import ConfigError, TrainConfig
from envs.tasksets import TASK_KEY

STEPS = 70  # warm-up 40, then 30 updates: TD3's delayed actor steps included
# Bits are compared across programs, so every program here compiles as train.py's do (xla_codegen).
TRAIN_PY = xla_codegen.as_train_py() or None


class TwoTargets(fakes.PointEnv):
    """A task set of two PointEnv tasks: steer to (0, 0) or to (1, 1); `reset_task` picks the row's."""

    TARGETS = jnp.asarray([[0.0, 0.0], [1.0, 1.0]])
    tasks = ("hopper-stand", "hopper-hop")  # registered names of one domain, so configs settle

    def reset(self, rng):
        return self.reset_task(rng, jnp.zeros((), jnp.int32))

    def reset_task(self, rng, task):
        state = super().reset(rng)
        return state.replace(info={TASK_KEY: jnp.asarray(task, jnp.int32)})

    def step(self, state, action):
        state = super().step(state, action)
        target = self.TARGETS[state.info[TASK_KEY]]
        return state.replace(reward=-jnp.mean((state.obs - target) ** 2))


class OneTarget(TwoTargets):
    """Task `task` of TwoTargets alone, as a plain env (what a run of that task alone steps)."""

    def __init__(self, task):
        self.task = task

    def reset(self, rng):
        state = fakes.PointEnv.reset(self, rng)
        return state

    def step(self, state, action):
        state = fakes.PointEnv.step(self, state, action)
        return state.replace(reward=-jnp.mean((state.obs - self.TARGETS[self.task]) ** 2))


def config(tmp_path, **overrides) -> TrainConfig:
    return fakes.small_config(tmp_path, **{"steps": STEPS, **overrides})


def packed(configs, raw_env=None):
    parts = pack.build_pack(configs, raw_env=fakes.PointEnv() if raw_env is None else raw_env)
    return pack.make_packed_train(parts, compiler_options=TRAIN_PY)


def alone(config, raw_env=None):
    """The run's own program, as train.py builds it (on the same fake env)."""
    raw = fakes.PointEnv() if raw_env is None else raw_env
    env = fakes.envs.wrappers.wrap(raw, episode_length=config.episode_length, batched=True)
    parts = fakes.build.build(config, env=env, eval_env=raw)
    return program_lib.make_train(parts, compiler_options=TRAIN_PY)


def train_packed(program):
    run_chunk, evaluate = program.compiled()
    states = program.initial_state()
    states, stats = run_chunk(states, program.steps_array(STEPS))
    return states, stats, evaluate(states)


_ALONE: dict = {}


def train_alone(run, raw_env=None):
    """The run trained for STEPS in its own program: (host state, stats, scores), once per session."""
    key = (repr(pack.build_lib.settle(run).identity()), type(raw_env).__name__, getattr(raw_env, "task", None))
    if key not in _ALONE:
        program = alone(run, raw_env)
        run_chunk, evaluate = program.compiled()
        state = program.initial_state(program.config)
        state, stats = run_chunk(state, program.steps_array(STEPS))
        _ALONE[key] = (program.host_state(state), jax.device_get(stats), jax.device_get(evaluate(state)))
    return _ALONE[key]


def leaves(tree) -> dict:
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in jax.tree_util.tree_leaves_with_path(tree)}


def assert_bitwise(ours, theirs, what):
    ours, theirs = leaves(ours), leaves(theirs)
    assert sorted(ours) == sorted(theirs), what
    different = [path for path in theirs if not np.array_equal(ours[path], theirs[path])]
    assert not different, f"{what}: {different[:5]}"


def test_plan_packs_runs_that_can_share_a_program(tmp_path):
    base = config(tmp_path, task="hopper-hop")
    runs = [base, base.replace(algo="boxd-td3"), base.replace(task="hopper-stand", lr=1e-3),
            base.replace(task="cheetah-run"), base.replace(steps=STEPS + 10)]
    runs = [pack.build_lib.settle(r) for r in runs]
    # hopper-hop and hopper-stand share a model; cheetah does not; a different step budget is another program
    assert pack.plan(runs) == [[0, 1, 2], [3], [4]]
    with pytest.raises(ConfigError, match="cannot share one program"):
        pack.build_pack([runs[0], runs[3]])


def test_runs_of_one_group_are_bitwise_the_runs_alone(tmp_path):
    """Two TD3 runs in one group, one of them at another learning rate (a grid point): each run's rows
    of the packed program end in exactly its own program's state, stats and evaluation."""
    runs = [config(tmp_path, seeds="0-1"), config(tmp_path, seeds="2-4", lr=1e-3, tau=0.01)]
    program = packed(runs)
    assert len(program.groups) == 1 and program.groups[0].rows.seeds.tolist() == [0, 1, 2, 3, 4]
    states, stats, scores = train_packed(program)
    for member, run in enumerate(program.parts.configs):
        state, run_stats, run_scores = train_alone(run)
        assert_bitwise(program.member_states(states)[member], state, f"run {member}'s state")
        assert_bitwise(program.member_rows(stats, member), run_stats, f"run {member}'s stats")
        assert_bitwise(program.member_rows(scores, member), run_scores, f"run {member}'s evaluation")


def test_a_task_set_packs_each_task_as_its_run_alone(tmp_path):
    """Runs of two tasks of one model in one group: each row plays its own task, bitwise as the run
    of that task alone on its own env."""
    runs = [config(tmp_path, task="hopper-stand", seeds="0-1"), config(tmp_path, task="hopper-hop", seeds="0-1")]
    program = packed(runs, raw_env=TwoTargets())
    np.testing.assert_array_equal(program.groups[0].rows.tasks, [0, 0, 1, 1])
    states, stats, scores = train_packed(program)
    for member, run in enumerate(program.parts.configs):
        state, run_stats, run_scores = train_alone(run, OneTarget(member))
        assert_bitwise(program.member_states(states)[member], state, f"{run.task}'s state")
        assert_bitwise(program.member_rows(stats, member), run_stats, f"{run.task}'s stats")
    # the same seeds, two tasks: the rewards differed, so did the runs
    assert not np.array_equal(program.member_states(states)[0].seeds.episode_return,
                              program.member_states(states)[1].seeds.episode_return)


def test_groups_of_two_algorithms_share_the_step_and_agree_with_their_runs_to_rounding(tmp_path):
    """TD3 and BOXD-TD3 as two groups of one loop body, their envs stepped as one batch. On XLA:CPU
    the loop body's other group changes where multiply-adds are contracted into FMAs (the TD3 critic's
    Adam moments, for one), so a run agrees with its program alone to float rounding, not bitwise:
    the env steps and counts exactly, the parameters to 1e-4."""
    runs = [config(tmp_path, seeds="0-1"), config(tmp_path, algo="boxd-td3", seeds="0-1")]
    program = packed(runs)
    assert len(program.groups) == 2
    states, stats, scores = train_packed(program)
    for member, run in enumerate(program.parts.configs):
        state, run_stats, _ = train_alone(run)
        ours = program.member_states(states)[member]
        np.testing.assert_array_equal(program.member_rows(stats, member).updates, run_stats.updates)
        np.testing.assert_array_equal(ours.seeds.buffer.position, state.seeds.buffer.position)
        for path, value in leaves(state.seeds.learner).items():
            np.testing.assert_allclose(leaves(ours.seeds.learner)[path], value, rtol=1e-4, atol=1e-6, err_msg=path)


def test_a_runs_state_round_trips_through_its_own_format(tmp_path):
    """A run's rows cut out of the packed state are its own TrainState (a task set's index left
    out); placing every run's state back gives the packed state."""
    runs = [config(tmp_path, task="hopper-stand", seeds="0-1"), config(tmp_path, task="hopper-hop", seeds="3")]
    program = packed(runs, raw_env=TwoTargets())
    states = program.initial_state()
    mine = [program.member_states(states)[m] for m in range(2)]
    assert TASK_KEY not in mine[0].seeds.env.info
    assert_bitwise(jax.device_get(program.place_members(mine)), jax.device_get(states), "the packed state")


# --- whole packed runs: run directories, resume ------------------------------------------------------


def _pack_run(tmp_path, names, stop_at_step=None, resume=False, **overrides):
    configs = [config(tmp_path, name=name, seeds=seeds, checkpoint_every=40, **overrides, **extra)
               for name, seeds, extra in names]
    if resume:
        configs = [c.replace(resume=str(tmp_path / c.name)) for c in configs]
    return trainer.run_pack(configs, stop_at_step=stop_at_step, log=lambda _: None, compiler_options=TRAIN_PY,
                            raw_env=fakes.PointEnv())


RUNS = [("a", "0-1", {}), ("b", "2-3", {"lr": 1e-3})]


def test_each_packed_run_writes_its_own_run_directory_as_its_run_alone(tmp_path):
    results = _pack_run(tmp_path, RUNS, steps=80)
    for (name, seeds, extra), result in zip(RUNS, results):
        run_dir = tmp_path / name
        assert {"config.json", "eval.csv", "train.csv", "summary.json", "policy", "checkpoints"} <= set(os.listdir(run_dir))
        assert result.summary["status"] == "finished" and result.summary["step"] == 80
        alone_config = config(tmp_path / "alone", name=name, seeds=seeds, steps=80, checkpoint_every=40, **extra)
        trainer.run(alone_config, log=lambda _: None, build=lambda c: alone(c))
        assert (run_dir / "eval.csv").read_text() == (tmp_path / "alone" / name / "eval.csv").read_text()
        # The checkpoint is the run's own: the run's own program restores it, bitwise its state alone.
        settled = pack.build_lib.settle(alone_config)
        abstract = alone(settled).saved_abstract_state()
        mine = checkpoint_lib.Checkpointer(str(run_dir), settled.identity(), create=False).restore(abstract)[0]
        theirs = checkpoint_lib.Checkpointer(str(tmp_path / "alone" / name), settled.identity(),
                                             create=False).restore(abstract)[0]
        assert_bitwise(mine, theirs, f"{name}'s checkpoint")


def test_a_stopped_pack_resumes_bitwise(tmp_path):
    whole = _pack_run(tmp_path / "whole", RUNS, steps=80)
    _pack_run(tmp_path / "stopped", RUNS, steps=80, stop_at_step=40)
    resumed = _pack_run(tmp_path / "stopped", RUNS, steps=80, resume=True)
    for (name, _, _), a, b in zip(RUNS, whole, resumed):
        assert b.summary["status"] == "finished"
        assert (tmp_path / "whole" / name / "eval.csv").read_text() == (tmp_path / "stopped" / name / "eval.csv").read_text()
