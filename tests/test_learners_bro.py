"""BRO (Nauman et al., 2024) and BOXD over it: the quantile loss on known distributions, targets with
critics we control, the dual actor's KL and adjustments, gradient ownership, resets, sweeps, probes.

Small networks (BroNet 16 wide, one residual block, 5 quantiles) keep compiles short; the paper's
sizes are checked by shape only (`jax.eval_shape`)."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
import scipy.optimize
import scipy.stats
from flax import struct

from boxd_mjx.agents import boxd, bro, networks as nets
from boxd_mjx.agents.registry import TRAINER_DEFAULTS, make_learner
from comparison_helpers import (ACT, BATCH, JIT_OPTIONS, OBS, constant_quantile_critics, flat, init_state, jit,
                                leaves_equal, make_batch, probe_truth, train_on_probe)

SMALL = {"critic_width": 16, "critic_blocks": 1, "actor_width": 16, "actor_blocks": 1, "num_quantiles": 5}


# --- the quantile loss ----------------------------------------------------------------------------


def test_quantile_huber_loss_on_hand_computed_cases():
    # quantiles (0, 1) at tau (1/4, 3/4) against one target 0.5: each |u| = 0.5, Huber 0.125, weight 1/4.
    loss = nets.quantile_huber_loss(jnp.array([[0.0, 1.0]]), jnp.array([[0.5]]))
    np.testing.assert_allclose(loss, 2 * 0.25 * 0.125, rtol=1e-6)
    # |u| = 3 > kappa: the linear branch, kappa (|u| - kappa / 2) = 2.5; u > 0 weighs tau = 1/2.
    np.testing.assert_allclose(nets.quantile_huber_loss(jnp.array([[0.0]]), jnp.array([[3.0]])), 0.5 * 2.5, rtol=1e-6)
    # Overestimating is weighed by 1 - tau: the lowest quantile (tau 1/4) above its target costs 3/4.
    np.testing.assert_allclose(nets.quantile_huber_loss(jnp.array([[1.0, 5.0]]), jnp.array([[0.0]])),
                               0.75 * 0.5 + 0.25 * 4.5, rtol=1e-6)
    np.testing.assert_allclose(nets.quantile_midpoints(4), [0.125, 0.375, 0.625, 0.875])


@pytest.mark.parametrize("kappa", [0.01, 1.0])
def test_minimising_the_quantile_loss_recovers_a_known_distributions_quantiles(kappa):
    """Free quantiles fitted by gradient descent to 4000 draws x of N(1, 2^2) land where the loss's
    derivative vanishes, solved here by root-finding on the same draws (u = x - theta, clip at kappa):
    tau E[clip(u) 1{u > 0}] + (1 - tau) E[clip(u) 1{u < 0}] = 0. With a small kappa that is the sample's
    tau-quantile, near 1 + 2 Phi^-1(tau); BRO's kappa = 1 pulls the outer ones towards the centre."""
    num_quantiles = 8
    samples = 1.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(0), (1, 4000))
    optimiser = optax.adam(optax.linear_schedule(0.05, 1e-4, 3000))

    def fit(quantiles, _):
        state, opt = quantiles
        grads = jax.grad(lambda q: nets.quantile_huber_loss(q[None], samples, kappa))(state)
        updates, opt = optimiser.update(grads, opt)
        return (optax.apply_updates(state, updates), opt), None

    start = jnp.zeros(num_quantiles)
    (fitted, _), _ = jax.lax.scan(fit, (start, optimiser.init(start)), None, length=3000)
    taus = np.asarray(nets.quantile_midpoints(num_quantiles))
    x = np.asarray(samples[0], np.float64)

    def stationary(theta, tau):
        u = np.clip(x - theta, -kappa, kappa)
        return tau * np.mean(u * (u > 0)) + (1 - tau) * np.mean(u * (u < 0))

    roots = [scipy.optimize.brentq(stationary, -10, 10, args=(tau,)) for tau in taus]
    np.testing.assert_allclose(fitted, roots, atol=0.02)
    if kappa < 0.1:
        np.testing.assert_allclose(fitted, 1.0 + 2.0 * scipy.stats.norm.ppf(taus), atol=0.1)
    else:
        assert abs(fitted[0] - 1.0) < abs(-2.068 - 1.0) - 0.1  # pulled in
    assert np.all(np.diff(np.asarray(fitted)) > 0)


