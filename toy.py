"""The paper's toy experiment (Section 3, Figure 2, Appendix B; SPEC §4): tabular actor-critic on a
5-state MDP, with the critic's target built three ways: SARSA, UCB over two Q-tables, and an
annealed mix of the two.

    python toy.py --out runs/toy      # 20 runs per update rule; writes toy.json and toy.png

The MDP. The paper's figure of it is lost, so this one is ours (SPEC §4: "choose one, state it").
A small reward sits next to the start and hides a larger one three steps away:

    s3 (terminal, r=1) <-a0- s0 -a1-> s1 -a1-> s2 -a1-> s4 (terminal, r=10)
                                  s0 <-a0- s1 <-a0- s2

Each of s0, s1, s2 has two actions: a0 goes left, a1 goes right, and s0's left is the terminal s3.
The reward is r_k on reaching s_k: 1 for s3, 10 for s4, 0 elsewhere. With gamma 0.9 the optimal
values at s0 are Q*(s0, a0) = 1 and Q*(s0, a1) = 0.9^2 * 10 = 8.1. An episode starts in s0, s1 or s2
with equal probability and ends at s3 or s4.

The learner, from Appendix B:
- The policy is a softmax over a table of logits, `pi(a|s) = exp(theta[s, a]) / sum_b exp(theta[s, b])`.
  With probability 0.1 a uniformly random action is taken instead.
- The critic is two Q-tables with different random initial values (uniform in [-1, 1]). Each is
  updated towards its own target, `Q_i(s, a) += alpha * (r + gamma * E_{a'~pi} T_i(s', a') - Q_i(s, a))`,
  with T_i = 0 at a terminal s':
  - `sarsa`: T_i = Q_i;
  - `ucb`: T_i = mean_j Q_j + c * std_j Q_j (the "Bayesian UCB" of the two tables, c = 1);
  - `annealed`: T_i = w * UCB + (1 - w) * Q_i, with w falling linearly from 1 to 0 over the run.
- The actor follows Eq. 11, `theta[s, .] += alpha * (onehot(a) - pi(.|s)) * Q(s, a)`. Q is the
  critic's value under the same rule: the tables' mean for `sarsa`, UCB for `ucb`, and their
  w-mix for `annealed`. (The paper leaves the actor's Q open.)
- alpha = 5e-4 for both; 20 runs per rule; every rule sees the same seeds.

The curves are the two tables' mean estimate of Q(s0, a0) and Q(s0, a1), and pi(a1 | s0), as mean
and standard deviation over the runs: the paper's Figure 2, right.
"""
from __future__ import annotations

import argparse
import json
import os
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

RULES = ("sarsa", "ucb", "annealed")
NUM_STATES, NUM_ACTIONS = 5, 2
START_STATES = (0, 1, 2)
TERMINAL = (3, 4)
# NEXT_STATE[s, a] for the non-terminal states s0, s1, s2 (a0: left, a1: right).
NEXT_STATE = ((3, 1), (0, 2), (1, 4))
REWARD_ON_REACHING = (0.0, 0.0, 0.0, 1.0, 10.0)
GAMMA = 0.9
STEP_SIZE = 5e-4
RANDOM_ACTION = 0.1
UCB_COEF = 1.0
NUM_RUNS = 20
INIT_RANGE = 1.0


@struct.dataclass
class Carry:
    """One run's loop state."""

    q: jax.Array      # [2, 5, 2]: the two Q-tables (rows of terminal states stay 0)
    theta: jax.Array  # [5, 2]: the policy's logits
    state: jax.Array  # []: the current state
    key: jax.Array


def optimal_q() -> np.ndarray:
    """Q* of the MDP by value iteration (terminal rows 0): [5, 2]."""
    q = np.zeros((NUM_STATES, NUM_ACTIONS))
    for _ in range(200):
        v = q.max(axis=1)
        v[list(TERMINAL)] = 0.0
        for s, row in enumerate(NEXT_STATE):
            for a, s_next in enumerate(row):
                q[s, a] = REWARD_ON_REACHING[s_next] + GAMMA * v[s_next]
    return q


