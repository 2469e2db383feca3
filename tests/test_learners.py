"""Learner targets on hand-computed cases, gradient ownership, target/delay/temperature mechanics, seeds.

Critics whose outputs we control: zero every weight of a critic ensemble and set member j's final bias
to c_j, so Q_j(s, a) = c_j for every input (a DroQ LayerNorm of a zero vector is zero too). Tiny
networks and batches keep the file fast on the CPU, and every function is jitted once per static
config: settings that are hyperparameter leaves (gamma, lr, tau, ...) reuse the compiled program.
Keys are raw `PRNGKey`s, as the trainer passes them. Where a test recomputes an inner value, it splits
the key in the order the function's docstring states.
"""
from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.stats

from boxd_mjx.agents import boxd, networks as nets, redq, sac, td3
from boxd_mjx.agents.registry import LEARNERS, make_learner
from boxd_mjx.agents.types import Batch
import xla_codegen

# test_learners_learning.py uses the same shapes, so one pytest process compiles each update once.
OBS, ACT, HIDDEN, BATCH = 3, 2, (16, 16), 8
# No LLVM optimisation (tests/xla_codegen.py), which cuts CPU compile time severalfold here.
JIT_OPTIONS = xla_codegen.JIT_OPTIONS


def make_batch(key, size=BATCH, terminated=None):
    obs_key, action_key, reward_key, next_key = jax.random.split(key, 4)
    if terminated is None:
        terminated = jnp.zeros(size)
    return Batch(
        obs=jax.random.normal(obs_key, (size, OBS)),
        action=jax.random.uniform(action_key, (size, ACT), minval=-1.0, maxval=1.0),
        reward=jax.random.normal(reward_key, (size,)),
        next_obs=jax.random.normal(next_key, (size, OBS)),
        terminated=jnp.asarray(terminated, jnp.float32),
    )


def constant_critics(params, values):
    """Critic-ensemble params for which member j outputs values[j] everywhere."""
    zeroed = jax.tree.map(jnp.zeros_like, params)
    inner = dict(zeroed["params"])
    final = f"Dense_{len(HIDDEN)}"
    inner[final] = dict(inner[final], bias=jnp.asarray(values, jnp.float32)[:, None])
    return {"params": inner}


@functools.cache
def jit(fn, static_argnums=()):
    """One jitted wrapper per function: settings that are leaves (gamma, lr, ...) never recompile."""
    return jax.jit(fn, static_argnums=static_argnums, compiler_options=JIT_OPTIONS)


def init_state(name, key=0, **settings):
    learner = make_learner(name, hidden_sizes=HIDDEN, **settings)
    return learner, jit(learner.init, (1, 2))(jax.random.PRNGKey(key), OBS, ACT, learner.config)


def values_of(fn, *args):
    return jit(fn)(*args)


critic_values = jit(nets.critic_values, (0, 6))


def leaves_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def flat(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree.leaves(tree)])


# --- targets --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["td3", "boxd-td3"])
def test_td3_target_is_min_and_terminal_does_not_bootstrap(name):
    _, state = init_state(name, gamma=0.9)
    task = state.task if name.startswith("boxd") else state
    task = task.replace(target_critic_params=constant_critics(task.target_critic_params, [3.0, 5.0]))
    batch = make_batch(jax.random.PRNGKey(1), terminated=[0, 1, 0, 1, 0, 0, 0, 1])
    target = values_of(td3.critic_target, task, batch, jax.random.PRNGKey(2))
    expected = batch.reward + 0.9 * (1.0 - batch.terminated) * 3.0
    np.testing.assert_allclose(target, expected, rtol=1e-6)
    np.testing.assert_array_equal(target[1], batch.reward[1])  # terminated: the reward, exactly