# --- targets, objectives and the dual actor ------------------------------------------------------


@pytest.mark.parametrize("pessimism", [0.0, 1.0])
def test_critic_target_is_mean_minus_pessimism_spread_per_quantile_minus_entropy(pessimism):
    _, state = init_state("bro", gamma=0.9, init_temperature=0.7, pessimism=pessimism, **SMALL)
    values = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [3.0, 2.0, 1.0, 0.0, 9.0]])
    state = state.replace(target_critic_params=constant_quantile_critics(state.target_critic_params, values))
    batch = make_batch(jax.random.PRNGKey(1), terminated=[0, 1, 0, 0, 0, 0, 1, 0])
    key = jax.random.PRNGKey(2)
    target = jit(bro.critic_target)(state, batch, key)
    assert target.shape == (BATCH, 5)

    action_key, _ = jax.random.split(key)  # critic_target's documented key order
    mean, log_std = jit(bro.conservative_policy)(state, state.actor.params, batch.next_obs)
    _, log_prob = nets.tanh_gaussian_sample(mean, log_std, action_key)
    per_quantile = values.mean(0) - pessimism * np.abs(values[0] - values[1]) / 2  # BRO's two-critic form
    expected = (np.asarray(batch.reward)[:, None] + 0.9 * (1 - np.asarray(batch.terminated))[:, None]
                * (per_quantile[None] - 0.7 * np.asarray(log_prob)[:, None]))
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(target[1], np.full(5, batch.reward[1]))  # terminated: the reward alone


def test_critic_loss_is_the_sum_over_critics_of_the_quantile_loss():
    _, state = init_state("bro", **SMALL)
    values = np.array([[0.0, 1.0, 2.0, 3.0, 4.0], [1.0, 1.0, 1.0, 1.0, 1.0]])
    critic = constant_quantile_critics(state.critic.params, values)
    batch = make_batch(jax.random.PRNGKey(1))
    target = jax.random.normal(jax.random.PRNGKey(2), (BATCH, 5))
    loss, z = jit(bro.critic_loss)(critic, state, batch, target, jax.random.PRNGKey(3))
    np.testing.assert_allclose(z, np.broadcast_to(values[:, None], (2, BATCH, 5)), rtol=1e-6)
    expected = sum(nets.quantile_huber_loss(jnp.broadcast_to(v, (BATCH, 5)), target) for v in values)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_dual_actor_kl_counts_only_the_mean_shift_and_acting_rules():
    _, state = init_state("bro", **SMALL)
    obs = jax.random.normal(jax.random.PRNGKey(1), (BATCH, OBS))
    mean_o, log_std_o, mean_c, log_std_c = jit(bro.optimistic_policy)(
        state, state.optimistic_actor.params, state.actor.params, obs)
    np.testing.assert_allclose(jnp.exp(log_std_o), 0.75 * jnp.exp(log_std_c), rtol=1e-5)
    assert 0 < float(jnp.max(jnp.abs(mean_o - mean_c))) < 0.1  # the shift starts small (gain 0.01)
    _, kl = jit(bro.optimistic_actor_loss)(state.optimistic_actor.params, state.actor.params, state.critic.params,
                                           state, obs, jax.random.PRNGKey(2))
    np.testing.assert_allclose(kl, jnp.sum((mean_o - mean_c) ** 2 / (2 * jnp.exp(2 * log_std_c)), -1), rtol=1e-3,
                               atol=1e-6)  # the log and the std terms cancel in float32
    key = jax.random.PRNGKey(3)
    np.testing.assert_allclose(jit(bro.act)(state, obs, key, True), jnp.tanh(mean_c), rtol=1e-6)
    sample, _ = nets.tanh_gaussian_sample(mean_o, log_std_o, key)
    np.testing.assert_allclose(jit(bro.act)(state, obs, key, False), sample, rtol=1e-5, atol=1e-6)