def expected_fixed_point(random_action: float = RANDOM_ACTION, tol: float = 1e-13) -> dict:
    """Where the learner's expected updates vanish: the long-run plateau of every rule.

    The learner acts with the behaviour policy b(.|s) = (1 - eps) pi(.|s) + eps / 2, where eps is
    `random_action`. Its expected updates, given that it is in s, are:
    - critic: Q(s, a) moves by alpha * b(a|s) * (r + gamma * E_{a'~pi} Q(s', a') - Q(s, a)). This is
      zero when Q = Q^pi, the value of the softmax policy pi (not of b). b only decides how often
      each (s, a) is updated.
    - actor (Eq. 11): theta(s, a1) moves by alpha * [b(a1|s) pi(a0|s) Q(s, a1) - b(a0|s) pi(a1|s) Q(s, a0)],
      and theta(s, a0) by the negative of that.
    With p = pi(a0|s), the actor's bracket is -(eps / 2) Q(s, a0) at p = 0 and +(eps / 2) Q(s, a1) at
    p = 1. Every Q^pi of this MDP is positive while pi gives both actions some probability, and the
    bracket is quadratic in p, so for a given Q each state has exactly one root p in (0, 1). We
    alternate: Q = Q^pi by a linear solve, then each state's root by bisection, until pi stops
    changing. At that point both tables hold Q^pi, so their spread is 0 and UCB equals their mean.
    The point is therefore the same for `sarsa`, `ucb` and `annealed` (whose w ends at 0).

    It differs from Q* for two reasons:
    1. The policy does not become greedy. Eq. 11 has no baseline, so every update pushes up the
       logit of the action taken, by alpha * (1 - pi(a|s)) * Q(s, a) > 0. Under pi alone, these
       pushes average to pi(a0|s) pi(a1|s) (Q(s, a1) - Q(s, a0)), which favours the better action,
       so pi would go greedy. But the random actions take the worse action at least eps / 2 of the
       time, whatever pi is. Their pushes are not reweighted by pi / b, so the worse action's logit
       keeps being pushed up until the two balance. With eps = 0.1 the balance is at
       pi(a0|s1) = 0.150, pi(a0|s2) = 0.137 and pi(a0|s0) = 0.008. A baseline (using
       Q(s, a) - V(s) in Eq. 11) or an importance weight pi / b would each remove the interior
       root, and so would eps = 0.
    2. The critic's target is an expectation over pi, not a max. So Q is Q^pi of that non-greedy
       policy: Q(s0, a1) = 7.569 rather than 8.1, and Q(s0, a0) = 1.

    Returns {"pi": [3, 2] pi(.|s) for s0, s1, s2; "behaviour": [3, 2] b(.|s); "q": [5, 2] Q^pi
    (terminal rows 0)}.
    """
    next_state = np.asarray(NEXT_STATE)
    reward = np.asarray(REWARD_ON_REACHING)
    n = len(NEXT_STATE)
    keep, share = 1.0 - random_action, random_action / NUM_ACTIONS

    def q_of(pi):
        # V = r_pi + gamma * P_pi V over the non-terminal states; terminal values are 0.
        a_mat, r_pi = np.eye(n), np.zeros(n)
        for s in range(n):
            for a in range(NUM_ACTIONS):
                s_next = next_state[s, a]
                r_pi[s] += pi[s, a] * reward[s_next]
                if s_next < n:
                    a_mat[s, s_next] -= GAMMA * pi[s, a]
        v = np.zeros(NUM_STATES)
        v[:n] = np.linalg.solve(a_mat, r_pi)
        return reward[next_state] + GAMMA * v[next_state]  # [3, 2]

    p = np.full(n, 0.5)  # pi(a0 | s)
    for _ in range(1_000):
        q = q_of(np.stack([p, 1.0 - p], axis=1))
        lo, hi = np.zeros(n), np.ones(n)
        for _ in range(100):  # bisection on the actor's bracket, which rises from < 0 to > 0 in p
            mid = (lo + hi) / 2
            bracket = (keep * (1 - mid) + share) * mid * q[:, 1] - (keep * mid + share) * (1 - mid) * q[:, 0]
            hi, lo = np.where(bracket > 0, mid, hi), np.where(bracket > 0, lo, mid)
        new_p = (lo + hi) / 2
        done = np.max(np.abs(new_p - p)) < tol
        p = new_p
        if done:
            break
    pi = np.stack([p, 1.0 - p], axis=1)
    q = np.zeros((NUM_STATES, NUM_ACTIONS))
    q[:n] = q_of(pi)
    return {"pi": pi, "behaviour": keep * pi + share, "q": q}


