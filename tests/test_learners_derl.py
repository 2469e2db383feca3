"""DERL-like (paper App. C): RND's running statistics and bonus, the two learners' rewards, gradient
ownership, sweeps over the bonus weight, and Q on the probe problems."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import boxd, derl, networks as nets, rnd, sac, td3
from boxd_mjx.agents.registry import make_learner
from comparison_helpers import (ACT, HIDDEN, JIT_OPTIONS, OBS, init_state, jit, leaves_equal, make_batch, probe_truth,
                                train_on_probe)

SMALL_RND = rnd.RNDConfig(hidden_sizes=(32, 32), embedding_size=8, hparams=rnd.RNDHparams(lr=1e-3))


def test_running_moments_match_numpy_over_all_batches():
    data = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (5, 40, OBS))) * [1.0, 3.0, 0.5] + [2.0, -1.0, 0.0]
    moments = rnd.init_moments((OBS,))
    for batch in data:
        moments = rnd.merge(moments, jnp.asarray(batch))
    everything = data.reshape(-1, OBS)
    np.testing.assert_allclose(moments.mean, everything.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(moments.var, everything.var(0), rtol=1e-4)
    np.testing.assert_allclose(moments.count, 200 + rnd.INITIAL_COUNT, rtol=1e-6)


def test_bonus_falls_on_states_seen_often():
    """Train RND on states near (2, -1, 0) only: their bonus falls far, and ends well below that of
    states elsewhere (near (-2, 3, 1)), which the predictor never saw."""
    state = jit(rnd.init, (1,))(jax.random.PRNGKey(0), OBS, SMALL_RND)
    seen = lambda key, n=64: jnp.array([2.0, -1.0, 0.0]) + 0.3 * jax.random.normal(key, (n, OBS))
    unseen = jnp.array([-2.0, 3.0, 1.0]) + 0.3 * jax.random.normal(jax.random.PRNGKey(99), (64, OBS))
    state, first, _ = jit(rnd.update)(state, seen(jax.random.PRNGKey(1)))
    before = float(jnp.mean(jit(rnd.raw_bonus)(state.predictor.params, state, seen(jax.random.PRNGKey(2)))))
    update = jit(rnd.update)
    for i in range(400):
        state, normalised, _ = update(state, seen(jax.random.PRNGKey(10 + i)))
    after = float(jnp.mean(jit(rnd.raw_bonus)(state.predictor.params, state, seen(jax.random.PRNGKey(2)))))
    elsewhere = float(jnp.mean(jit(rnd.raw_bonus)(state.predictor.params, state, unseen)))
    assert after < 0.1 * before, (before, after)
    assert after < 0.2 * elsewhere, (after, elsewhere)
    # Whitening used the seen states' statistics; the target network never moved.
    np.testing.assert_allclose(state.obs_moments.mean, [2.0, -1.0, 0.0], atol=0.05)
    assert leaves_equal(state.target_params, jit(rnd.init, (1,))(jax.random.PRNGKey(0), OBS, SMALL_RND).target_params)


def test_bonus_is_normalised_by_the_running_std_of_raw_bonuses():
    state = jit(rnd.init, (1,))(jax.random.PRNGKey(0), OBS, SMALL_RND)
    raws = []
    for i in range(4):
        obs = jax.random.normal(jax.random.PRNGKey(i), (16, OBS))
        with_stats = state.replace(obs_moments=rnd.merge(state.obs_moments, obs))
        raws.append(np.asarray(rnd.raw_bonus(state.predictor.params, with_stats, obs)))
        state, normalised, _ = jit(rnd.update)(state, obs)
    everything = np.concatenate(raws)
    # RND's moments start at (count 1e-4, mean 0, var 1): merge that prior in by hand.
    count, mean = len(everything) + rnd.INITIAL_COUNT, everything.sum() / (len(everything) + rnd.INITIAL_COUNT)
    var = (rnd.INITIAL_COUNT * (1 + mean**2) + np.sum((everything - mean) ** 2)) / count
    np.testing.assert_allclose(normalised, raws[-1] / np.sqrt(var), rtol=1e-3)


# Slow: derl-sac routes the rewards through the same code as derl-td3 (its update runs fast in the probe test).
@pytest.mark.parametrize("name", ["derl-td3", pytest.param("derl-sac", marks=pytest.mark.slow)])
def test_task_learner_sees_the_extrinsic_reward_and_explore_the_bonus(name):
    base = td3 if name == "derl-td3" else sac
    learner, state = init_state(name, hidden_sizes=HIDDEN, rnd_coef=5.0)
    assert learner.dual and learner.act is boxd.dual_act(base)
    batch = make_batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    # Its update's bits against those of the parts run on their own: compiled as train.py compiles.
    new, metrics = jit(learner.update, as_train_py=True)(state, batch, key)

    task_key, explore_key = jax.random.split(key)  # derl's documented order
    rnd_state, bonus, _ = jit(rnd.update, as_train_py=True)(state.rnd, batch.next_obs)
    assert np.all(np.asarray(bonus) > 0)
    task, _ = jit(base.update, as_train_py=True)(state.task, batch, task_key)
    explore, _ = jit(base.update, as_train_py=True)(state.explore, batch.replace(reward=batch.reward + 5.0 * bonus), explore_key)
    assert leaves_equal(new.task, task) and leaves_equal(new.explore, explore) and leaves_equal(new.rnd, rnd_state)
    assert "rnd/bonus_mean" in metrics and "explore/critic/loss" in metrics
    # rnd_coef 0: the explore learner is trained on the extrinsic reward too.
    learner0, state0 = init_state(name, hidden_sizes=HIDDEN, rnd_coef=0.0)
    new0, _ = jit(learner0.update, as_train_py=True)(state0, batch, key)
    plain, _ = jit(base.update, as_train_py=True)(state0.explore, batch, explore_key)
    assert leaves_equal(new0.explore, plain)


def test_each_optimiser_moves_only_its_own_parameters():
    batch = make_batch(jax.random.PRNGKey(1))
    learner, state = init_state("derl-sac", hidden_sizes=HIDDEN, rnd_lr=0.0)
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.rnd.predictor.params, state.rnd.predictor.params)
    assert not leaves_equal(new.task.critic.params, state.task.critic.params)
    learner, state = init_state("derl-sac", hidden_sizes=HIDDEN, lr=0.0, rnd_lr=1e-3, temperature_lr=0.0)
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert not leaves_equal(new.rnd.predictor.params, state.rnd.predictor.params)
    assert leaves_equal(new.rnd.target_params, state.rnd.target_params)
    for member in ("task", "explore"):
        assert leaves_equal(getattr(new, member).critic.params, getattr(state, member).critic.params)
        assert leaves_equal(getattr(new, member).actor.params, getattr(state, member).actor.params)


@pytest.mark.slow  # a sweep of a leaf, as tested fast for OAC's beta_ub and the base learners' learning rate
def test_jit_vmap_over_seeds_and_rnd_coef():
    coefs = list(derl.COEFS)
    learner = make_learner("derl-td3", hidden_sizes=HIDDEN, rnd_coef=coefs)
    batch = make_batch(jax.random.PRNGKey(1))

    def run(seed, config):
        init_key, update_key = jax.random.split(jax.random.PRNGKey(seed))
        state = learner.init(init_key, OBS, ACT, config)
        return jax.lax.scan(lambda s, k: learner.update(s, batch, k), state, jax.random.split(update_key, 3))[0]

    program = jax.jit(jax.vmap(jax.vmap(run, in_axes=(0, None)), in_axes=(None, 0)), compiler_options=JIT_OPTIONS)
    state = program(jnp.arange(3), learner.config)
    vector = lambda tree: np.asarray(jax.vmap(jax.vmap(lambda t: jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(t)])))(tree))
    task, explore = vector(state.task.critic.params), vector(state.explore.critic.params)
    assert len({task[0, i].tobytes() for i in range(3)}) == 3  # seeds differ
    np.testing.assert_array_equal(task[0], task[2])  # the task learner never sees the bonus
    assert not np.allclose(explore[0], explore[2])  # the explore learner does
    np.testing.assert_allclose(state.rnd.config.hparams.coef[:, 0], coefs, rtol=1e-6)


def test_bad_settings_name_the_valid_range():
    with pytest.raises(ValueError, match=r"derl-sac: setting rnd_coef=-1.0 .*>= 0"):
        make_learner("derl-sac", rnd_coef=-1.0)
    with pytest.raises(ValueError, match="derl-td3: unknown setting 'boxd_n'"):
        make_learner("derl-td3", boxd_n=2)
    config = make_learner("derl-td3").config
    assert float(config.rnd.hparams.coef) == 1.0 and not config.task.droq and config.explore == config.task


# Fast: each base once, each probe once (terminal derl-td3, discount derl-sac); the other two under -m slow.
@pytest.mark.parametrize("name, terminal_probe", [
    ("derl-td3", True), ("derl-sac", False),
    pytest.param("derl-td3", False, marks=pytest.mark.slow), pytest.param("derl-sac", True, marks=pytest.mark.slow),
], ids=["terminal-derl-td3", "discount-derl-sac", "discount-derl-td3", "terminal-derl-sac"])
def test_q_approaches_the_truth_on_probe_problems(name, terminal_probe):
    """The task learner always; the explore learner with rnd_coef 0 (with a bonus its truth moves)."""
    extra = {} if "td3" in name else {"init_temperature": 1e-4, "temperature_lr": 0.0}
    learner = make_learner(name, hidden_sizes=HIDDEN, lr=1e-3, gamma=0.5, tau=0.05, rnd_coef=0.0, **extra)
    state, batch = train_on_probe(learner, terminal_probe, 1500)
    base = td3 if name == "derl-td3" else sac
    truth = np.asarray(probe_truth(batch, terminal_probe))
    for s in (state.task, state.explore):
        q = nets.critic_values(base.critic_module(s.config), s.critic.params, batch.obs, batch.action, 0.0,
                               jax.random.PRNGKey(0))[:, 0]
        errors = np.mean(np.abs(np.asarray(q) - truth[None]), axis=1)
        assert np.all(errors < 0.15), errors