def test_adjustment_round_trips_and_moves_against_the_kl_error():
    for value in (1.0, 0.25, 3e-5 * 10, 1000.0):
        np.testing.assert_allclose(bro.adjustment(bro.adjustment_raw(jnp.float32(value))), value, rtol=1e-4)
    raw = bro.adjustment_raw(jnp.float32(1.0))
    # KL above target: optimism falls (grad > 0), the KL weight rises (grad < 0); below: the reverse.
    assert jax.grad(bro.optimism_loss)(raw, 0.2, 0.05, 0.0) > 0 and jax.grad(bro.regularizer_loss)(raw, 0.2, 0.05) < 0
    assert jax.grad(bro.optimism_loss)(raw, 0.01, 0.05, 0.0) < 0 and jax.grad(bro.regularizer_loss)(raw, 0.01, 0.05) > 0
    for kl_target, sign in ((1e-9, -1), (1e9, +1)):  # every KL is above / below these
        learner, state = init_state("bro", kl_target=kl_target, adjustment_lr=1e-2, **SMALL)
        new, metrics = jit(learner.update)(state, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
        assert np.sign(bro.adjustment(new.optimism.params) - 1.0) == sign
        assert np.sign(bro.adjustment(new.regularizer.params) - 0.25) == -sign
    assert float(metrics["bro/optimism"]) == pytest.approx(1.0, rel=1e-4)  # the value this step used


def test_spread_is_the_population_std_with_gradient_zero_where_the_critics_agree_exactly():
    # Columns 0 and 2 tie exactly across the critics, column 1 does not; two critics, then three.
    for rows in ([[1.0, 2.0, -3.0], [1.0, 2.5, -3.0]], [[1.0, 2.0, -3.0], [1.0, 2.5, -3.0], [1.0, 0.0, -3.0]]):
        z = jnp.asarray(rows, jnp.float32)
        np.testing.assert_allclose(bro.critic_spread(z), np.std(rows, axis=0), rtol=1e-6)
        grad = jax.grad(lambda x: jnp.sum(bro.mean_plus_spread(x, 0.7)))(z)
        np.testing.assert_allclose(grad[:, [0, 2]], 1.0 / len(rows), rtol=1e-6)  # the mean's alone, not 0/0
        np.testing.assert_allclose(grad[:, 1], jax.grad(lambda x: jnp.sum(jnp.mean(x, 0) + 0.7 * jnp.std(x, 0)))(z)[:, 1],
                                   rtol=1e-6)  # jnp.std's where they differ
    np.testing.assert_allclose(bro.critic_spread(jnp.array([[1.0], [2.5]])), [0.75])  # BRO's |Z1 - Z2| / 2


@pytest.mark.parametrize("name, settings", [("bro", SMALL), ("top", {"hidden_sizes": (16, 16), "num_quantiles": 5})])
def test_an_update_whose_critics_agree_exactly_stays_finite(name, settings):
    # Both critics set to the first one's parameters: Z ties at every entry, as one tie did by chance
    # every few hundred updates on cartpole, which made the actors' gradients NaN through jnp.std.
    learner, state = init_state(name, **settings)
    same = lambda tree: jax.tree.map(lambda x: jnp.broadcast_to(x[:1], x.shape), tree)
    state = state.replace(critic=state.critic.replace(params=same(state.critic.params)),
                          target_critic_params=same(state.target_critic_params))
    new, metrics = jit(learner.update)(state, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(new) if jnp.issubdtype(x.dtype, jnp.floating))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert not leaves_equal(new.actor.params, state.actor.params)


# --- gradients and optimisers ---------------------------------------------------------------------


def test_each_loss_differentiates_only_its_own_parameters():
    _, state = init_state("bro", **SMALL)
    batch = make_batch(jax.random.PRNGKey(1))
    keys = jax.random.split(jax.random.PRNGKey(2), 4)
    everything = (state.actor.params, state.optimistic_actor.params, state.critic.params, state.target_critic_params,
                  state.log_temperature.params)

    def with_params(actor, shift, critic, target_critic, log_alpha):
        return state.replace(actor=state.actor.replace(params=actor),
                             optimistic_actor=state.optimistic_actor.replace(params=shift),
                             critic=state.critic.replace(params=critic), target_critic_params=target_critic,
                             log_temperature=state.log_temperature.replace(params=log_alpha))

    def critic_objective(*params):
        s = with_params(*params)
        return bro.critic_loss(s.critic.params, s, batch, bro.critic_target(s, batch, keys[0]), keys[1])[0]

    def actor_objective(*params):
        s = with_params(*params)
        return bro.actor_loss(s.actor.params, jax.lax.stop_gradient(s.critic.params), s, batch.obs, keys[2])[0]

    def optimistic_objective(*params):
        s = with_params(*params)
        return bro.optimistic_actor_loss(s.optimistic_actor.params, s.actor.params,
                                         jax.lax.stop_gradient(s.critic.params), s, batch.obs, keys[3])[0]

    def norms(objective):
        grads = jax.jit(jax.grad(objective, argnums=tuple(range(5))), compiler_options=JIT_OPTIONS)(*everything)
        return [float(np.abs(flat(g)).max()) for g in grads]

    actor_g, shift_g, critic_g, target_g, alpha_g = norms(critic_objective)
    assert critic_g > 0 and actor_g == shift_g == target_g == alpha_g == 0
    actor_g, shift_g, critic_g, target_g, alpha_g = norms(actor_objective)
    assert actor_g > 0 and shift_g == critic_g == target_g == alpha_g == 0
    actor_g, shift_g, critic_g, target_g, alpha_g = norms(optimistic_objective)
    assert shift_g > 0 and actor_g == critic_g == target_g == alpha_g == 0  # pi_c is held constant


def test_optimisers_move_only_their_own_parameters_and_adamw_decays():
    batch = make_batch(jax.random.PRNGKey(1))
    learner, state = init_state("bro", critic_lr=0.0, **SMALL)
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.critic.params, state.critic.params)
    assert not leaves_equal(new.actor.params, state.actor.params)
    assert not leaves_equal(new.optimistic_actor.params, state.optimistic_actor.params)
    learner, state = init_state("bro", actor_lr=0.0, **SMALL)
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.actor.params, state.actor.params)
    assert leaves_equal(new.optimistic_actor.params, state.optimistic_actor.params)
    assert not leaves_equal(new.critic.params, state.critic.params)
    # AdamW: with zero gradients the parameters still shrink by lr * weight_decay.
    zero = jax.tree.map(jnp.zeros_like, state.critic.params)
    decayed = nets.adamw_step(state.critic, zero, 0.1, 0.01)
    for before, after in zip(jax.tree.leaves(state.critic.params), jax.tree.leaves(decayed.params)):
        np.testing.assert_allclose(after, before * (1 - 0.1 * 0.01), rtol=1e-6)


