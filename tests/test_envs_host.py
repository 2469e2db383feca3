"""The host MuJoCo C backend (envs/host.py, backend="mujoco") against dm_control itself.

It is dm_control's own model and solver in float64, so from the same (float32-representable)
state one control step must equal dm_control's `env.step` up to the float32 cast of the result.
"""

from __future__ import annotations

import os
import re

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import envs
from envs import parity

# Two tasks in CI; every other task's one-step host parity runs with -m slow (its obs and reward read
# other fields, which only the traced field selection returns).
TASKS = ["cheetah-run", "hopper-stand"] + [
    pytest.param(t, marks=pytest.mark.slow) for t in envs.dm_control_tasks() if t not in ("cheetah-run", "hopper-stand")
]


@pytest.fixture(scope="module", params=TASKS)
def case(request):
    name = request.param
    env = envs.make(name, backend="mujoco")
    return name, env, jax.jit(env.step)


def _round_state_to_float32(physics) -> None:
    """Makes dm_control's state exactly what a float32 mjx.Data holds, and recomputes step1."""
    d = physics.data.ptr
    for field in ("qpos", "qvel", "act", "qacc_warmstart"):
        arr = getattr(d, field)
        arr[:] = arr.astype(np.float32).astype(np.float64)
    d.time = float(np.float32(d.time))
    mujoco.mj_step1(physics.model.ptr, d)


def test_registered():
    assert "mujoco" in envs.BACKENDS
    env = envs.make("cheetah-run", backend="mujoco")
    assert env.backend == "mujoco"
    # dm_control's own solver options on the host, whatever MJX solver the env uses.
    assert env._physics.host_model.opt.iterations == 100
    assert env.mj_model.opt.iterations == envs.base.SOLVER_SETTINGS["fast"].iterations
    # Only what cheetah's obs and reward read comes back, plus the integration state.
    assert set(env._physics.output_fields) == set(envs.host.STATE_FIELDS) | {"sensordata"}


def test_fields_read_follows_the_dependencies():
    env = envs.make("cheetah-run", backend="mujoco")
    template = env._physics.make_data()
    read = envs.host.fields_read(lambda d: d.xpos[1, 0] * 2.0 + d.qvel.sum(), template, ("xpos", "qvel", "xmat", "cvel"))
    assert read == {"xpos", "qvel"}
    read = envs.host.fields_read(lambda d: jnp.where(d.time > 0, d.qpos[0], 1.0), template, ("qpos", "time", "xmat"))
    assert read == {"qpos", "time"}


def test_step_matches_dm_control(case):
    name, env, step = case
    dm_env = parity.load_dm_control(name, seed=3)
    physics = dm_env.physics
    spec = dm_env.action_spec()
    rng = np.random.RandomState(0)
    dm_env.reset()
    worst_state, worst_obs, worst_reward = 0.0, 0.0, 0.0
    for t in range(30):
        action = rng.uniform(spec.minimum, spec.maximum).astype(np.float32)
        if t % 3 == 0:  # compare from here (a generic, mid-rollout state)
            _round_state_to_float32(physics)
            ours = step(envs.from_dm_control(env, physics, dm_env.task), jnp.asarray(action))
            time_step = dm_env.step(action)
            ref_state = np.concatenate([physics.data.qpos, physics.data.qvel])
            ours_state = np.concatenate([ours.pipeline_state.qpos, ours.pipeline_state.qvel])
            worst_state = max(worst_state, parity.scaled_error(ours_state, ref_state))
            worst_obs = max(
                worst_obs, parity.scaled_error(ours.obs, parity.flat_dm_observation(time_step.observation))
            )
            worst_reward = max(worst_reward, abs(float(ours.reward) - time_step.reward))
        else:
            dm_env.step(action)
    # float32 output rounding is ~6e-8 relative; allow the 1e-5 the issue asks for.
    assert worst_state < 1e-5, worst_state
    assert worst_obs < 1e-5, worst_obs
    assert worst_reward < 1e-5, worst_reward


def test_obs_reward_parity_via_from_dm_control(case):
    name, env, step = case
    errors = parity.rollout_parity(env, name, seeds=[1], n_steps=20, step_fn=step)
    assert max(errors.obs) < 1e-5
    assert max(errors.reward) < 1e-5
    # Unrounded float64 states enter as float32: only that rounding separates the two steps.
    assert max(errors.step_state) < 1e-3, max(errors.step_state)


