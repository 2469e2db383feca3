"""Host physics backend (name "mujoco"): MuJoCo C in float64 on CPU threads, called from JAX.

`MujocoPhysics` has the methods of `envs.base.MjxPhysics` (`make_data`, `put`, `forward`, `step`,
plus `model`/`mj_model`), so every task file's observation and reward code runs unchanged on the
`mjx.Data` fields it fills. `step` and `forward` are host callbacks with
`vmap_method="broadcast_all"`: under `vmap` (the trainer's batch of seeds, the evaluator's
seeds x episodes) one callback receives the whole batch. The callback writes its result into XLA's
own buffer (`buffer_callback`) on the CPU, at a tenth of a `jax.pure_callback`'s round trip
(`benchmarks/callback_ab.py`), and on one CUDA GPU it copies the buffers itself on XLA's stream
through the CUDA runtime (`CudaCopies`, `gpu_copies`); $BOXD_HOST_CALLBACK=pure keeps
`jax.pure_callback` (`host_callback`). `step_begin`/`step_end` keep `jax.pure_callback`. With
MuJoCo >= 4.0 a `mujoco.batch.Batch` steps it: the inputs of all envs go into its state rows in
one numpy write per field, one call steps every env on C++ threads (no Python, no GIL per env),
and the outputs come back one numpy read per field (`_BatchPool`). Otherwise, or with
$BOXD_HOST_BATCH=0, a Python loop over one `MjData` per env runs on a thread pool (`_HostPool`);
MuJoCo's bindings release the GIL inside `mj_step`, `mj_step1`, `mj_step2` and `mj_forward`, so
its chunks overlap only there. The two paths give the same bits, as do the two callbacks
(tests/test_envs_host.py).

Model. The host steps dm_control's *unedited* model with dm_control's own solver options (the
"faithful" setting, e.g. finger's 200 iterations): `ModelEdit`s exist only because MJX lacks some
features (the energy flag, fish's ellipsoid/box collisions), and the env's `solver` setting exists
only to make MJX cheap. The host model is loaded from the constructing env's `_xml_and_assets()`;
its sizes (nq, nv, na, nu, nbody, ngeom, nsite, nsensordata) are checked against the MJX model.

Step semantics (dm_control's legacy `Physics.step(n)`, non-RK4): for each env the host
  1. sets the integration state from the JAX data: qpos, qvel, act, ctrl, qacc_warmstart, time
     (qfrc_applied, xfrc_applied and mocap poses too);
  2. runs `mj_step1` — dm_control's MjData already holds the step1 stage of this state; it is a
     deterministic function of the state, so recomputing it reproduces that data exactly;
  3. runs `mj_step2`, `n - 1` x `mj_step`, then `mj_step1` (RK4: `n` x `mj_step`, then `mj_step1`);
  4. returns the fields in `OUTPUT_FIELDS` (every field obs/reward code and the next step read, and
     the usual derived quantities), cast to the template's float32 and written with `.replace`.
The state crosses the callback in float32 (the device's dtype), so consecutive steps differ from
a float64-throughout dm_control run only by that rounding of the state once per control step.

Only what is read crosses back. When the env binds itself (`DMCEnv.__init__` calls `bind`), the
backend traces the task's observation and reward code once and returns, of `OUTPUT_FIELDS`, only
the fields that code reads, plus the integration state (`STATE_FIELDS`). Every other field of the
returned `mjx.Data` keeps the template's (reset-time) value: contacts, constraint rows and, e.g.,
`cvel` on a task whose obs and reward do not read it. Inputs and outputs each cross as one packed
float32 array per env, so a step is one device-to-host and one host-to-device copy, whatever the
number of fields.

Reset. `DMCEnv.reset` and the tasks' `_initialize_episode` run unchanged: the rejection-sampling
tasks (finger, humanoid, quadruped) test contacts with `mjx.kinematics`/`mjx.collision` on the MJX
model of the same XML (positions only, so the solver setting does not matter and the sampled
distribution is dm_control's, as the env tests check); the base class's `after_reset` forward and
cheetah's 200 settling steps call this backend, so they run in MuJoCo C with dm_control's exact
physics. Under the batched auto-reset wrapper the reset is a real `lax.cond` branch, so its host
work is paid only on steps where an episode ends.
"""