# --- resets ---------------------------------------------------------------------------------------


def test_scheduled_reset_restores_the_initial_state_with_no_stale_optimiser_moments():
    learner, state = init_state("bro", **SMALL)
    init_key = jax.random.PRNGKey(0)  # init_state's key
    update = jit(learner.update)
    trained = state
    for i in range(3):
        trained, _ = update(trained, make_batch(jax.random.PRNGKey(10 + i)), jax.random.PRNGKey(20 + i))
    moments = [trained.critic.opt_state.mu, trained.actor.opt_state.nu, trained.log_temperature.opt_state.mu]
    assert all(float(np.abs(flat(m)).max()) > 0 for m in moments)
    assert np.array_equal(state.init_key, init_key)
    before_update = jit(learner.before_update)
    for reset_step in bro.RESET_STEPS[:2]:  # BRO's env step (1-based) is the 0-based step before it
        again = before_update(trained, reset_step - 1)
        assert leaves_equal(again, state)  # parameters, targets, every moment and count, step 0
    for step in (0, bro.RESET_STEPS[0] - 2, bro.RESET_STEPS[0], 3_000_000):
        assert leaves_equal(before_update(trained, step), trained)
    # BRO has no bandit to observe; without resets it has no hook at all.
    assert learner.observe is None and make_learner("bro", bro_resets=False, **SMALL).before_update is None
    for name in ("sac", "boxd-td3", "derl-sac", "oac"):
        assert make_learner(name).observe is None and make_learner(name).before_update is None


