"""The training program's mechanics on a tiny jnp env with the real wrappers and learners:
warm-up gating, compile-once chunks, determinism, exact resume, seed independence, the non-finite
policy, the learner's observe hook, the stored transitions and the precision setting."""
import csv
import json
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

import trainer_fakes as fakes
import xla_codegen
from boxd_mjx.training import build, checkpoint, pacing, program as program_lib, resume, state as state_lib, tensorboard, trainer
from boxd_mjx.training import config as config_lib
from boxd_mjx.training.config import ConfigError


def tree_equal(a, b) -> bool:
    leaves_a, tree_a = jax.tree_util.tree_flatten(a)
    leaves_b, tree_b = jax.tree_util.tree_flatten(b)
    return tree_a == tree_b and all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(leaves_a, leaves_b))


def seed_slice(tree, i):
    return jax.tree_util.tree_map(lambda x: x[i], tree)


def params_of(state):
    return jax.device_get(state.seeds.learner)


# --- the program -------------------------------------------------------------------------------


def test_warmup_is_gated_by_select_and_no_update_counts_before_it(tmp_path):
    """The policy's action and the update run at every step and a select keeps what applies: during
    warm-up the learner does not change and no update is counted; the only branches left in the step
    are the auto-reset's and, on the CPU, TD3's policy delay."""
    config = fakes.small_config(tmp_path)
    program = fakes.shared_program(config)
    state = program.initial_state()
    assert str(jax.make_jaxpr(program.chunk_fn)(state, jnp.int32(5))).count("cond[") == 1 + program.parts.branch_delays

    initial = params_of(state)
    run_chunk, _ = program.compiled()
    state, stats = run_chunk(state, jnp.int32(config.warmup))  # exactly the warm-up
    assert tree_equal(params_of(state), initial), "an update was kept during warm-up"
    assert np.all(np.asarray(stats.updates) == 0) and np.all(np.asarray(stats.policy_steps) == 0)
    assert all(np.all(np.asarray(total) == 0) for total in stats.metric_sums.values())
    state, stats = run_chunk(state, jnp.int32(7))
    np.testing.assert_array_equal(stats.updates, [7, 7, 7])
    assert int(state.step) == config.warmup + 7
    assert not tree_equal(params_of(state), initial)


