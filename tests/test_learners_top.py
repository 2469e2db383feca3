"""TOP-like (paper App. C): BRO's code with plain MLPs and TOP's bandit over the optimism arms {-1, 0}, or
(top_bandit=False) BRO's fixed beta: the bandit on hand-computed feedback, its choice of the better arm,
its place in the target, the fixed beta's, the end-of-episode hook under jit(vmap), probes."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx.agents import bandit, bro, networks as nets
from boxd_mjx.agents.registry import TRAINER_DEFAULTS, make_learner
from boxd_mjx.training.state import StepOutcome
from comparison_helpers import (ACT, BATCH, JIT_OPTIONS, OBS, constant_quantile_critics, init_state, jit, leaves_equal,
                                make_batch, outcome, probe_truth, train_on_probe)

SMALL = {"hidden_sizes": (16, 16), "num_quantiles": 5}
FIXED = {"top_bandit": False}
end_episode = jit(bandit.end_episode)


def test_bandit_update_on_hand_computed_feedback():
    state = bandit.init(jax.random.PRNGKey(0), 2).replace(arm=jnp.int32(0))
    # Episode 1, return 5: feedback 5 - 0 is the window's only entry, so it normalises to 0: w unchanged.
    state = end_episode(state, 5.0, True, jax.random.PRNGKey(1), 0.1, 0.9)
    np.testing.assert_array_equal(state.weights, [0.0, 0.0])
    assert float(state.previous_return) == 5.0 and int(state.filled) == 1
    # Episode 2 on arm 1, return 2: feedback -3; window (5, -3): mean 1, std 4, so -1; w_1 = 0.9 * 0 + 0.1 * -1 / e^0.
    state = end_episode(state.replace(arm=jnp.int32(1)), 2.0, True, jax.random.PRNGKey(2), 0.1, 0.9)
    np.testing.assert_allclose(state.weights, [0.0, -0.1], rtol=1e-6)
    # Episode 3 on arm 1, return 2: feedback 0; window (5, -3, 0): mean 2/3, std sqrt(98/9) / sqrt(3)...
    window = np.array([5.0, -3.0, 0.0])
    normalised = (0.0 - window.mean()) / window.std()
    decayed = -0.1 * 0.9
    state = end_episode(state.replace(arm=jnp.int32(1)), 2.0, True, jax.random.PRNGKey(3), 0.1, 0.9)
    np.testing.assert_allclose(state.weights, [0.0, decayed + 0.1 * normalised / np.exp(decayed)], rtol=1e-5)
    # Not ended: bitwise unchanged, arm included.
    assert leaves_equal(end_episode(state, 100.0, False, jax.random.PRNGKey(4), 0.1, 0.9), state)
    # A constant window (std 0) gives feedback 0 rather than NaN.
    flat_state = bandit.init(jax.random.PRNGKey(0), 2)
    for i in range(3):
        flat_state = end_episode(flat_state, 0.0, True, jax.random.PRNGKey(i), 0.1, 0.9)
    assert np.all(np.isfinite(flat_state.weights))


@pytest.mark.parametrize("better", [0, 1])
def test_bandit_picks_the_arm_with_the_higher_feedback(better):
    """Episode returns 10 on the better arm and 0 on the other (plus noise): switching to the better arm
    is rewarded, away from it punished, so its probability grows; 300 episodes per seed, 8 seeds."""

    def episodes(key):
        init_key, run_key = jax.random.split(key)
        state = bandit.init(init_key, 2)

        def episode(state, key):
            noise_key, next_key = jax.random.split(key)
            episode_return = jnp.where(state.arm == better, 10.0, 0.0) + jax.random.normal(noise_key)
            return bandit.end_episode(state, episode_return, True, next_key, bandit.LR, bandit.DECAY), state.arm

        return jax.lax.scan(episode, state, jax.random.split(run_key, 300))

    state, arms = jax.jit(jax.vmap(episodes), compiler_options=JIT_OPTIONS)(jax.random.split(jax.random.PRNGKey(7), 8))
    probabilities = np.asarray(jax.vmap(bandit.probabilities)(state))
    assert np.all(probabilities[:, better] > 0.7), probabilities
    assert np.mean(np.asarray(arms)[:, -100:] == better) > 0.75
    assert len({tuple(a) for a in np.asarray(arms)}) == 8  # each seed its own bandit


def test_the_arm_of_the_episode_sets_the_targets_optimism():
    _, state = init_state("top", gamma=0.5, init_temperature=1e-8, **SMALL)
    values = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [3.0, 2.0, 1.0, 0.0, 9.0]])
    state = state.replace(target_critic_params=constant_quantile_critics(state.target_critic_params, values))
    batch = make_batch(jax.random.PRNGKey(1))
    spread = np.abs(values[0] - values[1]) / 2
    for arm, beta in enumerate(bandit.ARMS):  # arm 0: beta -1 (the min, per quantile); arm 1: beta 0 (the mean)
        armed = state.replace(bandit=state.bandit.replace(arm=jnp.int32(arm)))
        assert float(bro.pessimism(armed)) == -beta
        target = jit(bro.critic_target)(armed, batch, jax.random.PRNGKey(2))
        np.testing.assert_allclose((target - batch.reward[:, None]) / 0.5,
                                   np.broadcast_to(values.mean(0) + beta * spread, (BATCH, 5)), atol=1e-4)


def test_top_is_bro_with_plain_mlps_and_the_bandit_or_a_fixed_beta():
    learner = make_learner("top")
    config = learner.config
    assert not config.residual and config.critic_hidden_sizes == (256, 256) and config.actor_hidden_sizes == (256, 256)
    assert config.bandit_arms == (-1.0, 0.0) and config.num_quantiles == 100 and config.reset_steps == bro.RESET_STEPS
    assert learner.observe is bro.observe and learner.before_update is bro.before_update
    assert TRAINER_DEFAULTS["top"] == {"batch_size": 256}
    assert make_learner("bro").config.bandit_arms == ()  # BRO's pessimism is a fixed 0
    unreset = make_learner("top", bro_resets=False)
    assert unreset.observe is bro.observe and unreset.before_update is None  # the bandit still learns
    fixed = make_learner("top", **FIXED)
    assert fixed.config.bandit_arms == () and float(fixed.config.hparams.pessimism) == 0.0  # BRO's: beta = 0
    assert fixed.observe is None and fixed.before_update is bro.before_update  # no bandit; BRO's resets
    bare = make_learner("top", bro_resets=False, **FIXED)
    assert bare.observe is None and bare.before_update is None  # no bandit, no resets: nothing per step
    shapes = jax.eval_shape(lambda key: learner.init(key, 17, 6, config), jax.random.PRNGKey(0))
    assert not any(k.startswith("LayerNorm") for k in shapes.critic.params["params"])
    assert jax.eval_shape(lambda key: fixed.init(key, 17, 6, fixed.config), jax.random.PRNGKey(0)).bandit is None
    with pytest.raises(ValueError, match=r"top: setting bandit_decay=1.5 .*\[0, 1\]"):
        make_learner("top", bandit_decay=1.5)
    with pytest.raises(ValueError, match="top: setting pessimism=1.0 .*with top_bandit=True"):
        make_learner("top", pessimism=1.0)
    with pytest.raises(ValueError, match="top: setting top_bandit='yes' .*True or False"):
        make_learner("top", top_bandit="yes")


def test_a_fixed_beta_sets_the_targets_optimism():
    """Without the bandit, beta = -pessimism in the quantile target, as in BRO's code."""
    values = np.array([[1.0, 2.0, 3.0, 4.0, 5.0], [3.0, 2.0, 1.0, 0.0, 9.0]])
    spread = np.abs(values[0] - values[1]) / 2
    batch = make_batch(jax.random.PRNGKey(1))
    for pessimism in (0.0, 1.0):
        _, state = init_state("top", gamma=0.5, init_temperature=1e-8, pessimism=pessimism, **SMALL, **FIXED)
        state = state.replace(target_critic_params=constant_quantile_critics(state.target_critic_params, values))
        assert state.bandit is None and float(bro.pessimism(state)) == pessimism
        target = jit(bro.critic_target)(state, batch, jax.random.PRNGKey(2))
        np.testing.assert_allclose((target - batch.reward[:, None]) / 0.5,
                                   np.broadcast_to(values.mean(0) - pessimism * spread, (BATCH, 5)), atol=1e-4)


