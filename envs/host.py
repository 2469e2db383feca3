"""Host physics backend (name "mujoco"): MuJoCo C in float64 on CPU threads, called from JAX.

`MujocoPhysics` has the methods of `envs.base.MjxPhysics` (`make_data`, `put`, `forward`, `step`,
plus `model`/`mj_model`), so every task file's observation and reward code runs unchanged on the
`mjx.Data` fields it fills. `step` and `forward` are `jax.pure_callback`s with
`vmap_method="broadcast_all"`: under `vmap` (the trainer's batch of seeds, the evaluator's
seeds x episodes) one callback receives the whole batch, which a persistent thread pool steps in
chunks of environments, one `MjData` per environment. MuJoCo's bindings release the GIL inside
`mj_step`, `mj_step1`, `mj_step2` and `mj_forward`, so the chunks run in parallel.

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

Contacts and constraint rows (`data._impl.contact`, `efc_*`, `ncon`) are NOT returned: they keep
the template's values. No task reads them after reset.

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
import sys
import threading
from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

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


def _constructing_env():
    """The `DMCEnv` whose `__init__` is building this backend (it passes only its MjModel)."""
    frame = sys._getframe(2)
    for _ in range(4):
        if frame is None:
            break
        obj = frame.f_locals.get("self")
        if isinstance(obj, base.DMCEnv):
            return obj
        frame = frame.f_back
    return None


def faithful_host_model(env: base.DMCEnv) -> mujoco.MjModel:
    """dm_control's model for `env`, with no MJX edits and dm_control's own solver options."""
    return base.load_model(*env._xml_and_assets(), (), base.SOLVER_SETTINGS["faithful"])


class _HostPool:
    """One MjData per env (grown on demand) and a persistent thread pool over chunks of envs."""

    def __init__(self, model: mujoco.MjModel, threads: int):
        self.model = model
        self.model_no_actuation = _copy_model(model)
        self.model_no_actuation.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
        self.threads = threads
        self.datas: list[mujoco.MjData] = []
        self._lock = threading.Lock()
        self._executor = None

    def ensure(self, n: int) -> None:
        with self._lock:
            while len(self.datas) < n:
                self.datas.append(mujoco.MjData(self.model))

    def map(self, fn, n: int) -> None:
        """fn(start, stop) over chunks covering range(n), in parallel when n > 1."""
        self.ensure(n)
        chunks = min(self.threads, n)
        if chunks <= 1:
            fn(0, n)
            return
        if self._executor is None:
            self._executor = concurrent.futures.ThreadPoolExecutor(
                max_workers=self.threads, thread_name_prefix="boxd-host-physics"
            )
        bounds = np.linspace(0, n, chunks + 1).astype(int)
        futures = [
            self._executor.submit(fn, int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b > a
        ]
        for f in futures:
            f.result()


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
        if host_model is None:
            env = _constructing_env()
            host_model = faithful_host_model(env) if env is not None else _copy_model(mj_model)
        for size in _SIZES:
            if getattr(host_model, size) != getattr(mj_model, size):
                raise ValueError(
                    f"host model and MJX model differ in {size}: "
                    f"{getattr(host_model, size)} vs {getattr(mj_model, size)}"
                )
        self.host_model = host_model
        self._is_rk4 = host_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        self._template = mjx.make_data(self.model)
        self._pool = _HostPool(host_model, threads or default_threads())
        probe = mujoco.MjData(host_model)
        self._inputs = tuple(
            f for f in INPUT_FIELDS if _get(self._template, f) is not None and hasattr(probe, f)
        )
        self._outputs = tuple(
            f for f in OUTPUT_FIELDS
            if _get(self._template, f) is not None and hasattr(probe, f.split(".")[-1])
            and np.size(_get(self._template, f)) == np.size(getattr(probe, f.split(".")[-1]))
        )
        self._out_specs = tuple(
            jax.ShapeDtypeStruct(np.shape(_get(self._template, f)), _get(self._template, f).dtype)
            for f in self._outputs
        )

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

    def step(self, data: mjx.Data, nstep: int) -> mjx.Data:
        """dm_control `Physics.step(nstep)` (legacy_step) on the host."""
        return self._call(data, functools.partial(self._host, mode="step", nstep=int(nstep), actuation=True))

    # -- the callback -----------------------------------------------------------------------

    def _call(self, data: mjx.Data, host_fn) -> mjx.Data:
        inputs = [jnp.asarray(_get(data, f)) for f in self._inputs]
        outputs = jax.pure_callback(host_fn, self._out_specs, *inputs, vmap_method="broadcast_all")
        top, impl = {}, {}
        for f, value in zip(self._outputs, outputs):
            if f.startswith("_impl."):
                impl[f[len("_impl."):]] = value
            else:
                top[f] = value
        if impl:
            top["_impl"] = data._impl.replace(**impl)
        return data.replace(**top)

    def _host(self, *arrays, mode: str, nstep: int, actuation: bool):
        """Runs on the host: arrays are the input fields with any leading batch shape."""
        arrays = [np.asarray(a) for a in arrays]
        t_index = self._inputs.index("time")
        batch_shape = arrays[t_index].shape  # time is a scalar per env
        n = int(np.prod(batch_shape, dtype=np.int64))
        flat_in = [
            a.reshape((n,) + np.shape(_get(self._template, f))).reshape(n, -1) if a.size else a.reshape(n, 0)
            for f, a in zip(self._inputs, arrays)
        ]
        out = [np.empty((n, int(np.prod(s.shape, dtype=np.int64))), np.float64) for s in self._out_specs]
        pool = self._pool
        m = pool.model if actuation else pool.model_no_actuation
        inputs, outputs = self._inputs, self._outputs
        out_attr = [f.split(".")[-1] for f in outputs]
        rk4 = self._is_rk4

        def run(start: int, stop: int) -> None:
            for i in range(start, stop):
                d = pool.datas[i]
                for f, a in zip(inputs, flat_in):
                    if f == "time":
                        d.time = float(a[i, 0])
                    elif a.shape[1]:
                        getattr(d, f).flat[:] = a[i]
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
                for k, attr in enumerate(out_attr):
                    if attr == "time":
                        out[k][i, 0] = d.time
                    elif out[k].shape[1]:
                        out[k][i] = np.ravel(getattr(d, attr))

        pool.map(run, n)
        return tuple(
            o.astype(s.dtype).reshape(batch_shape + s.shape) for o, s in zip(out, self._out_specs)
        )


__all__ = ["INPUT_FIELDS", "OUTPUT_FIELDS", "MujocoPhysics", "default_threads", "faithful_host_model"]
