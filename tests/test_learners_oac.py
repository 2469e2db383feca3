"""OAC (Ciosek et al., 2019): the shifted exploration action against its closed form with critics we
control, SAC's training untouched, sweeps over beta_UB, and Q on the probe problems."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import networks as nets, oac, sac
from boxd_mjx.agents.registry import make_learner
from comparison_helpers import (ACT, HIDDEN, JIT_OPTIONS, OBS, flat, init_state, jit, leaves_equal, make_batch,
                                probe_truth, train_on_probe)

W = np.array([[0.8, -0.3], [0.2, 0.5]])  # dQ_j/da for critics j = 0, 1
C = np.array([3.0, 1.0])  # Q_0 > Q_1 everywhere in [-1, 1]^2, so |Q_0 - Q_1| = Q_0 - Q_1
MEAN = np.array([0.4, -0.7])  # the policy's pre-tanh mean and log-std, the same for every observation
LOG_STD = np.array([-0.5, 0.3])


def linear_critics(params):
    """Q_j(s, a) = W_j . a + C_j: the first layer's unit 0 carries W_j . a + 10 (> 0, so ReLU passes it),
    the second copies it, the output subtracts the 10 back."""
    p = jax.tree.map(jnp.zeros_like, params)["params"]
    p = {k: dict(v) for k, v in p.items()}
    p["Dense_0"]["kernel"] = p["Dense_0"]["kernel"].at[:, OBS:, 0].set(W)
    p["Dense_0"]["bias"] = p["Dense_0"]["bias"].at[:, 0].set(10.0)
    p["Dense_1"]["kernel"] = p["Dense_1"]["kernel"].at[:, 0, 0].set(1.0)
    p["Dense_2"]["kernel"] = p["Dense_2"]["kernel"].at[:, 0, 0].set(1.0)
    p["Dense_2"]["bias"] = jnp.asarray(C - 10.0, jnp.float32)[:, None]
    return {"params": p}


def constant_policy(params):
    p = {k: dict(v) for k, v in jax.tree.map(jnp.zeros_like, params)["params"].items()}
    p["mean"]["bias"] = jnp.asarray(MEAN, jnp.float32)
    p["log_std"]["bias"] = jnp.asarray(LOG_STD, jnp.float32)
    return {"params": p}


def controlled_state(beta_ub, delta):
    _, state = init_state("oac", hidden_sizes=HIDDEN, oac_beta_ub=beta_ub, oac_delta=delta)
    s = state.sac
    s = s.replace(critic=s.critic.replace(params=linear_critics(s.critic.params)),
                  actor=s.actor.replace(params=constant_policy(s.actor.params)))
    return state.replace(sac=s)


@pytest.mark.parametrize("beta_ub, delta", [(4.66, 23.53), (0.0, 1.0), (6.0, 0.5)])
def test_shifted_action_matches_the_closed_form(beta_ub, delta):
    state = controlled_state(beta_ub, delta)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, OBS))
    q = jit(oac.upper_bound)(state, obs, jnp.tanh(jnp.asarray(MEAN, jnp.float32))[None].repeat(4, 0))
    a = np.tanh(MEAN)
    np.testing.assert_allclose(q, (W @ a + C).mean() + beta_ub * ((W[0] - W[1]) @ a + C[0] - C[1]) / 2, rtol=1e-5)

    # The closed form: dQ_UB/da = mean_j W_j + beta_UB (W_0 - W_1) / 2, times dtanh/du at the mean.
    grad = (W.mean(0) + beta_ub * (W[0] - W[1]) / 2) * (1 - np.tanh(MEAN) ** 2)
    variance = np.exp(2 * LOG_STD)
    shift = np.sqrt(2 * delta) * variance * grad / (np.sqrt(np.sum(grad**2 * variance)) + oac.SHIFT_EPS)
    exploration_mean, mean, log_std = jit(oac.shifted_mean)(state, obs)
    np.testing.assert_allclose(mean, np.broadcast_to(MEAN, (4, ACT)), rtol=1e-6)
    np.testing.assert_allclose(exploration_mean, np.broadcast_to(MEAN + shift, (4, ACT)), rtol=1e-5, atol=1e-6)
    # It sits on the KL ball's boundary, KL(N(mu_E, S) || N(mu_T, S)) = delta, and is the best linear step.
    kl = 0.5 * np.sum(shift**2 / variance)
    np.testing.assert_allclose(kl, delta, rtol=1e-4)
    np.testing.assert_allclose(grad @ shift, np.sqrt(2 * delta * np.sum(grad**2 * variance)), rtol=1e-4)

    # Acting samples around the shifted mean with the policy's std; evaluation is SAC's tanh(mean).
    key = jax.random.PRNGKey(2)
    action = jit(oac.act)(state, obs, key, False)
    expected, _ = nets.tanh_gaussian_sample(jnp.broadcast_to(MEAN + shift, (4, ACT)).astype(jnp.float32),
                                            jnp.broadcast_to(LOG_STD, (4, ACT)).astype(jnp.float32), key)
    np.testing.assert_allclose(action, expected, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(jit(oac.act)(state, obs, key, True), np.tanh(np.broadcast_to(MEAN, (4, ACT))), rtol=1e-6)
    single = jit(oac.act)(state, obs[0], key, False)
    assert single.shape == (ACT,)


def test_rows_get_their_own_shift():
    """Real random critics: each row's shift is the one computed from that row alone."""
    _, state = init_state("oac", hidden_sizes=HIDDEN)
    obs = jax.random.normal(jax.random.PRNGKey(3), (5, OBS))
    batched, _, _ = jit(oac.shifted_mean)(state, obs)
    for i in range(5):
        alone, _, _ = jit(oac.shifted_mean)(state, obs[i])
        np.testing.assert_allclose(batched[i], alone, rtol=1e-5, atol=1e-6)
    assert not np.allclose(batched[0], batched[1])