def ucb(q: jax.Array, coef: float = UCB_COEF) -> jax.Array:
    """Mean plus `coef` times the standard deviation of the tables (axis 0)."""
    return q.mean(axis=0) + coef * q.std(axis=0)


def update(rule: str, q: jax.Array, theta: jax.Array, s, a, s_next, w, step_size: float = STEP_SIZE,
           coef: float = UCB_COEF) -> tuple[jax.Array, jax.Array]:
    """One critic and actor update for the transition (s, a, s_next). Returns (q, theta).

    `w` is the annealing weight (used by `annealed` only). The reward and termination follow from
    `s_next`."""
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; choose one of {RULES}")
    reward = jnp.asarray(REWARD_ON_REACHING)[s_next]
    live = 1.0 - jnp.isin(s_next, jnp.asarray(TERMINAL)).astype(q.dtype)
    optimistic = ucb(q, coef)  # [5, 2]
    if rule == "sarsa":
        target_tables, actor_q = q, q.mean(axis=0)
    elif rule == "ucb":
        target_tables, actor_q = jnp.broadcast_to(optimistic, q.shape), optimistic
    else:
        target_tables = w * optimistic + (1.0 - w) * q
        actor_q = w * optimistic + (1.0 - w) * q.mean(axis=0)
    pi_next = jax.nn.softmax(theta[s_next])
    value_next = live * (target_tables[:, s_next] @ pi_next)  # [2]: one per table
    targets = reward + GAMMA * value_next
    new_q = q.at[:, s, a].add(step_size * (targets - q[:, s, a]))
    pi = jax.nn.softmax(theta[s])
    new_theta = theta.at[s].add(step_size * (jax.nn.one_hot(a, NUM_ACTIONS) - pi) * actor_q[s, a])
    return new_q, new_theta


def _start_state(key: jax.Array) -> jax.Array:
    return jnp.asarray(START_STATES)[jax.random.randint(key, (), 0, len(START_STATES))]


def init(key: jax.Array) -> Carry:
    """Two differently initialised tables (uniform in [-INIT_RANGE, INIT_RANGE]; terminal rows 0),
    logits 0, and a start state."""
    k_q, k_s, key = jax.random.split(key, 3)
    q = jax.random.uniform(k_q, (2, NUM_STATES, NUM_ACTIONS), minval=-INIT_RANGE, maxval=INIT_RANGE)
    q = q.at[:, list(TERMINAL)].set(0.0)
    return Carry(q=q, theta=jnp.zeros((NUM_STATES, NUM_ACTIONS)), state=_start_state(k_s), key=key)