@pytest.mark.parametrize("name", ["sac", "boxd-sac"])
def test_sac_target_is_min_minus_entropy_term_in_every_row(name):
    _, state = init_state(name, gamma=0.9, init_temperature=0.7)
    task = state.task if name.startswith("boxd") else state
    task = task.replace(target_critic_params=constant_critics(task.target_critic_params, [2.0, -1.0]))
    batch = make_batch(jax.random.PRNGKey(1), terminated=[0, 0, 1, 0, 0, 0, 0, 0])
    key = jax.random.PRNGKey(2)
    target = values_of(sac.critic_target, task, batch, key)

    action_key, _ = jax.random.split(key)  # critic_target's documented key order
    _, log_prob = values_of(sac.next_action, task, batch.next_obs, action_key)
    assert np.all(np.abs(log_prob) > 1e-3)  # the entropy term is not trivially zero
    expected = batch.reward + 0.9 * (1.0 - batch.terminated) * (-1.0 - 0.7 * log_prob)
    np.testing.assert_allclose(target, expected, rtol=1e-5, atol=1e-6)

    # The hook itself, with log-probabilities we choose.
    chosen = jnp.array([0.5, -1.0, 2.0, 0.0, 3.0, -4.0, 1.5, 0.25])
    value = values_of(sac.bootstrap_value, task, batch.next_obs, batch.action, chosen, jax.random.PRNGKey(3))
    np.testing.assert_allclose(value, -1.0 - 0.7 * chosen, rtol=1e-6)


def test_tanh_gaussian_log_prob_matches_change_of_variables():
    mean = jnp.array([[0.3], [-1.2], [2.0]])
    log_std = jnp.array([[-0.5], [0.2], [-1.0]])
    action, log_prob = nets.tanh_gaussian_sample(mean, log_std, jax.random.PRNGKey(0))
    a = np.asarray(action[:, 0], np.float64)
    u = np.arctanh(a)
    expected = scipy.stats.norm.logpdf(u, np.asarray(mean[:, 0]), np.exp(np.asarray(log_std[:, 0]))) - np.log1p(-a**2)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-4)


def test_redq_subset_has_m_distinct_members_drawn_uniformly():
    num_critics, subset_size, draws = 10, 2, 9000
    keys = jax.random.split(jax.random.PRNGKey(0), draws)
    chosen = np.asarray(jax.vmap(redq.subset_indices, (0, None, None))(keys, num_critics, subset_size))
    assert chosen.shape == (draws, subset_size)
    assert np.all(chosen[:, 0] != chosen[:, 1])
    counts = {pair: 0 for pair in itertools.combinations(range(num_critics), subset_size)}
    for row in chosen:
        counts[tuple(sorted(row))] += 1
    observed = np.array(list(counts.values()))
    _, p_value = scipy.stats.chisquare(observed)  # uniform over all 45 pairs
    assert p_value > 1e-4, p_value


def test_redq_target_is_min_over_the_drawn_subset():
    values = jnp.array([7.0, 3.0, 9.0, 1.0, 5.0, 8.0, 2.0, 6.0, 4.0, 0.5])
    q_next = jnp.broadcast_to(values[:, None, None], (10, 1, 4))
    reduction = redq.RandomSubsetMin(2)
    for seed in range(20):
        key = jax.random.PRNGKey(seed)
        expected = np.min(np.asarray(values)[np.asarray(redq.subset_indices(key, 10, 2))])
        np.testing.assert_array_equal(reduction(q_next, key), np.full(4, expected))

    # End to end through a REDQ state with constant critics: always the min of some pair.
    _, state = init_state("redq", gamma=0.5, init_temperature=1e-8)
    state = state.replace(target_critic_params=constant_critics(state.target_critic_params, values))
    batch = make_batch(jax.random.PRNGKey(1))
    pair_mins = {float(min(a, b)) for a, b in itertools.combinations(np.asarray(values), 2)}
    for seed in range(10):
        target = values_of(sac.critic_target, state, batch, jax.random.PRNGKey(seed))  # REDQ runs SAC's update
        bootstrap = np.asarray((target - batch.reward) / 0.5)
        assert np.allclose(bootstrap, bootstrap[0], atol=1e-4)  # one subset for the whole batch
        assert min(abs(bootstrap[0] - m) for m in pair_mins) < 1e-3