def test_training_is_sacs_update_bitwise():
    learner, state = init_state("oac", hidden_sizes=HIDDEN)
    batch = make_batch(jax.random.PRNGKey(1))
    new, metrics = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    sac_new, sac_metrics = jit(sac.update)(state.sac, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.sac, sac_new) and leaves_equal(metrics, sac_metrics)
    assert leaves_equal(new.hparams, state.hparams)  # the exploration rule's leaves never train
    # Its critic target is SAC's: min of the two target critics minus alpha log pi.
    target = jit(sac.critic_target)(state.sac, batch, jax.random.PRNGKey(4))
    assert target.shape == (8,) and np.all(np.isfinite(target))


def test_critic_loss_moves_only_critics_and_actor_loss_only_the_actor():
    learner, state = init_state("oac", hidden_sizes=HIDDEN, actor_lr=0.0, temperature_lr=0.0)
    batch = make_batch(jax.random.PRNGKey(1))
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.actor.params, state.actor.params) and not leaves_equal(new.critic.params, state.critic.params)
    learner, state = init_state("oac", hidden_sizes=HIDDEN, critic_lr=0.0, temperature_lr=0.0)
    new, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    assert leaves_equal(new.critic.params, state.critic.params) and not leaves_equal(new.actor.params, state.actor.params)


def test_jit_vmap_over_seeds_and_beta_ub():
    betas = [3.0, 4.66, 6.0]  # the paper's ablation and default
    learner = make_learner("oac", hidden_sizes=HIDDEN, oac_beta_ub=betas)
    batch = make_batch(jax.random.PRNGKey(1))

    def run(seed, config):
        init_key, update_key, act_key = jax.random.split(jax.random.PRNGKey(seed), 3)
        state = learner.init(init_key, OBS, ACT, config)
        state, _ = jax.lax.scan(lambda s, k: learner.update(s, batch, k), state, jax.random.split(update_key, 2))
        return state, learner.act(state, batch.obs, act_key, False), learner.act(state, batch.obs, act_key, True)

    program = jax.jit(jax.vmap(jax.vmap(run, in_axes=(0, None)), in_axes=(None, 0)), compiler_options=JIT_OPTIONS)
    state, explore_actions, eval_actions = program(jnp.arange(4), learner.config)
    assert explore_actions.shape == (3, 4, 8, ACT) and np.all(np.abs(explore_actions) <= 1.0)
    np.testing.assert_allclose(state.hparams.beta_ub[:, 0], betas, rtol=1e-6)
    params = np.asarray(jax.vmap(jax.vmap(lambda s: jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(s.sac.critic.params)])))(state))
    assert len({params[0, i].tobytes() for i in range(4)}) == 4  # seeds differ
    np.testing.assert_array_equal(params[0], params[2])  # beta_UB does not touch training
    np.testing.assert_array_equal(eval_actions[0], eval_actions[2])  # nor evaluation
    assert not np.allclose(explore_actions[0], explore_actions[2])  # only exploration


def test_bad_settings_name_the_valid_range():
    with pytest.raises(ValueError, match=r"oac: setting oac_beta_ub=-1.0 .*>= 0"):
        make_learner("oac", oac_beta_ub=-1.0)
    with pytest.raises(ValueError, match=r"oac: setting oac_delta=0.0 .*> 0"):
        make_learner("oac", oac_delta=0.0)
    with pytest.raises(ValueError, match=r"oac: setting num_critics=3 .*2"):
        make_learner("oac", num_critics=3)
    config = make_learner("oac").config
    assert (float(config.hparams.beta_ub), float(config.hparams.delta)) == (4.66, 23.53)
    assert config.sac.num_critics == 2 and config.sac.target_reduction is nets.target_min


@pytest.mark.parametrize("terminal_probe", [True, False], ids=["terminal", "discount"])
def test_q_approaches_the_truth_on_probe_problems(terminal_probe):
    learner = make_learner("oac", hidden_sizes=HIDDEN, lr=1e-3, gamma=0.5, tau=0.05, init_temperature=1e-4,
                           temperature_lr=0.0)
    state, batch = train_on_probe(learner, terminal_probe, 1500)
    q = nets.critic_values(sac.critic_module(state.sac.config), state.critic.params, batch.obs, batch.action, 0.0,
                           jax.random.PRNGKey(0))[:, 0]
    errors = np.mean(np.abs(np.asarray(q) - np.asarray(probe_truth(batch, terminal_probe))[None]), axis=1)
    assert np.all(errors < 0.15), errors


def test_entropy_target_is_the_official_codes_minus_the_action_count():
    """microsoft/oac-explore's SACTrainer targets -|A| (main.py passes no target_entropy); our SAC keeps -|A|/2."""
    _, state = init_state("oac", hidden_sizes=HIDDEN)
    assert float(sac.target_entropy(state.sac)) == -ACT
    _, sac_state = init_state("sac", hidden_sizes=HIDDEN)
    assert float(sac.target_entropy(sac_state)) == -ACT / 2
    _, given = init_state("oac", hidden_sizes=HIDDEN, target_entropy_per_action_dim=-0.25)
    assert float(sac.target_entropy(given.sac)) == -ACT / 4  # still a setting