from __future__ import annotations

import concurrent.futures
import functools
import os
import threading
import time
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

try:  # MuJoCo >= 4.0: many simulations of one model stepped on C++ threads, outside the GIL
    from mujoco import batch as mj_batch
except ImportError:  # pragma: no cover - older MuJoCo: the Python loop of _HostPool
    mj_batch = None

try:  # jax >= 0.7: a callback that writes its result into XLA's buffer, without pure_callback's copies
    from jax.experimental.buffer_callback import buffer_callback
except ImportError:  # pragma: no cover
    buffer_callback = None

from envs import base

# Fields set on the host from the JAX data before a step or forward (the integration state).
INPUT_FIELDS: tuple[str, ...] = (
    "qpos", "qvel", "act", "ctrl", "qacc_warmstart", "time",
    "qfrc_applied", "xfrc_applied", "mocap_pos", "mocap_quat",
)

# Fields written back. `_impl.` ones live in the backend-specific part of mjx.Data.
OUTPUT_FIELDS: tuple[str, ...] = (
    "qpos", "qvel", "act", "qacc_warmstart", "time", "qacc", "act_dot", "sensordata",
    "xpos", "xquat", "xmat", "xipos", "ximat", "xanchor", "xaxis", "ten_length",
    "geom_xpos", "geom_xmat", "site_xpos", "site_xmat", "cam_xpos", "cam_xmat",
    "subtree_com", "cvel", "cdof", "cdof_dot", "qfrc_bias", "qfrc_passive", "qfrc_actuator",
    "actuator_force", "actuator_length", "qfrc_smooth", "qacc_smooth", "qfrc_constraint",
    "_impl.cinert", "_impl.actuator_velocity", "_impl.subtree_linvel", "_impl.subtree_angmom",
    "_impl.cfrc_ext", "_impl.cacc", "_impl.cfrc_int",
)

# Always returned: what the next step's inputs and the time limit are made of.
STATE_FIELDS: tuple[str, ...] = ("qpos", "qvel", "act", "qacc_warmstart", "time")

# A chunk of envs is handed to another thread only if it holds at least this much host work (thread
# CPU seconds): below it, the GIL hand-offs cost more than the parallel MuJoCo saves (_HostPool).
MIN_CHUNK_SECONDS = 2e-3
# ... and only if MuJoCo's own calls (which release the GIL) are at least this share of the work:
# the rest is Python, which runs one thread at a time and makes the threads hand the GIL to each
# other around every call (the measured shares per task: docs/performance.md, "the pool").
MIN_FREE_SHARE = 0.8

_SIZES = ("nq", "nv", "na", "nu", "nbody", "ngeom", "nsite", "nsensordata", "nmocap", "ncam")


def default_threads() -> int:
    """Worker threads: $BOXD_HOST_THREADS, else the CPUs this process may use."""
    env = os.environ.get("BOXD_HOST_THREADS")
    if env:
        return max(1, int(env))
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - non-Linux
        return max(1, os.cpu_count() or 1)


def _get(data, field: str):
    if field.startswith("_impl."):
        return getattr(data._impl, field[len("_impl."):], None)
    return getattr(data, field, None)


def faithful_host_model(env: base.DMCEnv) -> mujoco.MjModel:
    """dm_control's model for `env`, with no MJX edits and dm_control's own solver options."""
    return base.load_model(*env._xml_and_assets(), (), base.SOLVER_SETTINGS["faithful"])


