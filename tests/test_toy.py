"""The toy experiment (boxd_mjx/toy.py, SPEC §4): its MDP, one update of each rule on hand-computed
values, and the paper's qualitative finding on 20 runs."""
import jax.numpy as jnp
import numpy as np
import pytest

from boxd_mjx import toy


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


def test_ucb_estimates_the_far_reward_faster_than_sarsa():
    """The paper's Figure 2: over 20 runs on the same seeds, the UCB rule's estimate of Q(s0, a1) is
    above SARSA's from the start and its policy prefers a1 sooner; both head for Q* (8.1 and 1)."""
    result = toy.experiment(steps=20_000, record_every=2_000, runs=20, seed=0)
    q = {rule: np.asarray(result["rules"][rule]["q_s0"]["mean"]) for rule in toy.RULES}
    pi = {rule: np.asarray(result["rules"][rule]["pi_s0_a1"]["mean"]) for rule in toy.RULES}
    assert np.all(q["ucb"][:, 1] > q["sarsa"][:, 1]) and np.all(q["annealed"][:, 1] > q["sarsa"][:, 1])
    assert pi["ucb"][-1] > pi["sarsa"][-1]
    assert np.all(np.diff(q["sarsa"][:, 1]) > 0) and q["sarsa"][-1, 1] < 8.1  # still learning towards Q*
    assert result["optimal_q_s0"] == pytest.approx([1.0, 8.1])
    with pytest.raises(ValueError, match="multiple of record_every"):
        toy.make_run("sarsa", 1_000, 300)


def test_cli_writes_json_and_figure(tmp_path):
    toy.main(["--steps", "2000", "--record-every", "500", "--runs", "3", "--out", str(tmp_path)])
    assert (tmp_path / "toy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import json

    result = json.loads((tmp_path / "toy.json").read_text())
    assert result["steps"] == [500, 1000, 1500, 2000] and set(result["rules"]) == set(toy.RULES)
