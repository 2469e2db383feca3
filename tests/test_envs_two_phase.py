"""The two-phase env step (`envs.wrappers.step_begin` / `step_end`) that lets the trainer overlap
host physics with its update: the halves give exactly `step`, and on the host backend the physics
really runs while device work ordered between them runs."""
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.wrappers.training import EpisodeWrapper

import envs
from envs import wrappers

BATCH = 4
SLEEP_S = 0.3


def _split_step(env, middle):
    """step_begin, then `middle(x)` ordered strictly between the halves, then step_end."""

    def fn(state, action, x):
        pending = wrappers.step_begin(env, state, action)
        x, pending = jax.lax.optimization_barrier((x, pending))
        x = middle(x)
        x, pending = jax.lax.optimization_barrier((x, pending))
        return wrappers.step_end(env, pending), x

    return jax.jit(fn)


def _host_env(episode_length=5):
    raw = envs.make("cartpole-balance", backend="mujoco")
    return raw, wrappers.wrap(raw, episode_length=episode_length, batched=True)


def test_halves_equal_step_bitwise_through_resets():
    """The one-callback `step` and the two-callback halves are different host paths: same bits."""
    raw, env = _host_env()
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), BATCH))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, BATCH, raw.action_size), minval=-1, maxval=1)
    step = jax.jit(env.step)
    split = _split_step(env, lambda x: jnp.sin(x) @ jnp.cos(x).T)
    whole, halves = state, state
    resets = 0
    fresh = lambda s: s.replace(done=jnp.zeros_like(s.done))  # the trainer consumes done likewise
    for action in actions:
        jobs = raw._physics._job_count
        whole = step(fresh(whole), action)
        assert raw._physics._job_count == jobs  # plain `step` is one callback, never the dispatcher
        halves, _ = split(fresh(halves), action, jnp.ones((8, 8)))
        resets += int(np.asarray(whole.done).any())
        for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(halves)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert resets == 2  # 5-step episodes: steps 5 and 10 auto-reset inside step_end
    assert raw._physics._job_count == len(actions)  # the halves did go through the dispatcher


def test_host_physics_runs_while_the_middle_runs():
    """The host job and a (host-callback) middle computation overlap in time; run one after the
    other, each taking SLEEP_S, their intervals could not intersect."""
    raw, env = _host_env(episode_length=1000)
    physics = raw._physics
    spans = {"job": [], "middle": []}
    host = physics._host

    def slow_host(*args, **kwargs):
        start = time.perf_counter()
        time.sleep(SLEEP_S)
        out = host(*args, **kwargs)
        spans["job"].append((start, time.perf_counter(), threading.current_thread().name))
        return out

    def slow_middle(x):
        start = time.perf_counter()
        time.sleep(SLEEP_S)
        spans["middle"].append((start, time.perf_counter(), threading.current_thread().name))
        return x

    middle = lambda x: jax.pure_callback(slow_middle, jax.ShapeDtypeStruct(x.shape, x.dtype), x)
    split = _split_step(env, middle)
    state = jax.jit(env.reset)(jax.random.split(jax.random.PRNGKey(0), BATCH))
    action = jnp.zeros((BATCH, raw.action_size))
    physics._host = slow_host  # before tracing: the traced callback binds the method
    try:
        jax.block_until_ready(split(state, action, jnp.ones(3)))  # compiles, then runs once
        spans["job"].clear(), spans["middle"].clear()
        jax.block_until_ready(split(state, action, jnp.ones(3)))
    finally:
        physics._host = host
    (job_start, job_end, job_thread), = spans["job"]
    (mid_start, mid_end, _), = spans["middle"]
    assert job_thread.startswith("boxd-host-dispatch")
    assert job_start < mid_end and mid_start < job_end, spans


def test_finish_without_start_is_a_clear_error():
    raw, _ = _host_env()
    physics = raw._physics
    try:
        physics._finish(np.full((BATCH,), 12345, np.int32))
    except RuntimeError as e:
        assert "no pending step for ticket 12345" in str(e)
    else:
        raise AssertionError("expected a RuntimeError")


def test_brax_wrappers_do_not_leak_the_inner_halves():
    """A Brax wrapper forwards unknown attributes to its env; step_begin must still run the
    wrapper's own step (here EpisodeWrapper's step counter), not the inner env's halves."""
    raw = envs.make("cartpole-balance", backend="mujoco")
    env = EpisodeWrapper(raw, episode_length=3, action_repeat=1)
    state = env.reset(jax.random.PRNGKey(0))
    action = jnp.zeros((raw.action_size,))
    stepped = wrappers.step_end(env, wrappers.step_begin(env, state, action))
    assert int(stepped.info["steps"]) == 1