class _HostPool:
    """Scratch `MjData`s and a persistent thread pool over chunks of envs.

    Every call sets each env's whole integration state before stepping, so an `MjData` holds no
    state between calls: it is scratch. Calls may run at once (one per device when seeds are
    sharded over several devices, each device's callback on its own thread), so each call takes a
    set of datas of its own from a free list and gives it back after; a shared set would let two
    devices step each other's envs.

    How many chunks. The per-env Python around each `mj_*` call holds the GIL, so a chunk handed to
    another thread pays a GIL hand-off for every call it makes; with little work per chunk, threads
    make a call slower (measured: docs/performance.md). A call with a `cost_key` (the host
    step passes its mode and substeps) therefore splits into as many chunks as give each at least
    `MIN_CHUNK_SECONDS` of work, up to `threads`, from the per-env thread CPU time measured on its
    earlier calls (a running mean per key; the first call runs as one chunk to measure it), and only
    if `fn` reports (by returning it) that at least `MIN_FREE_SHARE` of that time was spent inside
    MuJoCo's GIL-releasing calls. `adaptive=False`, or a call without a key, always uses `threads`
    chunks."""

    def __init__(self, models: dict[bool, mujoco.MjModel], threads: int, adaptive: bool = True):
        self.models = models  # by actuation (`_by_actuation`)
        self.adaptive = adaptive
        self._env_seconds: dict = {}  # cost_key -> running mean of (thread CPU s per env, GIL-free share)
        self.threads = threads
        self._free: list[list[mujoco.MjData]] = []  # data sets not in use by any call
        self._lock = threading.Lock()
        self._executor = None

    def chunks(self, n: int, cost_key=None) -> int:
        """How many chunks a call of n envs with this `cost_key` is split into (see the class)."""
        if not self.adaptive or cost_key is None:
            return max(1, min(self.threads, n))
        cost = self._env_seconds.get(cost_key)
        if cost is None:
            return 1  # measure first
        per_env, free_share = cost
        if free_share < MIN_FREE_SHARE:
            return 1
        return max(1, min(self.threads, n, int(n * per_env / MIN_CHUNK_SECONDS)))

    def map(self, fn, n: int, cost_key=None) -> None:
        """fn(datas, start, stop) over chunks covering range(n) (`chunks` of them, in parallel when
        more than one); `datas` is this call's own list of (at least) n MjData. `fn` may return
        the seconds its chunk spent in GIL-releasing calls (None: all of it)."""
        chunks = self.chunks(n, cost_key)
        with self._lock:
            datas = self._free.pop() if self._free else []
            if self._executor is None and chunks > 1:
                self._executor = concurrent.futures.ThreadPoolExecutor(
                    max_workers=self.threads, thread_name_prefix="boxd-host-physics"
                )
        cpu, free = [], []  # per chunk: thread CPU seconds, seconds in GIL-releasing calls

        def timed(a: int, b: int) -> None:
            tick = time.thread_time()
            released = fn(datas, a, b)
            cpu.append(time.thread_time() - tick)
            free.append(cpu[-1] if released is None else released)

        try:
            while len(datas) < n:
                datas.append(mujoco.MjData(self.models[True]))
            if chunks <= 1:
                timed(0, n)
            else:
                bounds = np.linspace(0, n, chunks + 1).astype(int)
                futures = [self._executor.submit(timed, int(a), int(b))
                           for a, b in zip(bounds[:-1], bounds[1:]) if b > a]
                errors = [f.exception() for f in futures]  # waits for every chunk before `datas` is given back
                for error in errors:
                    if error is not None:
                        raise error
        finally:
            with self._lock:
                self._free.append(datas)
        if cost_key is not None and n > 0:
            new = np.array([sum(cpu) / n, min(1.0, sum(free) / max(sum(cpu), 1e-12))])
            old = self._env_seconds.get(cost_key)
            self._env_seconds[cost_key] = new if old is None else 0.9 * old + 0.1 * new


HOST_CALLBACKS = ("auto", "buffer", "pure")


def host_callback() -> str:
    """How a step's callback is made ($BOXD_HOST_CALLBACK, read per env): `auto` (the default) and
    `buffer` write into XLA's buffer (`buffer_callback`: in place on the CPU, through `CudaCopies`
    on a CUDA GPU, as `gpu_copies` says; `jax.pure_callback` on other platforms), and `pure` is
    `jax.pure_callback` everywhere."""
    mode = os.environ.get("BOXD_HOST_CALLBACK", "auto")
    if mode not in HOST_CALLBACKS:
        raise ValueError(f"BOXD_HOST_CALLBACK={mode!r}: choose one of {', '.join(HOST_CALLBACKS)}")
    return mode