def test_jit_vmap_batch_and_scan(case):
    name, env, _ = case
    batch = envs.wrappers.wrap(env, batched=True)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.jit(batch.reset)(keys)
    actions = jnp.linspace(-0.5, 0.5, 3 * env.action_size).reshape(3, env.action_size)

    @jax.jit
    def rollout(state):
        def body(s, _):
            s = batch.step(s, actions)
            return s, s.reward
        return jax.lax.scan(body, state, None, length=4)

    final, rewards = rollout(state)
    assert rewards.shape == (4, 3)
    assert np.all(np.isfinite(np.asarray(final.obs)))
    # Each env of the batch equals the same env stepped alone (one callback serves the batch).
    s1 = env.step(jax.tree.map(lambda x: x[1], state), actions[1])
    s_b = jax.jit(batch.step)(state, actions)
    np.testing.assert_allclose(np.asarray(s_b.obs[1]), np.asarray(s1.obs), rtol=1e-6, atol=1e-6)
    # The three envs started from different keys, so they differ.
    assert not np.allclose(np.asarray(final.obs[0]), np.asarray(final.obs[2]))


def test_concurrent_calls_get_their_own_scratch_data():
    """Sharded over devices, several host callbacks run at once (one thread per device). Each call
    must step MjData of its own: two calls held open together see disjoint data sets, and a
    finished call's set is reused by the next."""
    import threading

    from envs import host

    model = envs.make("cartpole-balance", backend="mujoco")._physics.host_model
    pool = host._HostPool(host._by_actuation(model), threads=2)
    both_inside = threading.Barrier(2, timeout=30)
    seen = {}

    def call(name):
        def fn(datas, start, stop):
            if start == 0:  # the first chunk of this call
                seen[name] = [id(d) for d in datas[:3]]
                both_inside.wait()
        pool.map(fn, 3)

    threads = [threading.Thread(target=call, args=(name,)) for name in ("a", "b")]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert set(seen) == {"a", "b"} and not set(seen["a"]) & set(seen["b"])
    pool.map(lambda datas, start, stop: seen.setdefault("c", [id(d) for d in datas[:3]]), 1)
    assert seen["c"] in (seen["a"], seen["b"])  # no new data once the free list has sets


def test_pool_splits_only_work_worth_a_thread():
    """A call with a cost key runs as one chunk until its per-env cost is measured; then it splits
    into as many chunks as hold MIN_CHUNK_SECONDS of thread CPU work each, up to `threads`.
    Cheap envs stay on one thread; a call without a key, or a non-adaptive pool, uses all."""
    import time

    from envs import host

    model = envs.make("cartpole-balance", backend="mujoco")._physics.host_model
    pool = host._HostPool(host._by_actuation(model), threads=4)
    per_env = 1.5 * host.MIN_CHUNK_SECONDS  # of CPU, busy-waited

    def heavy(datas, start, stop):
        for _ in range(start, stop):
            end = time.thread_time() + per_env
            while time.thread_time() < end:
                pass

    assert pool.chunks(8, "heavy") == 1  # not measured yet
    pool.map(heavy, 8, cost_key="heavy")
    assert pool.chunks(8, "heavy") == 4  # 8 x 1.5 / 1 -> 12 chunks' worth, capped at 4 threads
    assert pool.chunks(1, "heavy") == 1
    pool.map(lambda datas, start, stop: None, 8, cost_key="cheap")
    assert pool.chunks(8, "cheap") == 1
    assert pool.chunks(8) == 4
    assert host._HostPool(host._by_actuation(model), threads=4, adaptive=False).chunks(8, "heavy") == 4

    def heavy_python(datas, start, stop):  # as much work, none of it in GIL-releasing calls
        heavy(datas, start, stop)
        return 0.0

    pool.map(heavy_python, 8, cost_key="python")
    assert pool.chunks(8, "python") == 1


def test_host_step_reports_its_gil_free_share(monkeypatch):
    """The Python-loop host step tells the pool how much of its time MuJoCo's own calls took: a
    humanoid's contact-rich step is mostly MuJoCo, so the pool may thread it; the share is a fraction."""
    monkeypatch.setenv("BOXD_HOST_BATCH", "0")
    env = envs.make("humanoid-run", backend="mujoco")
    assert isinstance(env._physics._pool, __import__("envs.host").host._HostPool)
    physics = env._physics
    # Four dm_control resets as the states (test_envs_distribution checks ours are drawn alike): this
    # skips compiling humanoid's reset (~30 s on 2 CPU cores, never cached: it holds host callbacks).
    dm_env = parity.load_dm_control("humanoid-run", seed=0)
    packed = []
    for _ in range(4):
        dm_env.reset()
        packed.append(np.asarray(physics._pack(physics.put(dm_env.physics.data.ptr))))
    packed = np.stack(packed)
    physics._host(packed, mode="step", nstep=env.n_substeps, actuation=True)
    per_env, share = physics._pool._env_seconds[("step", env.n_substeps, True)]
    assert per_env > 0 and 0.5 < share <= 1.0