def test_boxd_target_is_max_over_critics_of_mean_over_samples():
    # [critics=3, samples=2, batch=2]
    q_next = jnp.array([
        [[1.0, 0.0], [3.0, 0.0]],   # means 2.0, 0.0
        [[4.0, -1.0], [-1.0, -1.0]],  # means 1.5, -1.0
        [[0.0, 6.0], [2.0, 2.0]],   # means 1.0, 4.0
    ])
    np.testing.assert_allclose(boxd.target_max_of_means(q_next, jax.random.PRNGKey(0)), [2.0, 4.0])
    # Neither the max over all samples (4.0) nor the mean over samples of the max over critics (3.5).
    assert float(jnp.max(q_next[:, :, 0])) == 4.0 and float(jnp.mean(jnp.max(q_next[:, :, 0], axis=0))) == 3.5
    # The ablation of the max (App. D, Fig. 13): the mean over critics of those means.
    np.testing.assert_allclose(boxd.target_mean_of_means(q_next, jax.random.PRNGKey(0)), [1.5, 1.0])


def _sac_value_without_entropy(state, next_obs, next_action, key):
    return sac.bootstrap_value(state, next_obs, next_action, jnp.zeros(next_obs.shape[0]), key)


@pytest.mark.parametrize("name", ["boxd-td3", "boxd-sac", "boxd-redq"])
def test_boxd_explore_target_end_to_end(name):
    _, state = init_state(name, dropout=0.3, gamma=0.9)  # n = k = 2
    base = td3 if name == "boxd-td3" else sac
    hook = jit(td3.bootstrap_value) if base is td3 else jit(_sac_value_without_entropy)
    batch = make_batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)
    explore = state.explore

    # Constant critics: max over the explore ensemble, min over the task ensemble.
    constant = explore.replace(target_critic_params=constant_critics(explore.target_critic_params, [1.0, 4.0]))
    np.testing.assert_allclose(hook(constant, batch.next_obs, batch.action, key), 4.0, rtol=1e-6)
    task = state.task
    num_task = task.config.num_critics
    task = task.replace(target_critic_params=constant_critics(task.target_critic_params, np.linspace(1, 4, num_task)))
    values = hook(task, batch.next_obs, batch.action, key)
    if name == "boxd-redq":
        assert np.all(values < 4.0 - 1e-3)  # a pair min, never the max member
    else:
        np.testing.assert_allclose(values, 1.0, rtol=1e-6)  # the min

    # Real random DroQ critics: the hook's value is max_j mean_k over the k masks it drew.
    dropout_key, _ = jax.random.split(key)  # bootstrap_value's documented key order
    q = critic_values(base.critic_module(explore.config), explore.target_critic_params,
                      batch.next_obs, batch.action, 0.3, dropout_key, 2)
    assert q.shape == (2, 2, BATCH)
    assert not np.allclose(q[:, 0], q[:, 1])  # the k masks differ
    values = hook(explore, batch.next_obs, batch.action, key)
    np.testing.assert_allclose(values, np.max(np.mean(q, axis=1), axis=0), rtol=1e-5, atol=1e-6)


def test_per_learner_hooks_pick_each_learners_reduction_by_the_learner_axis():
    # [critics=2, samples=2, batch=2]; the task reads sample 0 only (its target has one mask).
    q_next = jnp.array([[[1.0, 5.0], [3.0, -1.0]], [[2.0, 0.0], [-4.0, 8.0]]])
    hook = boxd.PerLearnerTarget(nets.target_min, boxd.target_max_of_means, task_samples=1, explore_samples=2)
    pair = jax.vmap(lambda q: hook(q, jax.random.PRNGKey(0)), axis_name=boxd.LEARNER_AXIS)(jnp.stack([q_next] * 2))
    np.testing.assert_allclose(pair[0], [1.0, 0.0])  # min over critics of sample 0
    np.testing.assert_allclose(pair[1], [2.0, 4.0])  # max over critics of the mean over 2 samples: (2, 2), (-1, 4)
    actor = boxd.PerLearnerActor(nets.actor_first, nets.actor_max)
    q = jnp.array([[1.0, 7.0], [3.0, -2.0]])
    pair = jax.vmap(actor, axis_name=boxd.LEARNER_AXIS)(jnp.stack([q, q]))
    np.testing.assert_allclose(pair, [[1.0, 7.0], [3.0, 7.0]])


