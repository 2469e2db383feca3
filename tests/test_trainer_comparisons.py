"""The comparison algorithms (OAC, BRO, TOP, BRO-BOXD, DERL) trained end to end through the
trainer's compiled step, on the tiny PointEnv (trainer_fakes): their hooks act inside the run
(TOP's bandit learns from each finished episode, BRO's scheduled reset lands after the evaluation
before it and before its step's update), and the exported policy of each actor kind acts like the
learner.

The fast selection runs BRO (its reset, the BroActor export) and OAC; TOP, DERL-TD3 and BRO-BOXD,
each another compile, run under `-m slow` (their learners are also checked on their own in
tests/test_learners_{top,derl,bro}.py).
"""
import json
import os
import types

import jax
import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.agents import bro, registry
from boxd_mjx.training import policy, program, trainer

SMALL_BRO = dict(critic_width=8, critic_blocks=1, actor_width=8, actor_blocks=1, num_quantiles=3)
RESET_STEP = 70  # BRO's env step (1-based) of the test's one reset, inside a 69-step run


def small_learner(algo):
    """`algo`'s learner at the smallest shapes; BRO's resets moved to RESET_STEP."""
    settings = {"top": dict(hidden_sizes=(8,), num_quantiles=3), "bro": SMALL_BRO,
                "bro-boxd": SMALL_BRO}.get(algo, dict(hidden_sizes=(8,)))
    learner = registry.make_learner(algo, **settings)
    if algo in ("bro", "top"):
        learner = learner._replace(config=learner.config.replace(reset_steps=(RESET_STEP,)))
    if algo == "bro-boxd":
        config = learner.config
        learner = learner._replace(config=config.replace(task=config.task.replace(reset_steps=(RESET_STEP,)),
                                                         explore=config.explore.replace(reset_steps=(RESET_STEP,))))
    return learner


_PROGRAMS: dict = {}


def train(tmp_path, algo, **overrides):
    """A run of `algo`; runs of one algorithm share one program (they differ only in the step
    budget, the evaluation period and the checkpoints, none of which is compiled)."""
    config = fakes.small_config(tmp_path, algo=algo, seeds="0-1", **overrides)
    if algo not in _PROGRAMS:
        learner = small_learner(algo)
        _PROGRAMS[algo] = program.make_train(fakes.make_parts(config, learner=learner),
                                             compiler_options=fakes.TEST_JIT_OPTIONS)
    return trainer.run(config, program=_PROGRAMS[algo], log=lambda _: None)


def initial_learners(result):
    prog = result.program
    return prog.host_state(prog.initial_state()).seeds.learner


def leaves_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(np.array_equal(x, y) for x, y in zip(la, lb))