@pytest.mark.skipif(__import__("envs.host").host.mj_batch is None, reason="mujoco.batch needs MuJoCo >= 4.0")
@pytest.mark.parametrize("name", [
    "cheetah-run",
    # Slow: humanoid's and finger's batch-vs-loop equality runs the same code as cheetah's (Euler
    # integrator, contacts, settling reset), which stays in CI; cartpole covers the RK4 path.
    pytest.param("humanoid-run", marks=pytest.mark.slow),
    pytest.param("finger-turn_hard", marks=pytest.mark.slow),
    "cartpole-balance",
])
def test_batch_stepping_equals_the_python_loop_bitwise(name, monkeypatch):
    """The host step through `mujoco.batch` (C++ threads) and through the Python loop over one
    MjData per env give the same bits: resets (cheetah's 200 settling steps, the reset-time
    forward without actuation), then random-action steps, on 4 envs split over 2 threads;
    cartpole is the RK4 model, whose legacy step the loop runs differently."""
    monkeypatch.setenv("BOXD_HOST_THREADS", "2")
    monkeypatch.setenv("BOXD_HOST_BATCH", "0")
    loop = envs.make(name, backend="mujoco")
    monkeypatch.setenv("BOXD_HOST_BATCH", "1")
    batched = envs.make(name, backend="mujoco")
    from envs import host

    assert isinstance(loop._physics._pool, host._HostPool) and isinstance(batched._physics._pool, host._BatchPool)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    states = [jax.jit(jax.vmap(env.reset))(keys) for env in (loop, batched)]
    steps = [jax.jit(jax.vmap(env.step)) for env in (loop, batched)]
    actions = jax.random.uniform(jax.random.PRNGKey(4), (8, 4, loop.action_size), minval=-1.0, maxval=1.0)
    for t in range(9):
        a, b = states
        for field in ("obs", "reward"):
            np.testing.assert_array_equal(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), f"{field} at {t}")
        for field in loop._physics.output_fields:
            x, y = (host._get(s.pipeline_state, field) for s in states)
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), f"{field} at {t}")
        if t < 8:
            states = [step(s, actions[t]) for step, s in zip(steps, states)]


@pytest.mark.skipif(__import__("envs.host").host.mj_batch is None, reason="mujoco.batch needs MuJoCo >= 4.0")
def test_batch_pool_lends_each_batch_to_one_call():
    """Calls held open together (one per device when seeds are sharded) get different Batches of
    their size; a returned Batch is lent again; sizes and actuation settings do not mix."""
    from envs import host

    physics = envs.make("cartpole-balance", backend="mujoco")._physics
    pool = host._BatchPool(host._by_actuation(physics.host_model), threads=4)
    a, b = pool.acquire(3, True), pool.acquire(3, True)
    assert a is not b and a.nsim == b.nsim == 3
    assert pool.nthread(3) == 1 and pool.nthread(10) == 4 and pool.nthread(1) == 1
    pool.release(3, True, a)
    assert pool.acquire(3, True) is a
    assert pool.acquire(3, False) is not a and pool.acquire(5, True).nsim == 5
    assert host._BatchPool(pool.models, threads=3, fixed=True).nthread(100) == 3


def test_cpu_callback_writes_in_place_and_steps_as_pure_callback(monkeypatch):
    """On the CPU the host step is XLA's in-place buffer callback, and it gives the same bits as
    `jax.pure_callback` ($BOXD_HOST_CALLBACK=pure): resets, then random-action steps on 3 envs."""
    monkeypatch.setenv("BOXD_HOST_CALLBACK", "pure")
    pure = envs.make("cheetah-run", backend="mujoco")
    monkeypatch.setenv("BOXD_HOST_CALLBACK", "buffer")
    in_place = envs.make("cheetah-run", backend="mujoco")
    keys = jax.random.split(jax.random.PRNGKey(5), 3)
    steps = [jax.jit(jax.vmap(env.step)) for env in (pure, in_place)]
    for step, target in zip(steps, ("xla_ffi_python_cpu_callback", "xla_buffer_python_cpu_callback")):
        hlo = step.lower(jax.vmap(pure.reset)(keys), jnp.zeros((3, pure.action_size))).compile().as_text()
        assert f'custom_call_target="{target}"' in hlo
        assert hlo.count("python_cpu_callback") == 1
    states = [jax.jit(jax.vmap(env.reset))(keys) for env in (pure, in_place)]
    actions = jax.random.uniform(jax.random.PRNGKey(6), (4, 3, pure.action_size), minval=-1.0, maxval=1.0)
    for a in actions:
        states = [step(s, a) for step, s in zip(steps, states)]
        for x, y in zip(jax.tree.leaves(states[0]), jax.tree.leaves(states[1])):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    monkeypatch.setenv("BOXD_HOST_CALLBACK", "auto")  # the default: in place on the CPU
    step = jax.jit(jax.vmap(envs.make("cheetah-run", backend="mujoco").step))
    hlo = step.lower(states[0], actions[0]).compile().as_text()
    assert 'custom_call_target="xla_buffer_python_cpu_callback"' in hlo
    monkeypatch.setenv("BOXD_HOST_CALLBACK", "inplace")
    with pytest.raises(ValueError, match="BOXD_HOST_CALLBACK='inplace': choose one of auto, buffer, pure"):
        envs.make("cheetah-run", backend="mujoco")