@pytest.mark.slow  # the fast e2e run in tests/test_trainer_comparisons.py resets under the seeds' vmap
def test_reset_under_vmap_over_seeds_with_one_shared_step():
    learner = make_learner("bro", **SMALL)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    batch = make_batch(jax.random.PRNGKey(1))

    def run(step):
        states = jax.vmap(learner.init, (0, None, None, None))(keys, OBS, ACT, learner.config)
        trained, _ = jax.vmap(lambda s, k: learner.update(s, batch, k))(states, keys)
        return states, jax.vmap(learner.before_update, (0, None))(trained, step), trained

    program = jax.jit(run, compiler_options=JIT_OPTIONS)
    fresh, reset, _ = program(jnp.int32(bro.RESET_STEPS[0] - 1))
    assert leaves_equal(fresh, reset)
    _, kept, trained = program(jnp.int32(7))
    assert leaves_equal(kept, trained)


# --- the paper's sizes, the registry --------------------------------------------------------------


def test_default_networks_are_brobet_sized_and_the_settings_are_bros():
    learner = make_learner("bro")
    shapes = jax.eval_shape(lambda key: learner.init(key, 17, 6, learner.config), jax.random.PRNGKey(0))
    critic = shapes.critic.params["params"]
    assert [k for k in critic if k.startswith("LayerNorm")] == [f"LayerNorm_{i}" for i in range(5)]  # 1 + 2 blocks
    assert critic["Dense_0"]["kernel"].shape == (2, 23, 512) and critic["Dense_5"]["kernel"].shape == (2, 512, 100)
    actor = shapes.actor.params["params"]
    assert actor["Dense_0"]["kernel"].shape == (17, 256) and actor["Dense_2"]["kernel"].shape == (256, 256)
    shift = shapes.optimistic_actor.params["params"]
    assert shift["Dense_0"]["kernel"].shape == (23, 256) and "bias" not in shift["Dense_3"]
    hp = learner.config.hparams
    assert (float(hp.kl_target), float(hp.std_multiplier), float(hp.pessimism), float(hp.weight_decay)) == (
        pytest.approx(0.05), 0.75, 0.0, pytest.approx(1e-4))
    assert learner.config.reset_steps == bro.RESET_STEPS and TRAINER_DEFAULTS["bro"] == {"batch_size": 128}


@pytest.mark.parametrize("name, settings, words", [
    ("bro", {"critic_width": 0}, ["critic_width=0", "integer >= 1"]),
    ("bro", {"num_quantiles": 2.5}, ["num_quantiles=2.5", "integer"]),
    ("bro", {"kl_target": 0.0}, ["kl_target=0.0", "> 0"]),
    ("bro", {"init_optimism": 2000.0}, ["init_optimism=2000.0", "(e^-10, e^7.5)"]),
    ("bro", {"bro_resets": "yes"}, ["bro_resets='yes'", "True or False"]),
    ("bro", {"hidden_sizes": (64, 32)}, ["hidden_sizes=(64, 32)", "one width", "critic 512 wide with 2 blocks",
                                          "actor 256 wide with 1 block"]),
    ("bro-boxd", {"hidden_sizes": (64,), "actor_width": 8}, ["hidden_sizes or actor_width, not both"]),
    ("bro", {"hidden_sizes": (0,)}, ["hidden_sizes=(0,)", "positive integers"]),
    ("bro-boxd", {"boxd_fuse": True}, ["unknown setting 'boxd_fuse'"]),
    ("bro-boxd", {"boxd_k": 0}, ["boxd_k=0", "integer >= 1"]),
])
def test_bad_settings_raise_a_clear_error(name, settings, words):
    with pytest.raises(ValueError) as error:
        make_learner(name, **settings)
    for word in words:
        assert word in str(error.value), (word, str(error.value))