class CudaCopies:
    """Copies between a GPU `buffer_callback`'s buffers and host arrays, on XLA's stream, through the
    CUDA runtime library (`lib`: a ctypes handle, or anything with its two functions)."""

    D2H, H2D = 2, 1  # cudaMemcpyKind

    def __init__(self, lib):
        self.lib = lib

    def _copy(self, dst: int, src: int, nbytes: int, kind: int, stream) -> None:
        _check("cudaMemcpyAsync", self.lib.cudaMemcpyAsync(dst, src, nbytes, kind, stream))
        _check("cudaStreamSynchronize", self.lib.cudaStreamSynchronize(stream))

    def to_host(self, buffer, stream) -> np.ndarray:
        host = np.empty(buffer.shape, np.dtype(buffer.dtype))
        self._copy(host.ctypes.data, buffer.__cuda_array_interface__["data"][0], host.nbytes, self.D2H, stream)
        return host

    def to_device(self, array: np.ndarray, buffer, stream) -> None:
        """Synchronous: `array` may go once this returns."""
        array = np.ascontiguousarray(array, np.dtype(buffer.dtype)).reshape(buffer.shape)
        self._copy(buffer.__cuda_array_interface__["data"][0], array.ctypes.data, array.nbytes, self.H2D, stream)

    def callback(self, host_fn):
        """A `buffer_callback` body that runs `host_fn` (numpy in, numpy out) on the GPU buffers."""
        def through_copies(ctx, out, x):
            self.to_device(host_fn(self.to_host(x, ctx.stream)), out, ctx.stream)
        return through_copies


def _check(name: str, err: int) -> None:
    if err:
        raise RuntimeError(f"host physics: {name} failed with CUDA error {err}")


def gpu_copies(mode: str) -> CudaCopies | None:
    """The copies a CUDA GPU's step makes under `mode`, or None for `jax.pure_callback`: with `buffer`,
    and with `auto` where the process has one GPU (several GPUs' callbacks, each on its device's
    own thread, have not been run through the copies)."""
    if mode == "pure" or (mode == "auto" and _gpu_count() != 1):
        return None
    return cuda_copies()


def host_call(host_fn, spec: jax.ShapeDtypeStruct, mode: str):
    """`x -> host_fn(x)` (numpy in, numpy out) called from compiled code under `mode`
    (`host_callback`), picked per platform as it lowers: on the CPU a `buffer_callback` writing in
    place (its buffers are host memory), on a CUDA GPU one through `gpu_copies` where they say so,
    elsewhere `jax.pure_callback`. Batched under `vmap`: one call receives the whole batch."""
    def pure(x):
        return jax.pure_callback(host_fn, spec, x, vmap_method="broadcast_all")

    if mode == "pure" or buffer_callback is None:
        return pure

    def in_place(ctx, out, x):
        np.asarray(out)[...] = host_fn(np.asarray(x))

    def through(fn):
        return lambda x: buffer_callback(fn, spec, vmap_method="broadcast_all")(x)

    branches = {"default": pure, "cpu": through(in_place)}
    cuda = gpu_copies(mode)
    if cuda is not None:
        branches["cuda"] = through(cuda.callback(host_fn))
    return lambda x: jax.lax.platform_dependent(x, **branches)


def _gpu_count() -> int:
    try:
        return len(jax.devices("cuda"))
    except RuntimeError:  # no CUDA backend in this process
        return 0


@functools.cache
def cuda_copies() -> CudaCopies | None:
    """`CudaCopies` over the CUDA runtime that JAX's CUDA plugin ships (or the system's); None
    where there is none, and a GPU's step then stays a `jax.pure_callback`."""
    import ctypes
    import glob
    import sys

    shipped = sorted(p for d in sys.path for p in glob.glob(os.path.join(d, "nvidia", "*", "lib", "libcudart.so*")))
    for name in shipped + ["libcudart.so"]:
        try:
            lib = ctypes.CDLL(name)
        except OSError:
            continue
        lib.cudaMemcpyAsync.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int,
                                        ctypes.c_void_p]
        lib.cudaStreamSynchronize.argtypes = [ctypes.c_void_p]
        return CudaCopies(lib)
    return None


