"""The comparison algorithms (OAC, BRO, TOP, BRO-BOXD, DERL) trained end to end through the
trainer's compiled step, on the tiny PointEnv (trainer_fakes): their hooks act inside the run
(TOP's bandit learns from each finished episode, BRO's scheduled reset restores the initial
networks), and the exported policy of each actor kind acts like the learner.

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


def test_bro_reset_inside_the_compiled_run_restores_the_initial_networks(tmp_path):
    # The hook of step 68 (0-based) resets, so that BRO's env step 70 (1-based) updates fresh networks.
    result = train(tmp_path, "bro", steps=RESET_STEP - 1, warmup=20, eval_every=RESET_STEP - 1,
                   checkpoint_every=RESET_STEP - 1)
    final, initial = result.host_state().seeds.learner, initial_learners(result)
    assert [int(r["charts/updates"]) for r in csv_rows(result.run_dir, "train.csv")] == [RESET_STEP - 21] * 2
    # Every network, target, moment and counter as at the start: the critics and targets bitwise; the
    # actors' orthogonal init (a QR) re-run under the seeds' vmap may differ in the last bits.
    assert leaves_equal(final.critic, initial.critic) and leaves_equal(final.target_critic_params,
                                                                       initial.target_critic_params)
    np.testing.assert_array_equal(final.step, [0, 0])  # after 48 kept updates
    for got, want in zip(jax.tree.leaves(final), jax.tree.leaves(initial)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)
    check_policy(result, "bro", "BroActor")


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
    result = train(tmp_path, "bro-boxd", steps=RESET_STEP - 1, warmup=20, eval_every=RESET_STEP - 1,
                   checkpoint_every=RESET_STEP - 1)
    final, initial = result.host_state().seeds.learner, initial_learners(result)
    for learner in ("task", "explore"):
        got, want = getattr(final, learner), getattr(initial, learner)
        assert leaves_equal(got.critic, want.critic) and int(np.max(got.step)) == 0
        for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-6)
    check_policy(result, "bro-boxd", "BroActor")


def csv_rows(run_dir, name):
    import csv

    with open(os.path.join(run_dir, name)) as f:
        return list(csv.DictReader(f))


def test_bro_reset_step_is_bros():
    """The hook after 0-based step t resets where BRO's env step t + 2 (1-based) is a reset step."""
    state = types.SimpleNamespace(config=small_learner("bro").config)  # reset_due reads the schedule only
    assert bool(bro.reset_due(state, RESET_STEP - 2)) and not bool(bro.reset_due(state, RESET_STEP - 1))
    assert not bool(bro.reset_due(state, 0)) and not bool(bro.reset_due(state, RESET_STEP - 3))