@pytest.mark.parametrize("name, settings", [
    ("boxd-td3", {}), ("boxd-sac", {}),
    # Slow: the other reductions compile both paths again. In CI the fused path runs with the default
    # reductions above; the per-learner pick of a reduction (test_per_learner_hooks_...), the mean
    # target's values (test above) and the settings' mapping (test_learners_registry) are checked.
    pytest.param("boxd-td3", {"explore_actor_reduction": "max"}, marks=pytest.mark.slow),
    pytest.param("boxd-td3", {"explore_target_reduction": "mean"}, marks=pytest.mark.slow),
])
def test_fused_update_and_act_equal_unfused(name, settings):
    """One vmapped base update for both learners on their stacked state: with dropout 0 every leaf of
    each learner equals the two separate updates' (to float rounding); with dropout the explore learner
    still does (same masks), and the task learner does not (its one target mask is drawn among max(k, 1))."""
    batch = make_batch(jax.random.PRNGKey(1))
    explore_rows = jnp.arange(BATCH) % 2 == 0

    def run(fuse, dropout):
        learner, state = init_state(name, dropout=dropout, boxd_fuse=fuse, **settings)
        for step in range(3):  # TD3: off- and on-steps of the policy delay
            state, metrics = jit(learner.update)(state, batch, jax.random.PRNGKey(10 + step))
        action = jit(learner.act)(state, batch.obs, jax.random.PRNGKey(9), False, explore_rows)
        return state, metrics, action

    close = lambda a, b: np.testing.assert_allclose(flat(a), flat(b), rtol=1e-5, atol=1e-6)
    for dropout in (0.0, 0.1):
        (state, metrics, action), (fused, fused_metrics, fused_action) = run(False, dropout), run(True, dropout)
        assert isinstance(fused, boxd.FusedBoxdState)
        assert jax.tree.leaves(fused.pair)[0].shape[0] == 2  # stacked once, at init
        for member in ("task", "explore"):  # each learner read out with its own config
            assert jax.tree.structure(getattr(state, member)) == jax.tree.structure(getattr(fused, member))
        close(state.explore, fused.explore)
        close({k: v for k, v in metrics.items() if k.startswith("explore/")},
              {k: v for k, v in fused_metrics.items() if k.startswith("explore/")})
        if dropout == 0.0:
            close(state.task, fused.task)
            close(metrics, fused_metrics)
            close(action, fused_action)
        else:
            assert not np.allclose(flat(state.task.critic.params), flat(fused.task.critic.params))
            assert set(metrics) == set(fused_metrics)


def test_fuse_needs_equal_shapes_and_a_bool():
    with pytest.raises(ValueError, match=r"boxd-redq: fuse=True .* n=2 .* num_critics=10"):
        make_learner("boxd-redq", boxd_fuse=True)
    make_learner("boxd-redq", boxd_fuse=True, boxd_n=10)  # equal shapes: allowed
    with pytest.raises(ValueError, match="boxd_fuse='yes'.*True or False"):
        make_learner("boxd-td3", boxd_fuse="yes")


def test_dropout_zero_gives_identical_samples_and_positive_rate_does_not():
    critic = nets.Critic(hidden_sizes=HIDDEN, droq=True)
    params = nets.init_critic_ensemble(critic, jax.random.PRNGKey(0), 2, OBS, ACT)
    batch = make_batch(jax.random.PRNGKey(1))
    q0 = critic_values(critic, params, batch.obs, batch.action, 0.0, jax.random.PRNGKey(2), 4)
    assert q0.shape == (2, 4, BATCH)
    np.testing.assert_allclose(q0, jnp.broadcast_to(q0[:, :1], q0.shape), rtol=1e-6, atol=1e-6)
    assert not np.allclose(q0[0], q0[1])  # vmapped init: members differ
    q_half = critic_values(critic, params, batch.obs, batch.action, 0.5, jax.random.PRNGKey(2), 4)
    assert not np.allclose(q_half[:, 0], q_half[:, 1])