# --- BOXD over BRO --------------------------------------------------------------------------------


def test_bro_boxd_is_boxds_combinator_over_bro_through_the_target_hook():
    learner, state = init_state("bro-boxd", dropout=0.2, gamma=0.9, init_temperature=1e-8, boxd_n=3, **SMALL)
    init, update, act = boxd._dual_functions(bro, False)  # as make_boxd calls it
    assert (learner.init, learner.update, learner.act) == (init, update, act) and learner.dual
    config = learner.config
    assert config.task.droq and config.explore.droq and config.task.target_reduction is None
    assert config.explore.target_reduction is boxd.target_max_of_means and config.explore.target_samples == 2
    assert config.explore.num_critics == 3 and config.task.num_critics == 2

    batch = make_batch(jax.random.PRNGKey(1))
    values = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [3.0, 2.0, 1.0, 0.0, 9.0], [0.0, 0.0, 5.0, 0.0, 0.0]])
    explore = state.explore.replace(
        target_critic_params=constant_quantile_critics(state.explore.target_critic_params, values))
    task = state.task.replace(target_critic_params=constant_quantile_critics(state.task.target_critic_params, values[:2]))
    target = jit(bro.critic_target)
    np.testing.assert_allclose((target(explore, batch, jax.random.PRNGKey(2)) - batch.reward[:, None]) / 0.9,
                               np.broadcast_to(values.max(0), (BATCH, 5)), atol=1e-4)  # max_j per quantile
    np.testing.assert_allclose((target(task, batch, jax.random.PRNGKey(2)) - batch.reward[:, None]) / 0.9,
                               np.broadcast_to(values[:2].mean(0), (BATCH, 5)), atol=1e-4)  # BRO's, pessimism 0

    # Dual acting picks per row; both learners reset together.
    obs = jax.random.normal(jax.random.PRNGKey(3), (4, OBS))
    rows = jnp.array([True, False, True, False])
    mixed = jit(learner.act)(state, obs, jax.random.PRNGKey(4), True, rows)
    np.testing.assert_allclose(mixed[1], jit(bro.act)(state.task, obs, jax.random.PRNGKey(0), True)[1], rtol=1e-6)
    np.testing.assert_allclose(mixed[0], jit(bro.act)(state.explore, obs, jax.random.PRNGKey(0), True)[0], rtol=1e-6)
    # The update's metrics name both members (its shapes suffice: BRO's update is compiled in the tests above).
    metrics = jax.eval_shape(learner.update, state, batch, jax.random.PRNGKey(5))[1]
    assert "explore/critic/loss" in metrics and "boxd/target_gap" in metrics
    # Every float of both members moved (networks, targets, moments, temperatures), as by training:
    # the scheduled reset restores all of them.
    def move(member):
        trained = {f: jax.tree.map(lambda x: x + 1, getattr(member, f)) for f in (
            "actor", "optimistic_actor", "critic", "target_critic_params", "log_temperature", "optimism", "regularizer")}
        return member.replace(step=member.step + 48, **trained)

    moved = state.replace(task=move(state.task), explore=move(state.explore))
    assert not leaves_equal(moved.task, state.task) and not leaves_equal(moved.explore, state.explore)
    assert learner.observe is None
    reset = jit(learner.before_update)(moved, bro.RESET_STEPS[0] - 1)
    assert leaves_equal(reset, state)


# --- sweeps and learning --------------------------------------------------------------------------