def use_batch() -> bool:
    """Step through `mujoco.batch` (C++ threads) unless $BOXD_HOST_BATCH=0 or MuJoCo lacks it."""
    return mj_batch is not None and os.environ.get("BOXD_HOST_BATCH", "1") != "0"


class _BatchPool:
    """`mujoco.batch.Batch`es of the host model, per (number of envs, actuation), lent to one call at
    a time (a Batch must not be used from two threads at once; calls of several devices may run
    together). A Batch steps its simulations on C++ threads, with no Python and no GIL per env;
    each simulation is a state row (mjSTATE_INTEGRATION) loaded into a per-thread MjData, so the
    results are bit-identical to stepping one MjData per env (MuJoCo's own guarantee, and our
    parity tests). The model without actuation serves dm_control's reset-time forward."""

    def __init__(self, models: dict[bool, mujoco.MjModel], threads: int, fixed: bool = False):
        self.models = models  # by actuation (`_by_actuation`)
        self.threads = threads
        self.fixed = fixed  # every call on exactly `threads` threads (benchmarks)
        self._free: dict[tuple[int, bool], list] = {}
        self._lock = threading.Lock()

    def nthread(self, n: int) -> int:
        """C++ threads for a call of n envs: about two envs per thread, at most `threads` (a batch
        of 10 was fastest on 4 of 16 threads, slower on all 16: docs/performance.md)."""
        return self.threads if self.fixed else max(1, min(self.threads, n // 2))

    def acquire(self, n: int, actuation: bool):
        with self._lock:
            free = self._free.setdefault((n, actuation), [])
            if free:
                return free.pop()
        return mj_batch.Batch(self.models[actuation], n, self.nthread(n))

    def release(self, n: int, actuation: bool, b) -> None:
        with self._lock:
            self._free[(n, actuation)].append(b)


def _by_actuation(model: mujoco.MjModel) -> dict[bool, mujoco.MjModel]:
    """{True: model, False: a copy with actuation disabled} (dm_control's reset-time forward)."""
    off = _copy_model(model)
    off.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    return {True: model, False: off}


def _copy_model(model: mujoco.MjModel) -> mujoco.MjModel:
    import copy

    return copy.copy(model)


class MujocoPhysics:
    """dm_control `Physics` semantics in MuJoCo C (float64, host threads) on `mjx.Data` pytrees."""

    name = "mujoco"

    def __init__(
        self,
        mj_model: mujoco.MjModel,
        host_model: mujoco.MjModel | None = None,
        threads: int | None = None,
    ):
        self.mj_model = mj_model  # the env's (MJX-edited, solver-set) model, for MJX-side resets
        self.model = mjx.put_model(mj_model)
        self._template = mjx.make_data(self.model)
        self._threads = threads or default_threads()
        self._jobs: dict[int, concurrent.futures.Future] = {}  # step_begin's running jobs, by ticket
        self._jobs_lock = threading.Lock()
        self._job_count = 0
        self._dispatcher = None
        self._callback = host_callback()  # validated even where only pure_callback exists
        self._set_host_model(host_model if host_model is not None else _copy_model(mj_model))
        self._set_outputs(OUTPUT_FIELDS)

    def bind(self, env: base.DMCEnv) -> None:
        """Called by the env at the end of its __init__: step dm_control's unedited model with its
        own solver, and return only what the env's observation and reward read."""
        self._set_host_model(faithful_host_model(env))
        info = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info  # task variables (targets)
        read = fields_read(env._observe, self._template, self._outputs, info)
        self._set_outputs(tuple(f for f in self._outputs if f in STATE_FIELDS or f in read))

    def _set_host_model(self, host_model: mujoco.MjModel) -> None:
        for size in _SIZES:
            if getattr(host_model, size) != getattr(self.mj_model, size):
                raise ValueError(
                    f"host model and MJX model differ in {size}: "
                    f"{getattr(host_model, size)} vs {getattr(self.mj_model, size)}"
                )
        self.host_model = host_model
        self._is_rk4 = host_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        models = _by_actuation(host_model)
        self._pool = _BatchPool(models, self._threads) if use_batch() else _HostPool(models, self._threads)
        probe = mujoco.MjData(host_model)
        self._inputs = tuple(
            f for f in INPUT_FIELDS if _get(self._template, f) is not None and hasattr(probe, f)
        )
        self._in_layout = _layout(self._template, self._inputs)
        self._in_time = _start_of(self._inputs, self._in_layout, "time")

    def _set_outputs(self, fields: Sequence[str]) -> None:
        probe = mujoco.MjData(self.host_model)
        self._outputs = tuple(
            f for f in fields
            if _get(self._template, f) is not None and hasattr(probe, f.split(".")[-1])
            and np.size(_get(self._template, f)) == np.size(getattr(probe, f.split(".")[-1]))
        )
        self._out_layout = _layout(self._template, self._outputs)
        self._out_time = _start_of(self._outputs, self._out_layout, "time")
        self._view_cache: dict = {}  # MjData -> (setters, getters) for this layout (`_views`)

    @property
    def output_fields(self) -> tuple[str, ...]:
        """The mjx.Data fields a step or forward writes; the others keep the template's values."""
        return self._outputs

    # -- data construction (as MjxPhysics) --------------------------------------------------

    def make_data(self) -> mjx.Data:
        return self._template

    def put(self, mj_data: mujoco.MjData) -> mjx.Data:
        data = mjx.put_data(self.mj_model, mj_data)
        return jax.tree.map(
            lambda t, x: jnp.asarray(x, dtype=t.dtype).reshape(t.shape), self._template, data
        )

    # -- dm_control Physics API -------------------------------------------------------------

    def forward(self, data: mjx.Data, actuation: bool = True) -> mjx.Data:
        """mj_forward on the host; `actuation=False` mirrors dm_control's reset/after_reset."""
        return self._call(data, functools.partial(self._host, mode="forward", nstep=0, actuation=actuation))

    def refresh(self, data: mjx.Data) -> mjx.Data:
        """As `MjxPhysics.refresh`; nothing to do here: every host step recomputes mj_step1 from the
        state it is given (step 2 of the module docstring)."""
        return data

    def step(self, data: mjx.Data, nstep: int) -> mjx.Data:
        """dm_control `Physics.step(nstep)` (legacy_step) on the host."""
        return self._call(data, functools.partial(self._host, mode="step", nstep=int(nstep), actuation=True))

    def step_begin(self, data: mjx.Data, nstep: int) -> jax.Array:
        """Starts `step` on the host threads and returns at once with a ticket ([] int32 per env).

        Device work ordered between this and `step_end` (`jax.lax.optimization_barrier` on the
        ticket, as the trainer's `overlap` does) runs while the host steps. The pair returns
        exactly what `step` returns."""
        host_fn = functools.partial(self._host, mode="step", nstep=int(nstep), actuation=True)
        ticket = jax.ShapeDtypeStruct((), jnp.int32)
        return jax.pure_callback(functools.partial(self._start, host_fn), ticket, self._pack(data),
                                 vmap_method="broadcast_all")

    def step_end(self, data: mjx.Data, ticket: jax.Array) -> mjx.Data:
        """Waits for the job of `ticket` and writes its outputs into `data` (as `step`)."""
        spec = jax.ShapeDtypeStruct((self._out_layout.size,), jnp.float32)
        return self._unpack(data, jax.pure_callback(self._finish, spec, ticket, vmap_method="broadcast_all"))

    # -- the callbacks ----------------------------------------------------------------------

    def _pack(self, data: mjx.Data) -> jax.Array:
        return jnp.concatenate([jnp.ravel(_get(data, f)).astype(jnp.float32) for f in self._inputs])

    def _call(self, data: mjx.Data, host_fn) -> mjx.Data:
        spec = jax.ShapeDtypeStruct((self._out_layout.size,), jnp.float32)
        return self._unpack(data, host_call(host_fn, spec, self._callback)(self._pack(data)))

    def _start(self, host_fn, packed):
        """Host side of `step_begin`: copies the inputs (XLA may reuse their buffer once this
        returns), queues the job on the dispatcher thread and returns its ticket for every env."""
        packed = np.array(packed, copy=True)
        with self._jobs_lock:
            self._job_count += 1
            ticket = self._job_count % (2**31 - 1)
            if self._dispatcher is None:
                self._dispatcher = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="boxd-host-dispatch")
            self._jobs[ticket] = self._dispatcher.submit(host_fn, packed)
        return np.full(packed.shape[:-1], ticket, np.int32)

    def _finish(self, tickets):
        tickets = np.asarray(tickets)
        ticket = int(tickets.flat[0])
        with self._jobs_lock:
            job = self._jobs.pop(ticket, None)
        if job is None or not np.all(tickets == ticket):
            raise RuntimeError(f"host physics: no pending step for ticket {ticket} (step_end without step_begin?)")
        return job.result()

    def _unpack(self, data: mjx.Data, flat: jax.Array) -> mjx.Data:
        top, impl = {}, {}
        for f, (a, b) in zip(self._outputs, self._out_layout.bounds):
            t = _get(self._template, f)
            value = flat[..., a:b].reshape(flat.shape[:-1] + t.shape).astype(t.dtype)
            if f.startswith("_impl."):
                impl[f[len("_impl."):]] = value
            else:
                top[f] = value
        if impl:
            top["_impl"] = data._impl.replace(**impl)
        return data.replace(**top)

    def _views(self, d: mujoco.MjData) -> tuple[list, list]:
        """(setter, getter) lists of (flat numpy view into `d`, start, stop) for the packed input
        and output layouts (`time`, a scalar, is set and read apart). Built once per MjData (the
        views share its memory): no `getattr` per field, env and step, which was a fifth of the
        host work of 10 cheetahs on the CPU."""
        views = self._view_cache.get(d)
        if views is None:
            def flat(f):
                return getattr(d, f.split(".")[-1]).reshape(-1)
            views = self._view_cache[d] = (
                [(flat(f), a, b) for f, (a, b) in zip(self._inputs, self._in_layout.bounds) if b > a and f != "time"],
                [(flat(f), a, b) for f, (a, b) in zip(self._outputs, self._out_layout.bounds) if b > a and f != "time"],
            )
        return views

    def _host(self, packed, *, mode: str, nstep: int, actuation: bool):
        """Runs on the host: `packed` is [*batch, inputs] float32; returns [*batch, outputs]."""
        packed = np.asarray(packed)
        batch_shape = packed.shape[:-1]
        n = int(np.prod(batch_shape, dtype=np.int64))
        flat_in = packed.reshape(n, -1).astype(np.float64)
        out = np.empty((n, self._out_layout.size), np.float64)
        pool = self._pool
        if isinstance(pool, _BatchPool):
            self._host_batch(pool, flat_in, out, mode=mode, nstep=nstep, actuation=actuation)
            return out.astype(np.float32).reshape(batch_shape + (self._out_layout.size,))
        m = pool.models[actuation]
        rk4 = self._is_rk4
        views = self._views

        def run(datas, start: int, stop: int) -> float:
            in_mujoco = 0.0  # seconds inside MuJoCo's calls, which release the GIL
            for i in range(start, stop):
                d, row, dst = datas[i], flat_in[i], out[i]
                setters, getters = views(d)
                if self._in_time is not None:
                    d.time = row[self._in_time]
                for view, a, b in setters:
                    view[:] = row[a:b]
                tick = time.perf_counter()
                if mode == "forward":
                    mujoco.mj_forward(m, d)
                elif rk4:
                    for _ in range(nstep):
                        mujoco.mj_step(m, d)
                    mujoco.mj_step1(m, d)
                else:
                    mujoco.mj_step1(m, d)  # the stage dm_control's data already holds
                    mujoco.mj_step2(m, d)
                    for _ in range(nstep - 1):
                        mujoco.mj_step(m, d)
                    mujoco.mj_step1(m, d)
                in_mujoco += time.perf_counter() - tick
                for view, a, b in getters:
                    dst[a:b] = view
                if self._out_time is not None:
                    dst[self._out_time] = d.time
            return in_mujoco

        pool.map(run, n, cost_key=(mode, nstep, actuation))
        return out.astype(np.float32).reshape(batch_shape + (self._out_layout.size,))

    def _host_batch(self, pool: "_BatchPool", flat_in: np.ndarray, out: np.ndarray, *, mode: str, nstep: int,
                    actuation: bool) -> None:
        """`_host` through a `mujoco.batch.Batch`: the inputs go into its state rows for all envs at
        once, one call steps them all on C++ threads, and the outputs come back field by field.

        `Batch.step(nstep, stage=mjSTAGE_VEL)` is dm_control's legacy step: `nstep` x `mj_step`
        (for a non-RK4 model the same as `mj_step2`, `nstep - 1` x `mj_step`, from data whose
        step1 stage is current), then the position and velocity stages at the new state, as
        `mj_step1` computes them."""
        n = flat_in.shape[0]
        b = pool.acquire(n, actuation)
        try:
            for f, (lo, hi) in zip(self._inputs, self._in_layout.bounds):
                field = b.bind(f.split(".")[-1])
                field[...] = flat_in[:, lo:hi].reshape(field.shape)
            # Bound before the call: a Batch copies out only the derived fields bound when it runs.
            outputs = [(b.bind(f.split(".")[-1]), lo, hi) for f, (lo, hi) in zip(self._outputs, self._out_layout.bounds)]
            if mode == "forward":
                b.forward()
            else:
                b.step(nstep=nstep, stage=mujoco.mjtStage.mjSTAGE_VEL)
            for field, lo, hi in outputs:
                out[:, lo:hi] = field.reshape(n, -1)
        finally:
            pool.release(n, actuation, b)


def _start_of(fields: Sequence[str], layout, name: str) -> int | None:
    """Where scalar field `name` sits in a packed vector, or None if it is not packed."""
    return layout.bounds[fields.index(name)][0] if name in fields else None


class _Layout:
    """Where each field lives in a packed per-env float32 vector."""

    def __init__(self, sizes: Sequence[int]):
        ends = np.cumsum([0, *sizes])
        self.bounds = tuple((int(a), int(b)) for a, b in zip(ends[:-1], ends[1:]))
        self.size = int(ends[-1])


def _layout(template: mjx.Data, fields: Sequence[str]) -> _Layout:
    return _Layout([int(np.size(_get(template, f))) for f in fields])


def fields_read(fn, template: mjx.Data, candidates: Sequence[str], *args) -> frozenset[str]:
    """The `candidates` (mjx.Data field names) whose values `fn(data, *args)` depends on.

    `args` are further inputs (arrays or `jax.ShapeDtypeStruct` pytrees, e.g. the task's info).
    Traces fn once with each candidate field as an input and walks the jaxpr backwards from its
    outputs; an equation with a nested jaxpr (cond, pjit, ...) counts as reading all its inputs.
    """
    candidates = tuple(candidates)

    def with_fields(values, *args):
        top, impl = {}, {}
        for f, v in zip(candidates, values):
            if f.startswith("_impl."):
                impl[f[len("_impl."):]] = v
            else:
                top[f] = v
        data = template
        if impl:
            top["_impl"] = template._impl.replace(**impl)
        return fn(data.replace(**top), *args)

    closed = jax.make_jaxpr(with_fields)([_get(template, f) for f in candidates], *args)
    jaxpr = closed.jaxpr
    is_var = lambda v: not hasattr(v, "val")  # Literals carry .val; Vars do not
    live = {v for v in jaxpr.outvars if is_var(v)}
    for eqn in reversed(jaxpr.eqns):
        if any(v in live for v in eqn.outvars):
            live.update(v for v in eqn.invars if is_var(v))
    return frozenset(f for f, v in zip(candidates, jaxpr.invars) if v in live)


__all__ = [
    "INPUT_FIELDS", "OUTPUT_FIELDS", "STATE_FIELDS", "MujocoPhysics", "default_threads",
    "faithful_host_model", "fields_read",
]