def test_terminal_transitions_do_not_bootstrap_for_every_learner():
    batch = make_batch(jax.random.PRNGKey(1), terminated=np.ones(BATCH))
    for name in LEARNERS:
        _, state = init_state(name)
        for learner_state in ([state.task, state.explore] if name.startswith("boxd") else [state]):
            base = td3 if isinstance(learner_state, td3.TD3State) else sac
            target = values_of(base.critic_target, learner_state, batch, jax.random.PRNGKey(3))
            np.testing.assert_array_equal(target, batch.reward)


# --- gradients and updates ------------------------------------------------------------------------


def test_each_sac_loss_differentiates_only_its_own_parameters():
    _, state = init_state("sac")
    batch = make_batch(jax.random.PRNGKey(1))
    keys = jax.random.split(jax.random.PRNGKey(2), 3)

    def with_params(actor, critic, target_critic, log_alpha):
        return state.replace(
            actor=state.actor.replace(params=actor),
            critic=state.critic.replace(params=critic),
            target_critic_params=target_critic,
            log_temperature=state.log_temperature.replace(params=log_alpha),
        )

    everything = (state.actor.params, state.critic.params, state.target_critic_params, state.log_temperature.params)

    def critic_objective(*params):
        s = with_params(*params)
        return sac.critic_loss(s.critic.params, s, batch, sac.critic_target(s, batch, keys[0]), keys[1])[0]

    def actor_objective(actor, critic, target_critic, log_alpha):
        s = with_params(actor, critic, target_critic, log_alpha)
        return sac.actor_loss(actor, s.critic.params, s, batch.obs, keys[2])[0]

    def temperature_objective(actor, critic, target_critic, log_alpha):
        s = with_params(actor, critic, target_critic, log_alpha)
        _, log_prob = sac.actor_loss(actor, critic, s, batch.obs, keys[2])
        return sac.temperature_loss(log_alpha, -jnp.mean(log_prob), sac.target_entropy(s))

    def norms(objective):
        grads = jax.jit(jax.grad(objective, argnums=(0, 1, 2, 3)), compiler_options=JIT_OPTIONS)(*everything)
        return [float(np.abs(flat(g)).max()) for g in grads]

    actor_g, critic_g, target_g, alpha_g = norms(critic_objective)
    assert critic_g > 0 and actor_g == 0 and target_g == 0 and alpha_g == 0
    actor_g, _, target_g, alpha_g = norms(actor_objective)  # critics: only read, see the update test
    assert actor_g > 0 and target_g == 0 and alpha_g == 0
    actor_g, critic_g, target_g, alpha_g = norms(temperature_objective)
    assert alpha_g > 0 and actor_g == 0 and critic_g == 0 and target_g == 0


def test_td3_critic_loss_ignores_actor_and_targets_are_constants():
    _, state = init_state("td3")
    batch = make_batch(jax.random.PRNGKey(1))

    def critic_objective(actor, target_actor, target_critic):
        s = state.replace(actor=state.actor.replace(params=actor), target_actor_params=target_actor,
                          target_critic_params=target_critic)
        return td3.critic_loss(s.critic.params, s, batch, td3.critic_target(s, batch, jax.random.PRNGKey(2)),
                               jax.random.PRNGKey(3))[0]

    grads = jax.jit(jax.grad(critic_objective, argnums=(0, 1, 2)), compiler_options=JIT_OPTIONS)(
        state.actor.params, state.target_actor_params, state.target_critic_params
    )
    assert all(np.abs(flat(g)).max() == 0 for g in grads)