@pytest.mark.parametrize("algo", ["td3", "boxd-td3"])
def test_policy_delay_branched_trains_as_selected(tmp_path, algo):
    """The update index in the batch (the CPU's program) makes TD3's delayed actor step a real branch;
    the run is the select's (a GPU's program), to float rounding, across the end of warm-up, with the
    same actor steps counted, and off-steps change no actor."""
    import dataclasses

    config = fakes.small_config(tmp_path, algo=algo)
    runs = {}
    for branch in (False, True):
        parts = dataclasses.replace(fakes.make_parts(config), branch_delays=branch)
        program = program_lib.make_train(parts, compiler_options=xla_codegen.jit_options(False))
        state = fakes.fresh_state(program, config)
        conds = str(jax.make_jaxpr(program.chunk_fn)(state, jnp.int32(3))).count("cond[")
        run_chunk, _ = program.compiled()
        state, first = run_chunk(state, jnp.int32(config.warmup + 4))  # update indices 0-3: actor at 1, 3
        before_off_step = params_of(state)
        state, second = run_chunk(state, jnp.int32(1))  # update index 4: no actor step
        runs[branch] = (conds, first, before_off_step, second, params_of(state))
    (conds_select, *select), (conds_branch, *branch) = runs[False], runs[True]
    updated = [name for name in select[0].metric_sums if name.endswith("actor/updated")]
    assert updated and len(updated) == (1 if algo == "td3" else 2)
    assert conds_branch == conds_select + len(updated)  # a branch for each TD3 learner
    for stats, actor_steps in ((0, 2), (2, 2)):  # the chunk statistics add up until the trainer reads them
        for name, total in select[stats].metric_sums.items():
            np.testing.assert_allclose(np.asarray(branch[stats].metric_sums[name]), np.asarray(total), rtol=1e-5, atol=1e-6)
        assert all(np.all(np.asarray(branch[stats].metric_sums[name]) == actor_steps) for name in updated)
    for a, b in zip(jax.tree_util.tree_leaves(select[3]), jax.tree_util.tree_leaves(branch[3])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    actors = lambda learner: [learner.actor] if algo == "td3" else [learner.task.actor, learner.explore.actor]
    assert all(tree_equal(a, b) for a, b in zip(actors(branch[1]), actors(branch[3])))


@pytest.mark.xdist_group("boxd_dropout0")  # the BOXD dropout-0 programs: one worker compiles them
def test_fused_boxd_trains_as_unfused_with_dropout_zero(tmp_path):
    """--boxd-fuse through the trainer: with dropout 0 (so the target masks cannot differ) the same run
    as the two separate updates, to float rounding, across the end of warm-up."""
    results = {}
    for fuse in (False, True):
        config = fakes.small_config(tmp_path, algo="boxd-td3", dropout=0.0, boxd_fuse="on" if fuse else "off")
        program = fakes.shared_program(config)
        state = fakes.fresh_state(program, config)
        run_chunk, _ = program.compiled()
        state, stats = run_chunk(state, jnp.int32(config.warmup + 6))
        learner = state.seeds.learner  # leaves [seeds, ...]; fused: [seeds, 2, ...]
        both = jax.vmap(lambda s: (s.task, s.explore))(learner)  # the properties read one seed's pair
        rest = state.replace(seeds=state.seeds.replace(learner=None))
        results[fuse] = jax.device_get((rest, stats, both))
    np.testing.assert_array_equal(results[True][1].updates, [6, 6, 6])
    for x, y in zip(jax.tree_util.tree_leaves(results[False]), jax.tree_util.tree_leaves(results[True])):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def test_explore_target_reduction_is_the_explore_learners_only(tmp_path):
    """--explore-target-reduction sets the explore learner's target reduction of the program the trainer
    builds; the task learner keeps TD3's min. (Its effect inside the compiled run: the slow test below.)"""
    from boxd_mjx.agents import boxd, networks

    for reduction, target in (("max", boxd.target_max_of_means), ("mean", boxd.target_mean_of_means)):
        config = fakes.small_config(tmp_path, algo="boxd-td3", explore_target_reduction=reduction)
        learner = fakes.make_parts(config).learner
        assert learner.config.explore.target_reduction is target
        assert learner.config.task.target_reduction is networks.target_min


# Another reduction is another compiled program; the fast BOXD runs here all go through the same hook (max).
@pytest.mark.slow
def test_explore_target_reduction_reaches_the_explore_critics_only(tmp_path):
    """--explore-target-reduction mean (the ablation of the max) changes the explore critics' first
    update and leaves the task learner's equal (same seeds, same batch: only the explore target differs)."""
    learners = {}
    for reduction in ("max", "mean"):  # dropout 0: "max" is the unfused program of the test above
        config = fakes.small_config(tmp_path, algo="boxd-td3", dropout=0.0, explore_target_reduction=reduction)
        program = fakes.shared_program(config)
        run_chunk, _ = program.compiled()
        state, _ = run_chunk(fakes.fresh_state(program, config), jnp.int32(config.warmup + 1))
        learners[reduction] = jax.device_get(state.seeds.learner)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert same(learners["max"].task.critic, learners["mean"].task.critic)
    assert not same(learners["max"].explore.critic, learners["mean"].explore.critic)


def test_one_compiled_program_for_every_chunk_length(tmp_path):
    config = fakes.small_config(tmp_path)
    program = fakes.shared_program(config)
    state = program.initial_state()
    for n in (40, 40, 13, 1):
        state, _ = program.run_chunk(state, jnp.int32(n))
    assert program.run_chunk._cache_size() == 1  # the jitted function traced and compiled once
    run_chunk, _ = program.compiled()  # and the ahead-of-time executable takes any length
    state, _ = run_chunk(state, jnp.int32(3))
    assert int(state.step) == 97
    assert pacing.chunk_plan(0, 120, 40) == [40, 40, 40]
    assert pacing.chunk_plan(0, 100, 40) == [40, 40, 20]
    assert pacing.chunk_plan(80, 100, 40) == [20]
    assert pacing.chunk_plan(35, 100, 40) == [5, 40, 20]


def test_state_is_donated(tmp_path):
    program = fakes.shared_program(fakes.small_config(tmp_path))
    state = program.initial_state()
    buffer_obs = state.seeds.buffer.obs
    state, _ = program.compiled()[0](state, jnp.int32(3))
    assert buffer_obs.is_deleted(), "the buffer was copied instead of donated"


def test_matmul_precision_is_baked_into_the_program(tmp_path):
    for precision, expected in (("highest", "HIGHEST"), ("default", "DEFAULT")):
        program = fakes.make_program(fakes.small_config(tmp_path, matmul_precision=precision))
        hlo = program.run_chunk.lower(program.abstract_state(), jnp.int32(1)).as_text()
        precisions = {p.split("]")[0] for p in hlo.split("precision = [")[1:]}
        assert precisions == {f"{expected}, {expected}"}, precisions


def test_transitions_stored_with_true_next_obs_and_truncation(tmp_path):
    config = fakes.small_config(tmp_path)  # episodes of 25 steps, a buffer of 64
    program = fakes.shared_program(config)
    state, _ = program.compiled()[0](program.initial_state(), jnp.int32(60))
    replay = jax.device_get(state.seeds.buffer)
    assert np.all(replay.size == 60)
    truncated = replay.truncated[:, :60]
    for seed in range(3):
        np.testing.assert_array_equal(np.nonzero(truncated[seed])[0], [24, 49])  # every 25th step
    assert np.all(replay.terminated == 0), "a time limit was stored as a termination"
    # Within an episode next_obs[t] == obs[t+1]; across a reset it is the pre-reset observation.
    for t in range(59):
        same = np.all(replay.next_obs[:, t] == replay.obs[:, t + 1], axis=-1)
        if t in (24, 49):
            assert not np.any(same), "next_obs of a truncated step is the reset observation"
        else:
            assert np.all(same)
    # The pre-reset observation follows the dynamics from obs[t] with action[t].
    t = 24
    expected = np.clip(replay.obs[:, t] + 0.2 * replay.action[:, t], -2, 2)
    np.testing.assert_allclose(replay.next_obs[:, t], expected, rtol=1e-6)


@pytest.mark.xdist_group("boxd_dropout0")  # the BOXD dropout-0 programs: one worker compiles them
def test_explore_share_follows_the_schedule(tmp_path):
    """The schedule is a per-seed leaf of the state: here each seed runs another one."""
    from boxd_mjx.agents import schedule

    config = fakes.small_config(tmp_path, algo="boxd-td3", dropout=0.0)  # the unfused program of the tests above
    program = fakes.shared_program(config)
    state = fakes.fresh_state(program, config)
    per_seed = schedule.stack_schedules([schedule.parse_schedule(s) for s in ("fixed:0", "fixed:1", "fixed:0.5")])
    state = state.replace(seeds=state.seeds.replace(schedule=per_seed))
    run_chunk, _ = program.compiled()
    state, stats = run_chunk(state, jnp.int32(config.warmup))
    assert np.all(np.asarray(stats.policy_steps) == 0)
    _, stats = run_chunk(state, jnp.int32(80))
    share = np.asarray(stats.explore_steps) / np.asarray(stats.policy_steps)
    assert share[0] == 1.0 and share[1] == 0.0 and 0.25 < share[2] < 0.75, share
    # The default step schedule (Eq. 9): over steps 40..119 of 120, P(explore) = 1 - floor(10 t / T) / 10.
    default_state = fakes.fresh_state(program, config)
    default_state, _ = run_chunk(default_state, jnp.int32(config.warmup))
    _, stats = run_chunk(default_state, jnp.int32(80))
    expected = np.mean([1 - np.floor(10 * t / config.steps) / 10 for t in range(40, 120)])
    share = np.sum(stats.explore_steps) / np.sum(stats.policy_steps)
    assert abs(share - expected) < 0.12, (share, expected)


# --- seeds -------------------------------------------------------------------------------------


def test_seed_keys_derive_from_the_integer_and_seeds_differ(tmp_path):
    program = fakes.shared_program(fakes.small_config(tmp_path))
    state = program.initial_state()
    assert tree_equal(state_lib.seed_key(2), jax.random.PRNGKey(2))
    np.testing.assert_array_equal(
        state.seeds.key[2], jax.random.fold_in(jax.random.PRNGKey(2), state_lib.RUN_STREAM)
    )
    learners = params_of(state)
    for i in range(3):
        for j in range(i + 1, 3):
            assert not tree_equal(seed_slice(learners.actor.params, i), seed_slice(learners.actor.params, j))
    state, _ = program.compiled()[0](state, jnp.int32(60))
    final = params_of(state)
    assert not tree_equal(seed_slice(final.critic.params, 0), seed_slice(final.critic.params, 1))


def test_seed_three_alone_equals_seed_three_among_others(tmp_path):
    together = fakes.make_program(fakes.small_config(tmp_path, seeds="0-9"))
    alone = fakes.make_program(fakes.small_config(tmp_path, seeds="3"))
    state_together = together.initial_state()
    state_alone = alone.initial_state()
    assert tree_equal(seed_slice(state_together.seeds.learner, 3), seed_slice(state_alone.seeds.learner, 0))
    assert tree_equal(seed_slice(state_together.seeds.env.obs, 3), seed_slice(state_alone.seeds.env.obs, 0))
    # Also for a seed list out of order.
    listed = fakes.make_program(fakes.small_config(tmp_path, seeds="7,3"))
    state_listed = listed.initial_state()
    assert tree_equal(seed_slice(state_listed.seeds.learner, 1), seed_slice(state_alone.seeds.learner, 0))


# --- whole runs --------------------------------------------------------------------------------


run = fakes.run


def test_same_config_twice_gives_identical_results(tmp_path):
    first = run(fakes.small_config(tmp_path, name="a"))
    second = run(fakes.small_config(tmp_path, name="b"), fresh=True)  # built and compiled anew
    assert tree_equal(jax.device_get(first.state), jax.device_get(second.state))
    assert open(tmp_path / "a" / "eval.csv").read() == open(tmp_path / "b" / "eval.csv").read()


@pytest.mark.parametrize("checkpoint_every, learner", [
    (40, {}), (80, {}), (40, {"algo": "boxd-td3", "boxd_fuse": "on", "dropout": 0.0}),  # the fused pair too
])
def test_resume_after_interruption_is_bitwise_exact(tmp_path, checkpoint_every, learner):
    config = fakes.small_config(tmp_path, steps=160, checkpoint_every=checkpoint_every, **learner)
    reference = run(config.replace(name="whole"))

    interrupted = config.replace(name="parts")
    # "Killed" after the chunk ending at step 120: with checkpoint_every=80 the last checkpoint is
    # step 80, and the logs already hold step 120, which the resume must drop and redo.
    run(interrupted, stop_at_step=120)
    steps = checkpoint.Checkpointer(str(tmp_path / "parts"), interrupted.identity(), create=False).steps()
    assert steps[-1] == (120 if checkpoint_every == 40 else 80)
    resumed = run(interrupted.replace(resume=str(tmp_path / "parts")))

    assert tree_equal(jax.device_get(resumed.state), jax.device_get(reference.state))
    assert open(tmp_path / "parts" / "eval.csv").read() == open(tmp_path / "whole" / "eval.csv").read()
    rows = train_rows(tmp_path / "parts")
    assert [int(r["step"]) for r in rows[::3]] == [40, 80, 120, 160]
    assert rows == train_rows(tmp_path / "whole")


def train_rows(run_dir) -> list[dict]:
    """train.csv's rows, every column but the measured rate (a clock's reading, not a result)."""
    return [{k: v for k, v in row.items() if k != "charts/seed_steps_per_s"}
            for row in csv.DictReader(open(os.path.join(run_dir, "train.csv")))]


def test_a_resume_mid_chunk_logs_the_whole_chunks_train_row(tmp_path):
    """A checkpoint between evaluations holds the chunk's sums so far: the run resumed from it writes
    the same train.csv, in every column, as the run never stopped."""
    config = fakes.small_config(tmp_path, steps=80, progress_every=7)
    whole = run(config.replace(name="whole"))
    parts = config.replace(name="parts", checkpoint_minutes=1e-9)  # a checkpoint after every piece
    run(parts, stop_at_step=80)
    saver = checkpoint.Checkpointer(str(tmp_path / "parts"), parts.identity(), create=False)
    steps = saver.steps()
    saver.close()
    assert steps[-1] == 80 and steps[-2] % config.eval_every != 0  # the one before: mid-chunk
    shutil.rmtree(tmp_path / "parts" / checkpoint.CHECKPOINT_DIR / "80")
    resumed = run(parts.replace(resume=str(tmp_path / "parts")))
    assert tree_equal(jax.device_get(resumed.state), jax.device_get(whole.state))
    assert train_rows(tmp_path / "parts") == train_rows(tmp_path / "whole")


def test_progress_pieces_do_not_change_results(tmp_path):
    """Chunks run in progress_every-step pieces of the same executable: state, evaluations and
    train.csv are bitwise those of whole chunks (the sums go on, step by step, across pieces)."""
    whole = run(fakes.small_config(tmp_path, name="whole"))
    # 7-step pieces straddle the end of warm-up (step 40) and every chunk end; the bar is drawn.
    pieces = run(fakes.small_config(tmp_path, name="pieces", progress_every=7, progress=True))
    assert tree_equal(jax.device_get(pieces.state), jax.device_get(whole.state))
    assert open(tmp_path / "pieces" / "eval.csv").read() == open(tmp_path / "whole" / "eval.csv").read()
    rows = {name: train_rows(tmp_path / name) for name in ("whole", "pieces")}
    assert len(rows["whole"]) == 9 and "critic/loss" in rows["whole"][0]  # 3 chunks x 3 seeds
    assert rows["pieces"] == rows["whole"]
    timing = pieces.summary["timing"]
    assert timing["warmup_seed_steps_per_s"] > 0 and timing["update_seed_steps_per_s"] > 0


def test_pace_keeps_warmup_and_updating_rates_apart():
    pace = pacing.Pace(warmup=100, total=1000, eval_every=250)
    assert pace.eta(0) is None
    pace.add(0, 50, 5.0)  # warm-up: 0.1 s/step
    # updating unmeasured: the warm-up rate stands in (the update runs during warm-up too)
    assert pace.rate("warmup") == pytest.approx(0.1) and pace.eta(50) == pytest.approx(950 * 0.1)
    pace.add(50, 100, 25.0)  # 50 warm-up steps (5 s at 0.1) + 50 updating steps (20 s): 0.4 s/step
    assert pace.rate("warmup") == pytest.approx(0.1) and pace.rate("update") == pytest.approx(0.4)
    pace.eval_s = 3.0
    # from 150: 850 updating steps x 0.4 + 4 evaluations (250, 500, 750, 1000) x 3 s
    assert pace.eta(150) == pytest.approx(850 * 0.4 + 4 * 3.0)
    # at 250 with its evaluation still to run: 750 x 0.4 + (3 + 1) x 3
    assert pace.eta(250, evals_done_at_step=False) == pytest.approx(750 * 0.4 + 4 * 3.0)
    assert pace.seed_steps_per_s(10) == {"warmup": pytest.approx(100.0), "update": pytest.approx(25.0)}
    fresh = pacing.Pace(warmup=100, total=1000, eval_every=250)
    fresh.add(50, 100, 25.0)  # straddles warm-up's end with no warm-up rate to split it: ignored
    assert fresh.rate("warmup") is None and fresh.rate("update") is None


def test_auto_settings_resolve_per_platform_and_seed_count():
    """backend and boxd_fuse "auto" become the measured fastest choice for the platform and seed
    count (docs/performance.md); explicit values stay; learner settings left out become the learner's."""
    from boxd_mjx.training.config import TrainConfig

    ten = TrainConfig(algo="boxd-td3", seeds="0-9")
    assert (ten.backend, ten.boxd_fuse, ten.lr) == ("auto", "auto", None)  # the defaults

    def chosen(config, platform):
        settled = build.settle(config, platform)
        return settled.backend, settled.boxd_fuse

    assert chosen(ten, "gpu") == ("mujoco", "on")
    assert chosen(ten, "cpu") == ("mujoco", "off")
    assert chosen(ten.replace(seeds="0"), "gpu") == ("mujoco", "on")
    assert chosen(ten.replace(seeds="0-1000"), "gpu")[0] == "mjx"  # 1001 envs: above the crossover
    assert chosen(ten.replace(seeds="0-1000"), "cpu")[0] == "mujoco"
    assert chosen(ten.replace(algo="boxd-redq"), "gpu")[1] == "off"  # n = 2 against 10 critics: cannot fuse
    assert chosen(ten.replace(algo="boxd-redq", boxd_n=10), "gpu")[1] == "on"
    assert chosen(ten.replace(algo="boxd-sac", boxd_n=3), "gpu")[1] == "off"
    assert chosen(ten.replace(algo="td3"), "gpu")[1] == "off"  # no pair
    explicit = ten.replace(backend="mjx", boxd_fuse="off")
    assert chosen(explicit, "gpu") == ("mjx", "off")
    assert build.learner_settings(explicit.replace(boxd_fuse="on"))["boxd_fuse"] is True
    from boxd_mjx.agents import registry

    resolved = build.settle(ten, "cpu")
    defaults = registry.default_settings("boxd-td3")
    assert (resolved.lr, resolved.gamma, resolved.tau, resolved.hidden_sizes) == (
        defaults["lr"], defaults["gamma"], defaults["tau"], tuple(defaults["hidden_sizes"]))
    assert (resolved.boxd_n, resolved.boxd_k, resolved.redq_critics) == (2, 2, None)  # REDQ's N: not TD3's
    assert build.settle(resolved, "cpu") == resolved  # settling twice changes nothing


def test_a_run_records_what_auto_became_and_a_resume_keeps_it(tmp_path):
    """config.json holds the resolved values; resuming with "auto" takes the run's own choice (here a
    run started on a GPU, fused, resumed on this CPU, where auto alone would not fuse); an explicit
    other value is refused before anything is built."""
    from boxd_mjx.training.config import TrainConfig

    config = TrainConfig(algo="boxd-td3", seeds="0-2", out=str(tmp_path), name="cpu_run")
    started = build.settle(config)
    run_dir = trainer.prepare_run_dir(started)
    written = json.load(open(os.path.join(run_dir, "config.json")))
    assert (written["backend"], written["boxd_fuse"], written["lr"]) == ("mujoco", "off", 3e-4)
    assert "gating" not in written

    gpu_dir = tmp_path / "gpu_run"
    os.makedirs(gpu_dir)
    on_gpu = build.settle(config.replace(name="gpu_run"), "gpu")
    json.dump(on_gpu.to_dict(), open(gpu_dir / "config.json", "w"))
    resumed = resume.settle(config.replace(resume=str(gpu_dir)))
    assert (resumed.backend, resumed.boxd_fuse) == ("mujoco", "on")
    assert build.learner_settings(resumed)["boxd_fuse"] is True

    def no_build(_):
        raise AssertionError("built a program for a config the run refuses")

    with pytest.raises(ConfigError, match="boxd_fuse: 'on' \\(checkpoint\\) vs 'off' \\(now\\)"):
        trainer.run(config.replace(resume=str(gpu_dir), boxd_fuse="off"), build=no_build, log=lambda _: None)


def test_configs_written_before_the_redesign_still_load():
    """Older config.json files: boxd_fuse as a bool, no schedule_steps, preset, batch-size default or
    comparison settings, a gating field."""
    old = config_lib.TrainConfig().to_dict() | {"boxd_fuse": False, "gating": "cond", "batch_size": 256}
    for name in ("preset", *config_lib.COMPARISON_FIELDS):
        del old[name]
    loaded = config_lib.TrainConfig.from_dict(old)
    assert loaded.boxd_fuse == "off" and loaded.preset == "default" and loaded.rnd_coef is None
    assert config_lib.upgrade({"boxd_fuse": True, "steps": 5, "gating": "select"}) == {
        "boxd_fuse": "on", "steps": 5, "schedule_steps": None, "preset": "default", "batch_size": 256,
        **{name: None for name in config_lib.COMPARISON_FIELDS}}


def test_checkpoints_keep_the_last_few(tmp_path):
    result = run(fakes.small_config(tmp_path, steps=200, checkpoint_every=40, keep_checkpoints=2))
    steps = checkpoint.Checkpointer(result.run_dir, {}, create=False).steps()
    assert steps == [160, 200]


def test_resume_errors_are_clear(tmp_path):
    config = fakes.small_config(tmp_path, steps=80)
    with pytest.raises(checkpoint.CheckpointError, match="no such run directory"):
        run(config.replace(resume=str(tmp_path / "missing")))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(checkpoint.CheckpointError, match="no config.json"):
        run(config.replace(resume=str(tmp_path / "empty")))

    run(config, stop_at_step=40)
    run_dir = str(tmp_path / "run")
    with pytest.raises(ConfigError, match="batch_size: 8 .*checkpoint.* vs 16"):
        run(config.replace(resume=run_dir, batch_size=16))
    with pytest.raises(ConfigError, match="steps"):
        run(config.replace(resume=run_dir, steps=400))
    with pytest.raises(ConfigError, match="already holds a run"):
        run(config)

    # A checkpoint written by other code / another config is refused by the checkpoint itself.
    other = config.replace(hidden_sizes=(4,))
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(other.to_dict(), f)
    with pytest.raises(checkpoint.CheckpointError, match="different config"):
        run(other.replace(resume=run_dir))

    # A partial checkpoint (files missing) and no checkpoint at all.
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump(config.to_dict(), f)
    step_dir = os.path.join(run_dir, "checkpoints", "40")
    for root, _, files in os.walk(os.path.join(step_dir, "state")):
        for name in files:
            os.remove(os.path.join(root, name))
    with pytest.raises(checkpoint.CheckpointError, match="incomplete or unreadable"):
        run(config.replace(resume=run_dir))
    import shutil

    shutil.rmtree(step_dir)  # no checkpoint left: the resume starts the run over (tests/test_stopping.py)
    logs = []
    resumed = trainer.run(config.replace(resume=run_dir), build=fakes.shared_program, log=logs.append)
    assert any("starting the run over from step 0" in line for line in logs) and resumed.summary["status"] == "finished"


# --- non-finite values -------------------------------------------------------------------------


def poisoned_run(tmp_path, name, nonfinite="freeze", poison_seed=1, poison_after=10):
    config = fakes.small_config(tmp_path, name=name, nonfinite=nonfinite)
    program = fakes.shared_program(config, poison_after=poison_after)
    logs = []
    original_init = program.init_fn

    def init(seeds, warmup, schedule_horizon):  # mark one seed for poisoning
        state = original_init(seeds, warmup, schedule_horizon)
        poison = jnp.arange(len(seeds)) == poison_seed if poison_seed is not None else jnp.zeros(len(seeds), bool)
        return state.replace(seeds=state.seeds.replace(learner=state.seeds.learner.replace(poison=poison)))

    import dataclasses

    program = dataclasses.replace(program, init_fn=init, init=jax.jit(init))
    result = trainer.run(config, program=program, log=logs.append)
    return result, logs


def test_nonfinite_seed_is_frozen_and_reported_others_untouched(tmp_path):
    clean, _ = poisoned_run(tmp_path, "clean", poison_seed=None)
    bad, logs = poisoned_run(tmp_path, "bad")
    warmup, poison_after = 40, 10
    failure_step = warmup + poison_after  # its update number 10 happens at env step 50
    assert bad.summary["failed_seeds"] == {"1": {"step": failure_step, "reason": "loss, parameters"}}
    assert any("seed 1" in line and f"step {failure_step}" in line for line in logs)
    final = jax.device_get(bad.state.seeds)
    np.testing.assert_array_equal(final.failed_step, [-1, failure_step, -1])
    # The frozen seed's learner is finite (its last good state) and stopped changing.
    assert all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(seed_slice(final.learner, 1)))
    assert int(final.learner.inner.step[1]) == poison_after
    # The other seeds are bitwise what they would have been without the poisoned one.
    clean_seeds = jax.device_get(clean.state.seeds)
    for i in (0, 2):
        assert tree_equal(seed_slice(final.learner, i), seed_slice(clean_seeds.learner, i))
    # It is still evaluated with its frozen policy, so every seed has a finite return.
    rows = list(csv.DictReader(open(os.path.join(bad.run_dir, "eval.csv"))))
    assert len(rows) == 9 and all(np.isfinite(float(r["return"])) for r in rows)
    train_rows = list(csv.DictReader(open(os.path.join(bad.run_dir, "train.csv"))))
    assert [r["failed_step"] for r in train_rows[-3:]] == ["-1", str(failure_step), "-1"]


