"""Every algorithm trains on real cartpole-balance transitions for thousands of updates past
warm-up without a non-finite value.

The replay data is what the trainer's warm-up collects: 1,000 steps of uniformly random actions
in dm_control's cartpole-balance, one stream per seed. Each algorithm (the registry's learner at
small sizes) then runs 2,000 updates of two seeds on minibatches drawn from it, in one compiled
scan, with its pre-update hook (BRO's reset, moved inside the run) at every step, and every
update's metrics and new state must be finite: the check the trainer makes before it freezes a
seed (`step.is_finite_tree`). The trainer itself is not compiled here (twelve
of its programs would cost minutes); tests/test_trainer_comparisons.py runs BRO, and its reset,
through it.

The other nine run at the smallest sizes; each BRO-family update compares the critics at
batch x quantiles = 8,192 entries per loss. Its spread term once took `jnp.std` over the
critics, whose gradient is 0/0 where two critics' float32 values tie exactly, and at these sizes
such ties came by chance every few hundred updates: the old code went non-finite here in every
seed of top (at update 892 and 1,563), bro (491, 533) and bro-boxd (362, 483).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import xla_codegen
from boxd_mjx.agents import registry
from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.agents.types import Batch
from boxd_mjx.training import step

SEEDS, WARMUP = 2, 1000
RESET_UPDATE = 1500  # BRO's one reset, before this update (the env step WARMUP + RESET_UPDATE, 0-based)
BRO_FAMILY = ("top", "bro", "bro-boxd")
# (updates, batch, width): the BRO family's with 32 quantiles. Its thousands of large updates run
# optimised code (about 5x faster here than the tests' unoptimised code, for a like compile time).
BRO_SIZES, SMALLEST = (2000, 256, 16), (2000, 32, 8)
QUANTILES = 32


@functools.cache
def warmup_transitions() -> Batch:
    """[SEEDS, WARMUP] transitions of cartpole-balance under uniformly random actions, as the
    trainer's warm-up collects them (a time limit is no termination; cartpole-balance never ends early)."""
    from dm_control import suite

    streams = []
    for seed in range(SEEDS):
        env, rng = suite.load("cartpole", "balance", task_kwargs={"random": seed}), np.random.default_rng(seed)
        flat = lambda time_step: np.concatenate([np.ravel(v) for v in time_step.observation.values()])
        obs, rows = flat(env.reset()), []
        for _ in range(WARMUP):
            action = rng.uniform(-1.0, 1.0, env.action_spec().shape)
            time_step = env.step(action)
            rows.append((obs, action, time_step.reward, flat(time_step)))
            obs = flat(env.reset()) if time_step.last() else flat(time_step)
        streams.append([np.stack(column).astype(np.float32) for column in zip(*rows)])
    obs, action, reward, next_obs = (np.stack(column) for column in zip(*streams))
    return Batch(obs=obs, action=action, reward=reward, next_obs=next_obs, terminated=np.zeros_like(reward))


def small_learner(algo: str):
    """The registry's `algo` at its test sizes; BRO's reset moved to RESET_UPDATE."""
    width = (BRO_SIZES if algo in BRO_FAMILY else SMALLEST)[2]
    settings = dict(hidden_sizes=(width, width))
    if algo not in BRO_FAMILY:
        return registry.make_learner(algo, **settings)
    learner = registry.make_learner(algo, **settings, num_quantiles=QUANTILES)
    moved = lambda config: config.replace(reset_steps=(WARMUP + RESET_UPDATE + 1,))
    config = learner.config
    config = config.replace(task=moved(config.task), explore=moved(config.explore)) if algo == "bro-boxd" else moved(config)
    return learner._replace(config=config)


def train(learner, updates: int, batch_size: int, data: Batch, key: jax.Array) -> jax.Array:
    """One seed's `updates` updates on minibatches of `data`: [updates] flags, each update finite."""
    init_key, run_key = jax.random.split(key)
    obs_size, action_size = data.obs.shape[-1], data.action.shape[-1]
    state = learner.init(init_key, obs_size, action_size, learner.config)

    def one(state, t):
        batch_key, update_key = jax.random.split(jax.random.fold_in(run_key, t))
        rows = jax.random.randint(batch_key, (batch_size,), 0, WARMUP)
        if learner.before_update is not None:
            state = learner.before_update(state, WARMUP + t)
        state, metrics = learner.update(state, jax.tree.map(lambda x: x[rows], data), update_key)
        return state, step.is_finite_tree(metrics) & step.is_finite_tree(state)

    return jax.lax.scan(one, state, jnp.arange(updates))[1]


# bro-boxd's run (two BRO learners, a minute of CPU) is in the slow set: bro's covers the same critics
# and spread in the fast one, and BOXD's combinator is run over BRO in tests/test_trainer_comparisons.py.
@pytest.mark.parametrize("algo", [pytest.param(a, marks=pytest.mark.slow) if a == "bro-boxd" else a
                                  for a in ALL_LEARNERS])
def test_thousands_of_updates_on_cartpole_stay_finite(algo):
    updates, batch_size, _ = BRO_SIZES if algo in BRO_FAMILY else SMALLEST
    options = None if algo in BRO_FAMILY else xla_codegen.JIT_OPTIONS
    run = jax.jit(jax.vmap(functools.partial(train, small_learner(algo), updates, batch_size)), compiler_options=options)
    finite = run(warmup_transitions(), jax.random.split(jax.random.PRNGKey(0), SEEDS))
    finite = np.asarray(finite)
    first_bad = [int(np.argmin(f)) if not f.all() else None for f in finite]
    assert finite.shape == (SEEDS, updates) and finite.all(), f"{algo}: first non-finite update per seed {first_bad}"