@pytest.mark.slow  # a sweep of a leaf, as tested fast for OAC's beta_ub
def test_jit_vmap_over_seeds_and_kl_target():
    learner = make_learner("bro", kl_target=[1e-9, 1e9], **SMALL)  # every KL is above / below
    batch = make_batch(jax.random.PRNGKey(1))

    def run(seed, config):
        init_key, update_key = jax.random.split(jax.random.PRNGKey(seed))
        state = learner.init(init_key, OBS, ACT, config)
        return jax.lax.scan(lambda s, k: learner.update(s, batch, k), state, jax.random.split(update_key, 3))

    program = jax.jit(jax.vmap(jax.vmap(run, in_axes=(0, None)), in_axes=(None, 0)), compiler_options=JIT_OPTIONS)
    state, metrics = program(jnp.arange(3), learner.config)
    assert all(np.all(np.isfinite(m)) for m in metrics.values())
    critic = np.asarray(jax.vmap(jax.vmap(lambda s: jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(s.critic.params)])))(state))
    assert len({critic[0, i].tobytes() for i in range(3)}) == 3
    # The KL target steers the adjustments: optimism falls under the tight one and rises under the loose one.
    optimism = np.asarray(metrics["bro/optimism"][:, :, -1])
    assert np.all(optimism[0] < 1.0) and np.all(optimism[1] > 1.0)


# bro-boxd's probes compile two learners each (its combinator test stays fast).
@pytest.mark.parametrize("name", ["bro", pytest.param("bro-boxd", marks=pytest.mark.slow)])
@pytest.mark.parametrize("terminal_probe", [True, False], ids=["terminal", "discount"])
def test_q_approaches_the_truth_on_probe_problems(name, terminal_probe):
    learner = make_learner(name, lr=1e-3, gamma=0.5, tau=0.05, init_temperature=1e-4, temperature_lr=0.0, **SMALL)
    state, batch = train_on_probe(learner, terminal_probe, 1500)
    truth = np.asarray(probe_truth(batch, terminal_probe))
    for s in ([state.task, state.explore] if learner.dual else [state]):
        z = nets.critic_values(bro.critic_module(s.config), s.critic.params, batch.obs, batch.action,
                               s.config.hparams.dropout_rate, jax.random.PRNGKey(0))[:, 0]
        errors = np.mean(np.abs(np.mean(np.asarray(z), axis=-1) - truth[None]), axis=1)
        assert np.all(errors < 0.15), errors


def test_the_trainer_resets_healthy_seeds_only_and_passes_the_state_through_between_resets():
    """`step.before_update` over two seeds, the second frozen: at BRO's reset step only the first is
    re-initialised, at other steps both come back as they were; and the reset branch's other side
    copies none of the state (a select after the branch would make XLA copy it every step)."""
    from benchmarks.hlo_copies import copies
    from boxd_mjx.training import step as step_lib

    @struct.dataclass
    class Seeds:  # the fields of the trainer's SeedState that the hook reads
        learner: object
        failed_step: jax.Array

    learner = make_learner("bro", **SMALL)
    keys = jax.random.split(jax.random.PRNGKey(0), 2)
    fresh = jax.vmap(learner.init, (0, None, None, None))(keys, OBS, ACT, learner.config)
    trained, _ = jax.vmap(lambda s, k: learner.update(s, make_batch(jax.random.PRNGKey(1)), k))(fresh, keys)
    failed_step = jnp.array([-1, 7], jnp.int32)  # the second seed frozen
    hook = jax.jit(lambda s, t: step_lib.before_update(learner, Seeds(s, failed_step), t).learner, donate_argnums=0)
    row = lambda tree, i: jax.tree.map(lambda x: x[i], tree)
    close = lambda a, b: all(np.allclose(x, y, rtol=1e-5, atol=1e-6) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    reset = hook(jax.tree.map(jnp.copy, trained), bro.RESET_STEPS[0] - 1)
    assert not close(row(trained, 0), row(fresh, 0))
    assert close(row(reset, 0), row(fresh, 0)) and leaves_equal(row(reset, 1), row(trained, 1))  # init's QR: rounding
    assert leaves_equal(hook(jax.tree.map(jnp.copy, trained), 0), trained)
    hlo = hook.lower(trained, 0).compile().as_text()
    passed = [t for t in copies(hlo)["top"] if t["cond_branch"] == "false"]
    assert hlo.count(" conditional(") == 1 and not passed, passed