def test_nonfinite_off_skips_the_check(tmp_path):
    """--nonfinite off: a poisoned seed is neither frozen nor reported, its NaN goes on into its learner,
    and the other seeds are bitwise what the same program gives them without the poisoned one. The
    program without the check is another compilation (XLA fuses the update's last pass with the
    select), so a clean run agrees with the checked one to float rounding, not bitwise."""
    checked, _ = poisoned_run(tmp_path, "checked", poison_seed=None)
    clean, _ = poisoned_run(tmp_path, "clean_off", nonfinite="off", poison_seed=None)
    for x, y in zip(jax.tree.leaves(jax.device_get(checked.state.seeds.learner)),
                    jax.tree.leaves(jax.device_get(clean.state.seeds.learner))):
        np.testing.assert_allclose(np.asarray(x, np.float64), np.asarray(y, np.float64), rtol=1e-4, atol=1e-6)
    bad, logs = poisoned_run(tmp_path, "bad_off", nonfinite="off")
    assert bad.summary["failed_seeds"] == {} and not any("non-finite" in line for line in logs)
    final = jax.device_get(bad.state.seeds)
    np.testing.assert_array_equal(final.failed_step, [-1, -1, -1])
    assert not all(np.all(np.isfinite(x)) for x in jax.tree_util.tree_leaves(seed_slice(final.learner, 1)))
    clean_seeds = jax.device_get(clean.state.seeds)
    for i in (0, 2):
        assert tree_equal(seed_slice(final.learner, i), seed_slice(clean_seeds.learner, i))