def make_run(rule: str, steps: int, record_every: int):
    """A jittable function key -> curves of one run: {"q_s0": [T, 2], "pi_s0_a1": [T]} recorded
    after every `record_every` steps (T = steps // record_every)."""
    if steps % record_every:
        raise ValueError(f"steps={steps} must be a multiple of record_every={record_every}")
    next_state = jnp.asarray(NEXT_STATE)

    def step(carry: Carry, t):
        key, k_random, k_uniform, k_policy, k_start = jax.random.split(carry.key, 5)
        s = carry.state
        policy_action = jax.random.categorical(k_policy, carry.theta[s])
        random_action = jax.random.randint(k_uniform, (), 0, NUM_ACTIONS)
        a = jnp.where(jax.random.uniform(k_random) < RANDOM_ACTION, random_action, policy_action)
        s_next = next_state[s, a]
        w = jnp.maximum(0.0, 1.0 - t / steps)
        q, theta = update(rule, carry.q, carry.theta, s, a, s_next, w)
        done = jnp.isin(s_next, jnp.asarray(TERMINAL))
        return Carry(q=q, theta=theta, state=jnp.where(done, _start_state(k_start), s_next), key=key), None

    def record(carry: Carry, block):
        carry, _ = jax.lax.scan(step, carry, block)
        return carry, {"q_s0": carry.q[:, 0].mean(axis=0), "pi_s0_a1": jax.nn.softmax(carry.theta[0])[1]}

    def run(key: jax.Array):
        blocks = jnp.arange(steps, dtype=jnp.float32).reshape(steps // record_every, record_every)
        _, curves = jax.lax.scan(record, init(key), blocks)
        return curves

    return run


def experiment(steps: int = 300_000, record_every: int = 1_000, runs: int = NUM_RUNS, seed: int = 0) -> dict:
    """All three rules over the same `runs` seeds: mean and std over runs of each curve."""
    if runs < 1 or steps < 1 or record_every < 1:
        raise ValueError(f"steps, record_every and runs must be at least 1 (got {steps}, {record_every}, {runs})")
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    out = {"steps": list(range(record_every, steps + 1, record_every)), "runs": runs, "seed": seed,
           "optimal_q_s0": optimal_q()[0].tolist(),
           "settings": {"gamma": GAMMA, "step_size": STEP_SIZE, "random_action": RANDOM_ACTION,
                        "ucb_coef": UCB_COEF, "init_range": INIT_RANGE}, "rules": {}}
    for rule in RULES:
        curves = jax.device_get(jax.jit(jax.vmap(make_run(rule, steps, record_every)))(keys))
        out["rules"][rule] = {name: {"mean": np.mean(v, axis=0).tolist(), "std": np.std(v, axis=0).tolist()}
                              for name, v in curves.items()}
    return out


def plot(result: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.asarray(result["steps"])
    fig, (ax_q, ax_pi) = plt.subplots(1, 2, figsize=(10, 4))
    for rule, curves in result["rules"].items():
        mean, std = np.asarray(curves["q_s0"]["mean"]), np.asarray(curves["q_s0"]["std"])
        for a, style in ((0, ":"), (1, "-")):
            line, = ax_q.plot(steps, mean[:, a], style, label=f"{rule}: Q(s0, a{a})")
            ax_q.fill_between(steps, mean[:, a] - std[:, a], mean[:, a] + std[:, a], color=line.get_color(), alpha=0.15)
        pi_mean, pi_std = np.asarray(curves["pi_s0_a1"]["mean"]), np.asarray(curves["pi_s0_a1"]["std"])
        ax_pi.plot(steps, pi_mean, label=rule)
        ax_pi.fill_between(steps, pi_mean - pi_std, pi_mean + pi_std, alpha=0.15)
    for a, value in enumerate(result["optimal_q_s0"]):
        ax_q.axhline(value, color="grey", lw=0.8, ls="--")
        ax_q.annotate(f"Q*(s0, a{a}) = {value:g}", (steps[0], value), fontsize=8, va="bottom")
    ax_q.set(xlabel="steps", ylabel="estimated Q (mean of the two tables)")
    ax_pi.set(xlabel="steps", ylabel="pi(a1 | s0)", ylim=(0, 1))
    ax_q.legend(fontsize=7)
    ax_pi.legend(fontsize=8)
    fig.suptitle(f"toy MDP, {result['runs']} runs: mean and std")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--steps", type=int, default=300_000, help="environment steps (one update each) per run")
    p.add_argument("--record-every", type=int, default=1_000)
    p.add_argument("--runs", type=int, default=NUM_RUNS)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join("runs", "toy"))
    args = p.parse_args(argv)
    result = experiment(args.steps, args.record_every, args.runs, args.seed)
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "toy.json"), "w") as f:
        json.dump(result, f)
    plot(result, os.path.join(args.out, "toy.png"))
    for rule, curves in result["rules"].items():
        q, pi = curves["q_s0"]["mean"], curves["pi_s0_a1"]["mean"]
        print(f"{rule:>8}: final Q(s0) = [{q[-1][0]:.2f}, {q[-1][1]:.2f}], pi(a1|s0) = {pi[-1]:.2f}")
    print(f"optimal Q(s0) = {result['optimal_q_s0']}; outputs in {os.path.abspath(args.out)}")
    return result


if __name__ == "__main__":
    main()