def check_policy(result, algo, kind):
    """policy.load(run).act gives the learner's deterministic task action, seed by seed."""
    loaded = policy.load(result.run_dir)
    assert loaded.meta["actor"] == kind and loaded.algo == algo and loaded.has_explore == result.program.learner.dual
    host, learner = result.host_state(), result.program.learner
    obs = np.random.default_rng(0).uniform(-1, 1, size=(4, loaded.obs_size)).astype(np.float32)
    for i, seed in enumerate(loaded.seeds):
        state = jax.tree_util.tree_map(lambda x: x[i], host.seeds.learner)
        expected = np.asarray(learner.act(state, obs, jax.random.PRNGKey(0), True))
        np.testing.assert_allclose(loaded.act(obs, seed), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_top_bandit_learns_from_each_episode_and_bro_actor_exports(tmp_path):
    # 120 steps of 25-step episodes: 4 finished episodes per seed, the bandit fed after each one.
    result = train(tmp_path, "top")
    bandit = result.host_state().seeds.learner.bandit
    np.testing.assert_array_equal(bandit.filled, [4, 4])
    assert np.all(np.any(bandit.weights != 0.0, axis=-1))  # the pulled arms moved
    rows = [r for r in csv_rows(result.run_dir, "train.csv") if r["charts/episode_return"] not in ("", "nan")]
    last_returns = {int(r["seed"]): float(r["charts/episode_return"]) for r in rows if int(r["step"]) == 120}
    # The chunk 80-120 finishes exactly one episode (at step 100): the bandit's previous return.
    np.testing.assert_allclose(bandit.previous_return, [last_returns[0], last_returns[1]], rtol=1e-5)
    check_policy(result, "top", "BroActor")
    assert json.load(open(os.path.join(result.run_dir, "policy", "policy.json")))["residual"] is False


def optimiser_counts(learner_state):
    """The Adam step counts of every optimiser of a BRO learner state, per seed."""
    parts = (learner_state.critic, learner_state.actor, learner_state.optimistic_actor, learner_state.log_temperature,
             learner_state.optimism, learner_state.regularizer)
    return np.stack([np.asarray(part.opt_state.count) for part in parts])


def test_bro_reset_lands_after_the_evaluation_before_it_and_before_its_steps_update(tmp_path):
    # A run to the step before BRO's reset step ends, and is evaluated, on the trained networks: 49
    # updates after 20 warm-up steps, none undone (the reset used to land at the end of that step).
    before = train(tmp_path / "before", "bro", steps=RESET_STEP - 1, warmup=20, eval_every=RESET_STEP - 1,
                   checkpoint_every=RESET_STEP - 1)
    final, initial = before.host_state().seeds.learner, initial_learners(before)
    assert [int(r["charts/updates"]) for r in csv_rows(before.run_dir, "train.csv")] == [RESET_STEP - 21] * 2
    np.testing.assert_array_equal(final.step, [RESET_STEP - 21] * 2)
    assert np.all(optimiser_counts(final) == RESET_STEP - 21)
    assert not leaves_equal(final.critic.params, initial.critic.params)
    check_policy(before, "bro", "BroActor")
    # The reset step (0-based step 69) resets after its action and before its update, which is the
    # first on the fresh networks and moments, as in BRO's loop.
    after = train(tmp_path / "after", "bro", steps=RESET_STEP, warmup=20, eval_every=RESET_STEP - 1,
                  checkpoint_every=RESET_STEP - 1)
    final = after.host_state().seeds.learner
    np.testing.assert_array_equal(final.step, [1, 1])
    assert np.all(optimiser_counts(final) == 1)
    # One Polyak step (tau 0.005) from the initial critics.
    for got, want in zip(jax.tree.leaves(final.target_critic_params), jax.tree.leaves(initial.target_critic_params)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-3)
    assert not leaves_equal(final.target_critic_params, initial.target_critic_params)


@pytest.mark.slow  # the reset itself is checked fast above; this checks the updates after it
def test_bro_runs_on_after_its_reset(tmp_path):
    result = train(tmp_path, "bro", steps=RESET_STEP + 5, warmup=20, eval_every=RESET_STEP + 5,
                   checkpoint_every=RESET_STEP + 5)
    final, initial = result.host_state().seeds.learner, initial_learners(result)
    np.testing.assert_array_equal(final.step, [6, 6])  # the updates since the reset: env steps 70-75
    assert not leaves_equal(final.critic.params, initial.critic.params)


def test_oac_trains_and_exports_sacs_actor(tmp_path):
    result = train(tmp_path, "oac")
    assert json.load(open(os.path.join(result.run_dir, "summary.json")))["status"] == "finished"
    check_policy(result, "oac", "TanhGaussianActor")


@pytest.mark.slow
def test_derl_td3_trains_dual_and_exports_td3s_actor(tmp_path):
    result = train(tmp_path, "derl-td3")
    rows = csv_rows(result.run_dir, "train.csv")
    assert np.isfinite(float(rows[-1]["rnd/bonus_mean"])) and np.isfinite(float(rows[-1]["explore/critic/loss"]))
    shares = [float(r["charts/explore_share"]) for r in rows if r["charts/explore_share"] not in ("", "nan")]
    assert shares and all(0.0 <= s <= 1.0 for s in shares) and max(shares) > 0.0  # the schedule chose explore
    check_policy(result, "derl-td3", "DeterministicActor")
    assert policy.load(result.run_dir).has_explore


@pytest.mark.slow
def test_bro_boxd_resets_both_learners_together(tmp_path):
    before = train(tmp_path / "before", "bro-boxd", steps=RESET_STEP - 1, warmup=20, eval_every=RESET_STEP - 1,
                   checkpoint_every=RESET_STEP - 1)
    after = train(tmp_path / "after", "bro-boxd", steps=RESET_STEP, warmup=20, eval_every=RESET_STEP,
                  checkpoint_every=RESET_STEP)
    for learner in ("task", "explore"):
        trained, reset = getattr(before.host_state().seeds.learner, learner), getattr(after.host_state().seeds.learner, learner)
        np.testing.assert_array_equal(trained.step, [RESET_STEP - 21] * 2)
        np.testing.assert_array_equal(reset.step, [1, 1])  # the reset step's update: the first on fresh networks
        assert np.all(optimiser_counts(reset) == 1)
    check_policy(before, "bro-boxd", "BroActor")


def csv_rows(run_dir, name):
    import csv

    with open(os.path.join(run_dir, name)) as f:
        return list(csv.DictReader(f))


def test_bro_reset_step_is_bros():
    """The hook before the update of 0-based step t resets where BRO's env step t + 1 (1-based) is a reset step."""
    state = types.SimpleNamespace(config=small_learner("bro").config)  # reset_due reads the schedule only
    assert bool(bro.reset_due(state, RESET_STEP - 1)) and not bool(bro.reset_due(state, RESET_STEP))
    assert not bool(bro.reset_due(state, 0)) and not bool(bro.reset_due(state, RESET_STEP - 2))