def test_nonfinite_stop_policy_keeps_last_good_checkpoint(tmp_path):
    with pytest.raises(trainer.NonFiniteError, match=r"seed 1 at step 50.*last good checkpoint is step 40"):
        poisoned_run(tmp_path, "stop", nonfinite="stop")
    run_dir = tmp_path / "stop"
    steps = checkpoint.Checkpointer(str(run_dir), {}, create=False).steps()
    assert steps == [40]
    summary = json.load(open(run_dir / "summary.json"))
    assert summary["status"].startswith("stopped") and summary["failed_seeds"]["1"]["step"] == 50


def test_memory_check_fails_before_compiling(tmp_path):
    config = fakes.small_config(tmp_path, buffer_size=2 * 10**9)  # 3 seeds: ~460 GB
    program = fakes.make_program(config)
    with pytest.raises(MemoryError, match="buffer_size to at most"):
        trainer.run(config, program=program, log=lambda _: None)
    assert program.run_chunk._cache_size() == 0 and not program._compiled


def test_cpu_programs_compile_without_ynnpack_fusions(tmp_path):
    """On the CPU the trainer compiles every program with CPU_COMPILER_OPTIONS (no YNNPACK fusions):
    a dot that XLA gives to YNNPACK by default is XLA's own in the trainer's programs."""
    options = dict(program_lib.platform_compiler_options("cpu"))
    if not options:
        pytest.skip("this jaxlib has no YNNPACK fusion option")
    assert options == program_lib.CPU_COMPILER_OPTIONS
    assert program_lib.platform_compiler_options("gpu") == ()
    x = jnp.ones((64, 64))
    dense = lambda x: jnp.tanh(x @ x) @ x
    ynn_ops = lambda compiled: compiled.as_text().count("ynn_fusion")  # the fusions' names
    if not ynn_ops(jax.jit(dense).lower(x).compile()):
        pytest.skip("XLA gives no dot to YNNPACK here; nothing to remove")
    assert ynn_ops(jax.jit(dense, compiler_options=options).lower(x).compile()) == 0

    program = fakes.shared_program(fakes.small_config(tmp_path))
    assert set(options.items()) <= set(program.compiler_options.items())  # over the tests' own options
    run_chunk, _ = program.compiled()
    assert ynn_ops(run_chunk) == 0
    plain = program_lib.make_train(program.parts, platform_options=False)
    assert plain.compiler_options is None