def test_reset_keeps_the_bandit():
    learner, state = init_state("top", **SMALL)
    trained = jit(learner.observe)(state, outcome(0, done=True, episode_return=3.0, key=5))
    assert not leaves_equal(trained.bandit, state.bandit)
    trained, _ = jit(learner.update)(trained, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2))
    reset = jit(learner.before_update)(trained, bro.RESET_STEPS[0] - 1)
    assert leaves_equal(reset.bandit, trained.bandit)
    assert leaves_equal(reset.replace(bandit=state.bandit), state)


@pytest.mark.slow  # the hook under vmap also runs in the fast e2e run of tests/test_trainer_comparisons.py
def test_jit_vmap_over_seeds_and_bandit_lr_with_the_episode_hook():
    """Per seed: 6 episodes of 2 steps, each step an update, the hook every step (ended on the second)."""
    learner = make_learner("top", bandit_lr=[0.1, 1.0], **SMALL)
    batch = make_batch(jax.random.PRNGKey(1))

    def run(seed, config):
        init_key, run_key = jax.random.split(jax.random.PRNGKey(seed))
        state = learner.init(init_key, OBS, ACT, config)

        def step(carry, t):
            state, episode_return = carry
            update_key, hook_key = jax.random.split(jax.random.fold_in(run_key, t))
            state, metrics = learner.update(state, batch, update_key)
            episode_return = episode_return + jnp.where(state.bandit.arm == 1, 5.0, 0.0)
            ended = t % 2 == 1
            state = learner.observe(state, StepOutcome(transition=None, episode_done=ended, episode_return=episode_return,
                                                       step=t, learning=jnp.asarray(True), key=hook_key))
            return (state, jnp.where(ended, 0.0, episode_return)), metrics["bro/pessimism"]

        (state, _), pessimism = jax.lax.scan(step, (state, jnp.float32(0.0)), jnp.arange(12))
        return state, pessimism

    program = jax.jit(jax.vmap(jax.vmap(run, in_axes=(0, None)), in_axes=(None, 0)), compiler_options=JIT_OPTIONS)
    state, pessimism = program(jnp.arange(4), learner.config)
    assert set(np.unique(np.asarray(pessimism))) <= {0.0, 1.0}
    assert np.all(np.asarray(pessimism)[..., ::2] == np.asarray(pessimism)[..., 1::2])  # one arm per episode
    weights = np.asarray(state.bandit.weights)
    assert weights.shape == (2, 4, 2) and not np.allclose(weights[0], weights[1])  # bandit_lr mattered
    np.testing.assert_allclose(state.config.hparams.bandit_lr[:, 0], [0.1, 1.0], rtol=1e-6)


@pytest.mark.parametrize("top_bandit", [True, False], ids=["bandit", "fixed-beta"])
@pytest.mark.parametrize("terminal_probe", [True, False], ids=["terminal", "discount"])
def test_q_approaches_the_truth_on_probe_problems(terminal_probe, top_bandit):
    learner = make_learner("top", lr=1e-3, gamma=0.5, tau=0.05, init_temperature=1e-4, temperature_lr=0.0,
                           top_bandit=top_bandit, **SMALL)
    state, batch = train_on_probe(learner, terminal_probe, 1500)
    z = nets.critic_values(bro.critic_module(state.config), state.critic.params, batch.obs, batch.action, 0.0,
                           jax.random.PRNGKey(0))[:, 0]
    errors = np.mean(np.abs(np.mean(np.asarray(z), axis=-1) - np.asarray(probe_truth(batch, terminal_probe))[None]), 1)
    assert np.all(errors < 0.15), errors
