"""The toy experiment (toy.py, SPEC §4): its MDP, one update of each rule on hand-computed
values, the paper's qualitative finding on 20 runs, and the long-run plateau as the fixed point of
the expected updates."""
import jax.numpy as jnp
import numpy as np
import pytest

import toy


def test_the_mdp_and_its_optimal_values():
    q = toy.optimal_q()
    # s2 -a1-> s4 (10); s1 -a1-> s2; s0 -a1-> s1; s0 -a0-> s3 (1).
    np.testing.assert_allclose(q[:3], [[1.0, 8.1], [0.9 * 8.1, 9.0], [0.9 * 9.0, 10.0]])
    np.testing.assert_array_equal(q[3:], 0.0)


def tables():
    q = jnp.zeros((2, 5, 2))
    q = q.at[0, 1].set(jnp.array([1.0, 3.0])).at[1, 1].set(jnp.array([3.0, 1.0]))  # s1: mean [2, 2], std [1, 1]
    q = q.at[0, 0, 1].set(0.5).at[1, 0, 1].set(1.5)  # (s0, a1): mean 1, std 0.5
    return q


def test_one_update_of_each_rule_by_hand():
    q, theta, alpha = tables(), jnp.zeros((5, 2)), 0.1  # pi = [0.5, 0.5] everywhere
    s, a, s_next = 0, 1, 1  # s0 -a1-> s1: reward 0, not terminal
    # sarsa: table i's target is 0.9 * E_pi Q_i(s1, .) = 0.9 * 2 for both tables.
    new_q, new_theta = toy.update("sarsa", q, theta, s, a, s_next, w=0.5, step_size=alpha)
    np.testing.assert_allclose(new_q[:, 0, 1], [0.5 + alpha * (1.8 - 0.5), 1.5 + alpha * (1.8 - 1.5)], rtol=1e-6)
    # actor: theta[s0] += alpha * (onehot(a1) - pi) * mean Q(s0, a1) = 0.1 * [-0.5, 0.5] * 1.0
    np.testing.assert_allclose(new_theta[0], [-0.05, 0.05], rtol=1e-6)
    np.testing.assert_array_equal(new_q[:, 1:], q[:, 1:])  # only (s0, a1) moves
    # ucb: UCB(s1, .) = 2 + 1 = 3, so both targets are 2.7; the actor's Q is UCB(s0, a1) = 1.5.
    new_q, new_theta = toy.update("ucb", q, theta, s, a, s_next, w=0.5, step_size=alpha)
    np.testing.assert_allclose(new_q[:, 0, 1], [0.5 + alpha * (2.7 - 0.5), 1.5 + alpha * (2.7 - 1.5)], rtol=1e-6)
    np.testing.assert_allclose(new_theta[0], [-0.075, 0.075], rtol=1e-6)
    # annealed, w = 0.25: T_i = 0.25 * 3 + 0.75 * Q_i(s1, .): table 0 [1.5, 3], table 1 [3, 1.5] -> 2.25 each.
    new_q, new_theta = toy.update("annealed", q, theta, s, a, s_next, w=0.25, step_size=alpha)
    np.testing.assert_allclose(new_q[:, 0, 1], [0.5 + alpha * (0.9 * 2.25 - 0.5), 1.5 + alpha * (0.9 * 2.25 - 1.5)],
                               rtol=1e-6)
    np.testing.assert_allclose(new_theta[0], 0.1 * np.array([-0.5, 0.5]) * (0.25 * 1.5 + 0.75 * 1.0), rtol=1e-6)