def test_trainer_numerics_fix_precision_and_the_threefry_layout():
    """Every trainer program is traced under `numerics`: the run's matmul precision, and the
    non-partitionable threefry layout whatever JAX's default, so a run's random bits do not depend
    on the JAX version's default (and the CPU draws them faster)."""
    key = jax.random.PRNGKey(0)
    draw = lambda: jax.jit(lambda k: jax.random.uniform(k, (4,)))(key)
    with jax.threefry_partitionable(False):
        expected = draw()
    with jax.threefry_partitionable(True):
        other = draw()
        with program_lib.numerics("highest"):
            assert jax.config.jax_default_matmul_precision == "highest"
            np.testing.assert_array_equal(draw(), expected)
    assert not np.array_equal(expected, other)  # the setting matters for these bits


# --- the learner's observe hook ----------------------------------------------------------------


@struct.dataclass
class CountingState:
    inner: object
    episodes: jax.Array  # [] int32, finished episodes this learner has seen
    return_sum: jax.Array  # [] float32, their returns
    last_step: jax.Array  # [] int32

    @property
    def actor(self):  # what the policy export reads
        return self.inner.actor


def test_a_learners_observe_hook_sees_every_step_and_finished_episode(tmp_path):
    """`Learner.observe` runs once per env step inside the compiled loop: a learner that counts the
    episodes it is shown and sums their returns agrees with the chunk's own tallies."""
    config = fakes.small_config(tmp_path, steps=80)
    base = fakes.real_learner(config)

    def init(key, obs_size, action_size, learner_config):
        zero = jnp.zeros((), jnp.int32)
        return CountingState(base.init(key, obs_size, action_size, learner_config), zero, jnp.zeros(()), zero - 1)

    def update(state, batch, key):
        inner, metrics = base.update(state.inner, batch, key)
        return state.replace(inner=inner), metrics

    def act(state, obs, key, deterministic, explore=False):
        return base.act(state.inner, obs, key, deterministic, explore=explore)

    def observe(state, outcome):
        done = outcome.episode_done
        return state.replace(episodes=state.episodes + done.astype(jnp.int32), last_step=outcome.step,
                             return_sum=state.return_sum + jnp.where(done, outcome.episode_return, 0.0))

    learner = base._replace(init=init, update=update, act=act, observe=observe)
    program = program_lib.make_train(fakes.make_parts(config, learner), compiler_options=fakes.TEST_JIT_OPTIONS)
    state, stats = program.compiled()[0](program.initial_state(), jnp.int32(60))
    seen = jax.device_get(state.seeds.learner)
    np.testing.assert_array_equal(seen.episodes, [2, 2, 2])  # episodes of 25 steps
    np.testing.assert_array_equal(seen.episodes, stats.episodes)
    np.testing.assert_allclose(seen.return_sum, stats.return_sum, rtol=1e-6)
    np.testing.assert_array_equal(seen.last_step, [59, 59, 59])
    assert seen.inner.step[0] == 60 - config.warmup  # the updates still ran, and were kept