@pytest.mark.parametrize("name", ["td3", "sac", "redq", "boxd-sac"])
def test_each_optimiser_moves_only_its_own_parameters(name):
    batch = make_batch(jax.random.PRNGKey(1))
    def two_steps(learner, s):
        update = jit(learner.update)
        return update(update(s, batch, jax.random.PRNGKey(5))[0], batch, jax.random.PRNGKey(6))[0]
    temperature = {} if "td3" in name else {"temperature_lr": 0.0}

    learner, state = init_state(name, critic_lr=0.0, **temperature)
    new = two_steps(learner, state)
    for old_s, new_s in ([(state.task, new.task), (state.explore, new.explore)] if name.startswith("boxd")
                         else [(state, new)]):
        assert leaves_equal(old_s.critic.params, new_s.critic.params)
        assert not leaves_equal(old_s.actor.params, new_s.actor.params)
        if temperature:
            assert leaves_equal(old_s.log_temperature.params, new_s.log_temperature.params)

    learner, state = init_state(name, actor_lr=0.0)
    new = two_steps(learner, state)
    for old_s, new_s in ([(state.task, new.task), (state.explore, new.explore)] if name.startswith("boxd")
                         else [(state, new)]):
        assert leaves_equal(old_s.actor.params, new_s.actor.params)
        assert not leaves_equal(old_s.critic.params, new_s.critic.params)


@pytest.mark.parametrize("name", ["sac", "redq", "boxd-sac", "boxd-td3"])
def test_targets_move_by_tau(name):
    learner, state = init_state(name, tau=0.1)
    batch = make_batch(jax.random.PRNGKey(1))
    # Make target != online first so the check is not trivially the same point.
    perturb = lambda s: s.replace(target_critic_params=jax.tree.map(lambda x: x + 0.01, s.target_critic_params))
    if name.startswith("boxd"):
        state = state.replace(task=perturb(state.task), explore=perturb(state.explore))
    else:
        state = perturb(state)
    steps = 2 if "td3" in name else 1  # TD3 moves its targets on its second (policy) step
    old = state
    for i in range(steps):
        if i == steps - 1:
            old = state
        state, _ = jit(learner.update)(state, batch, jax.random.PRNGKey(10 + i))
    pairs = [(old.task, state.task), (old.explore, state.explore)] if name.startswith("boxd") else [(old, state)]
    for before, after in pairs:
        expected = nets.polyak(before.target_critic_params, after.critic.params, 0.1)
        for got, want in zip(jax.tree.leaves(after.target_critic_params), jax.tree.leaves(expected)):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
        if isinstance(after, td3.TD3State):
            expected = nets.polyak(before.target_actor_params, after.actor.params, 0.1)
            for got, want in zip(jax.tree.leaves(after.target_actor_params), jax.tree.leaves(expected)):
                np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", ["td3", "boxd-td3"])
def test_td3_delay_leaves_actor_and_targets_unchanged_on_off_steps(name):
    learner, state = init_state(name)
    batch = make_batch(jax.random.PRNGKey(1))
    update = jit(learner.update)
    first, metrics = update(state, batch, jax.random.PRNGKey(2))
    second, metrics2 = update(first, batch, jax.random.PRNGKey(3))
    split = (lambda s: [s.task, s.explore]) if name.startswith("boxd") else (lambda s: [s])
    for s0, s1, s2 in zip(split(state), split(first), split(second)):
        assert leaves_equal(s0.actor, s1.actor)  # params and Adam moments
        assert leaves_equal(s0.target_actor_params, s1.target_actor_params)
        assert leaves_equal(s0.target_critic_params, s1.target_critic_params)
        assert not leaves_equal(s0.critic.params, s1.critic.params)
        assert not leaves_equal(s1.actor.params, s2.actor.params)
        assert not leaves_equal(s1.target_critic_params, s2.target_critic_params)
    assert float(metrics["actor/updated"]) == 0.0 and float(metrics2["actor/updated"]) == 1.0


@pytest.mark.parametrize("entropy_target, direction", [(-50.0, -1), (50.0, +1)])
def test_temperature_moves_toward_the_entropy_target(entropy_target, direction):
    learner, state = init_state("sac", target_entropy_per_action_dim=entropy_target)
    batch = make_batch(jax.random.PRNGKey(1))
    new, metrics = jit(learner.update)(state, batch, jax.random.PRNGKey(2))
    change = float(new.log_temperature.params - state.log_temperature.params)
    assert np.sign(change) == direction, (change, float(metrics["actor/entropy"]))