def test_annealed_is_ucb_at_w_one_and_sarsa_at_w_zero_and_terminals_have_no_future():
    q, theta = tables(), jnp.array([[0.3, -0.2], [0.1, 0.4], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    for w, rule in ((1.0, "ucb"), (0.0, "sarsa")):
        for got, want in zip(toy.update("annealed", q, theta, 0, 1, 1, w), toy.update(rule, q, theta, 0, 1, 1, w)):
            np.testing.assert_allclose(got, want, rtol=1e-6)
    # s0 -a0-> s3: terminal, so every rule's target is the reward 1 alone.
    for rule in toy.RULES:
        new_q, _ = toy.update(rule, q, theta, 0, 0, 3, 0.5, step_size=1.0)
        np.testing.assert_allclose(new_q[:, 0, 0], [1.0, 1.0])
    with pytest.raises(ValueError, match="unknown rule 'optimistic'; choose one of"):
        toy.update("optimistic", q, theta, 0, 0, 3, 0.5)


@pytest.fixture(scope="module")
def short_experiment(tmp_path_factory):
    """The CLI's 20 runs of 20k steps (one compiled program per rule, shared by the two tests below)."""
    out = tmp_path_factory.mktemp("toy")
    result = toy.main(["--steps", "20000", "--record-every", "2000", "--runs", "20", "--seed", "0", "--out", str(out)])
    return result, out


def test_ucb_estimates_the_far_reward_faster_than_sarsa(short_experiment):
    """The paper's Figure 2: over 20 runs on the same seeds, the UCB rule's estimate of Q(s0, a1) is
    above SARSA's from the start and its policy prefers a1 sooner; both head for Q* (8.1 and 1)."""
    result, _ = short_experiment
    q = {rule: np.asarray(result["rules"][rule]["q_s0"]["mean"]) for rule in toy.RULES}
    pi = {rule: np.asarray(result["rules"][rule]["pi_s0_a1"]["mean"]) for rule in toy.RULES}
    assert np.all(q["ucb"][:, 1] > q["sarsa"][:, 1]) and np.all(q["annealed"][:, 1] > q["sarsa"][:, 1])
    assert pi["ucb"][-1] > pi["sarsa"][-1]
    assert np.all(np.diff(q["sarsa"][:, 1]) > 0) and q["sarsa"][-1, 1] < 8.1  # still learning towards Q*
    assert result["optimal_q_s0"] == pytest.approx([1.0, 8.1])
    with pytest.raises(ValueError, match="multiple of record_every"):
        toy.make_run("sarsa", 1_000, 300)


def test_cli_writes_json_and_figure(short_experiment):
    returned, out = short_experiment
    assert (out / "toy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import json

    result = json.loads((out / "toy.json").read_text())
    assert result["steps"] == list(range(2000, 20001, 2000)) and set(result["rules"]) == set(toy.RULES)
    assert result["runs"] == 20 and result == json.loads(json.dumps(returned))


def test_the_expected_fixed_point_is_not_greedy_and_is_not_q_star():
    """The stationary point of the expected updates (toy.expected_fixed_point): pi keeps a0 at 15 %
    in s1 and 14 % in s2, and Q(s0, a1) = 7.569 instead of 8.1. Without the random actions it is Q*."""
    fp = toy.expected_fixed_point()
    pi, b, q = fp["pi"], fp["behaviour"], fp["q"]
    np.testing.assert_allclose(pi[:, 0], [0.00794, 0.15009, 0.13678], atol=1e-5)  # pi(a0 | s0, s1, s2)
    np.testing.assert_allclose(q[0], [1.0, 7.56925], atol=1e-5)
    np.testing.assert_allclose(b, 0.9 * pi + 0.05)
    # The critic's fixed point: Q = r + gamma * E_pi Q(s', .), with 0 beyond a terminal.
    v = np.r_[(pi * q[:3]).sum(axis=1), 0.0, 0.0]
    next_state, reward = np.asarray(toy.NEXT_STATE), np.asarray(toy.REWARD_ON_REACHING)
    np.testing.assert_allclose(q[:3], reward[next_state] + toy.GAMMA * v[next_state], atol=1e-10)
    # The actor's: sum_a b(a|s) (onehot(a) - pi(.|s)) Q(s, a) = 0 in every state.
    drift = np.einsum("sa,sac->sc", b * q[:3], np.eye(2)[None] - pi[:, None])
    np.testing.assert_allclose(drift, 0.0, atol=1e-10)
    # The uncorrected random actions are what keeps a0 alive: with none, the point is greedy and Q = Q*.
    greedy = toy.expected_fixed_point(random_action=0.0)
    np.testing.assert_allclose(greedy["q"], toy.optimal_q(), atol=1e-9)
    np.testing.assert_allclose(greedy["pi"][:, 1], 1.0, atol=1e-9)


def test_the_code_s_expected_update_vanishes_at_the_fixed_point():
    """toy.update itself, averaged over the behaviour policy's actions, leaves the fixed point where
    it is, for every rule (identical tables make UCB their mean). At a greedier policy in s1 it pushes
    pi(a0|s1) back up: Eq. 11 without a baseline feeds the random a0's positive Q into its logit."""
    fp = toy.expected_fixed_point()
    b = jnp.asarray(fp["behaviour"], jnp.float32)
    q = jnp.broadcast_to(jnp.asarray(fp["q"], jnp.float32), (2, 5, 2))
    theta = jnp.zeros((5, 2)).at[:3].set(jnp.log(jnp.asarray(fp["pi"], jnp.float32)))

    def expected_step(rule, theta, s):
        dq, dtheta = jnp.zeros_like(q), jnp.zeros_like(theta)
        for a in range(2):
            new_q, new_theta = toy.update(rule, q, theta, s, a, toy.NEXT_STATE[s][a], w=0.5, step_size=1.0)
            dq, dtheta = dq + b[s, a] * (new_q - q), dtheta + b[s, a] * (new_theta - theta)
        return dq, dtheta

    for rule in toy.RULES:
        for s in range(3):
            dq, dtheta = expected_step(rule, theta, s)
            np.testing.assert_allclose(dq, 0.0, atol=2e-5)
            np.testing.assert_allclose(dtheta, 0.0, atol=2e-5)
    greedier = theta.at[1].set(jnp.log(jnp.array([0.02, 0.98])))  # pi(a0|s1) = 2 %, as near 100k steps
    _, dtheta = expected_step("sarsa", greedier, 1)
    assert dtheta[1, 0] > 0.05 and dtheta[1, 1] < -0.05


def test_the_fixed_point_is_the_recorded_plateau():
    """docs/toy/toy.json (20 runs of 300k steps, every rule) ends at the fixed point's Q(s0, a1) and
    pi(a1|s0), after a peak near 100k steps.
    Tolerances: for Q(s0, a1), 0.015. At 300k the runs' std is 0.021, so the 20-run mean has a
    standard error of 0.005, and the expected dynamics, integrated from zero tables, are still 0.002
    above the fixed point; the recorded gap is 0.004. For pi(a1|s0), 0.003. The runs' std is 0.0004
    and the expected dynamics are 0.0006 short; the recorded gap is 0.0007."""
    import json
    import pathlib

    recorded = json.loads((pathlib.Path(__file__).parents[1] / "docs" / "toy" / "toy.json").read_text())
    assert recorded["steps"][-1] == 300_000 and recorded["runs"] == 20
    fp = toy.expected_fixed_point()
    for rule in toy.RULES:
        curves = recorded["rules"][rule]
        assert curves["q_s0"]["mean"][-1][1] == pytest.approx(fp["q"][0, 1], abs=0.015)
        assert curves["pi_s0_a1"]["mean"][-1] == pytest.approx(fp["pi"][0, 1], abs=0.003)
        assert max(q1 for _, q1 in curves["q_s0"]["mean"]) > fp["q"][0, 1] + 0.2  # the peak near 100k