# --- finishing, and the dashboards -------------------------------------------------------------


def test_resuming_a_finished_run_says_so_before_building_anything(tmp_path):
    config = fakes.small_config(tmp_path, steps=80)
    first = run(config)
    logs = []

    def no_build(_):
        raise AssertionError("built a program for a finished run")

    again = trainer.run(config.replace(resume=first.run_dir), build=no_build, log=logs.append)
    assert again.summary == json.load(open(os.path.join(first.run_dir, "summary.json")))
    assert again.summary["status"] == "finished" and again.state is None
    assert logs == [f"{first.run_dir} finished at step 80 (final eval IQM {first.summary['final']['iqm']:.1f}): "
                    "nothing left to train"]


def test_wandb_offline_run_and_its_resume_are_two_runs_of_one_group(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    import glob

    from test_tensorboard import read_wandb_history

    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    config = fakes.small_config(tmp_path, steps=120, wandb=True)
    run(config, stop_at_step=80)
    run(config.replace(resume=str(tmp_path / "run")))
    offline = sorted(glob.glob(str(tmp_path / "run" / "wandb" / "offline-run-*")))
    assert len(offline) == 2  # the first process and the resume
    from test_tensorboard import wandb_records
    from wandb.proto import wandb_internal_pb2

    runs = []
    for path in offline:
        for data in wandb_records(glob.glob(os.path.join(path, "run-*.wandb"))[0]):
            record = wandb_internal_pb2.Record()
            record.ParseFromString(data)
            if record.WhichOneof("record_type") == "run":
                runs.append((record.run.display_name, record.run.run_group))
    assert sorted(set(runs)) == [("run", "run"), ("run (from step 80)", "run")]
    history = read_wandb_history(str(tmp_path / "run"))
    tb = tensorboard.read_scalars(str(tmp_path / "run" / "tb"))
    assert [s for s, _ in history["eval/iqm"]] == [40, 80, 120]
    assert history["eval/iqm"] == [(s, pytest.approx(v)) for s, v in tb["eval/iqm"]]
    assert "critic/loss" in history and "actor/updated" not in history and "charts/failed_seeds" in history