# --- seeds and vmapping ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", [
    # Slow: boxd-td3 and boxd-redq vmap the same dual-learner code as boxd-sac (kept, the cheapest
    # BOXD), over bases whose own vmapped updates run here as td3 and redq; sac runs inside boxd-sac.
    pytest.param(name, marks=pytest.mark.slow) if name in ("boxd-td3", "boxd-redq", "sac") else name
    for name in LEARNERS
])
def test_jit_vmap_over_seeds_and_learning_rate(name):
    """10 seeds (plus seed 0 again) x 2 learning rates in one jitted program; 3 updates each."""
    learning_rates = [1e-4, 1e-2]
    learner = make_learner(name, hidden_sizes=HIDDEN, lr=learning_rates)
    seeds = list(range(10)) + [0]
    batch = make_batch(jax.random.PRNGKey(1))

    def run(seed, config):
        key = jax.random.PRNGKey(seed)
        init_key, update_key = jax.random.split(key)
        state = learner.init(init_key, OBS, ACT, config)

        def step(state, k):
            state, metrics = learner.update(state, batch, k)
            return state, metrics

        state, metrics = jax.lax.scan(step, state, jax.random.split(update_key, 3))
        return state, metrics

    program = jax.jit(jax.vmap(jax.vmap(run, in_axes=(0, None)), in_axes=(None, 0)), compiler_options=JIT_OPTIONS)
    state, metrics = program(jnp.array(seeds), learner.config)
    again, _ = program(jnp.array(seeds), learner.config)
    assert all(np.all(np.isfinite(m)) for m in metrics.values())

    actor = state.task.actor.params if learner.dual else state.actor.params
    critic = state.task.critic.params if learner.dual else state.critic.params
    vectors = np.asarray(jax.vmap(jax.vmap(lambda a, c: jnp.concatenate([flat_jnp(a), flat_jnp(c)])))(actor, critic))
    assert vectors.shape[:2] == (2, 11)
    for lr_index in range(2):
        distinct = {vectors[lr_index, i].tobytes() for i in range(10)}
        assert len(distinct) == 10  # 10 seeds, 10 parameter sets
        np.testing.assert_array_equal(vectors[lr_index, 10], vectors[lr_index, 0])  # seed 0 twice
    assert not np.allclose(vectors[0], vectors[1])  # the learning rate leaf mattered
    assert leaves_equal(state, again)  # the same program twice: bitwise the same
    lr_leaf = state.task.config.hparams.critic_lr if learner.dual else state.config.hparams.critic_lr
    np.testing.assert_allclose(lr_leaf[:, 0], learning_rates, rtol=1e-6)


def flat_jnp(tree):
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(tree)])


@pytest.mark.parametrize("name", LEARNERS)
def test_act_shapes_bounds_and_dual_selection(name):
    learner, state = init_state(name)
    obs = jax.random.normal(jax.random.PRNGKey(1), (4, OBS))
    key = jax.random.PRNGKey(2)
    for deterministic in (True, False):
        action = jit(learner.act)(state, obs, key, deterministic)
        assert action.shape == (4, ACT) and np.all(np.abs(action) <= 1.0)
    single = jit(learner.act)(state, obs[0], key, True)
    assert single.shape == (ACT,)
    if learner.dual:
        base = td3 if name == "boxd-td3" else sac
        task = jit(base.act)(state.task, obs, key, True)
        explore = jit(base.act)(state.explore, obs, key, True)
        assert not np.allclose(task, explore)
        act = jit(learner.act)
        np.testing.assert_array_equal(act(state, obs, key, True, False), task)
        np.testing.assert_array_equal(act(state, obs, key, True, True), explore)
        per_row = jnp.array([True, False, True, False])
        mixed = act(state, obs, key, True, per_row)
        np.testing.assert_allclose(mixed, jnp.where(per_row[:, None], explore, task), rtol=1e-6)