def test_gpu_lowering_copies_through_cuda_by_default(monkeypatch):
    """Lowered for a CUDA GPU, the default (`auto`) step is the buffer callback that copies through
    the CUDA runtime (found here or not: a stand-in is given), not `jax.pure_callback`; with several
    GPUs only `buffer` asks for the copies."""
    copies = envs.host.CudaCopies(_FakeCudaRuntime())
    monkeypatch.setattr(envs.host, "cuda_copies", lambda: copies)
    for gpus, chosen in ((1, {"auto": copies, "buffer": copies}), (2, {"auto": None, "buffer": copies})):
        monkeypatch.setattr(envs.host, "_gpu_count", lambda: gpus)
        assert {mode: envs.host.gpu_copies(mode) for mode in envs.host.HOST_CALLBACKS} == dict(chosen, pure=None)
    monkeypatch.setattr(envs.host, "_gpu_count", lambda: 1)
    monkeypatch.setenv("BOXD_HOST_CALLBACK", "auto")
    env = envs.make("cheetah-run", backend="mujoco")
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(5), 3))
    traced = jax.jit(jax.vmap(env.step)).trace(states, jnp.zeros((3, env.action_size)))
    for platform, target in (("cuda", "xla_buffer_python_gpu_callback"), ("cpu", "xla_buffer_python_cpu_callback")):
        calls = re.findall(r"custom_call @(\w+)", traced.lower(lowering_platforms=(platform,)).as_text())
        assert calls == [target], (platform, calls)


class _FakeCudaRuntime:
    """cudaMemcpyAsync as a host memmove (the 'device' buffers below are host memory), and a log."""

    def __init__(self, error: int = 0):
        self.calls, self.error = [], error

    def cudaMemcpyAsync(self, dst, src, nbytes, kind, stream):
        import ctypes

        ctypes.memmove(dst, src, nbytes)
        self.calls.append(("copy", kind, nbytes, stream))
        return self.error

    def cudaStreamSynchronize(self, stream):
        self.calls.append(("sync", stream))
        return 0


class _FakeGpuBuffer:
    def __init__(self, array):
        self.array, self.shape, self.dtype = array, array.shape, array.dtype
        self.__cuda_array_interface__ = {"data": (array.ctypes.data, False), "shape": array.shape}


def test_gpu_callback_copies_on_the_stream_and_writes_the_result():
    """The GPU step's callback (`CudaCopies.callback`) copies the input to the host, runs the host
    function and copies its result into XLA's output buffer, on XLA's stream, each copy waited for."""
    from envs.host import CudaCopies

    lib = _FakeCudaRuntime()
    x = np.arange(12, dtype=np.float32).reshape(3, 4)
    out = np.zeros((3, 2), np.float32)
    ctx = type("Ctx", (), {"stream": 7})()
    seen = []

    def host_fn(a):
        seen.append(a.copy())
        return a[:, :2] * 2.0

    CudaCopies(lib).callback(host_fn)(ctx, _FakeGpuBuffer(out), _FakeGpuBuffer(x))
    np.testing.assert_array_equal(seen[0], x)
    np.testing.assert_array_equal(out, x[:, :2] * 2.0)
    assert lib.calls == [("copy", CudaCopies.D2H, x.nbytes, 7), ("sync", 7),
                         ("copy", CudaCopies.H2D, out.nbytes, 7), ("sync", 7)]
    with pytest.raises(RuntimeError, match="cudaMemcpyAsync failed with CUDA error 700"):
        CudaCopies(_FakeCudaRuntime(error=700)).to_host(_FakeGpuBuffer(x), 7)
