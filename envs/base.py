"""Shared machinery of the DeepMind Control ports: model loading, solver settings, physics, env base.

A port is one `DMCEnv` subclass per task. It names its dm_control domain and task, lists its
MJX-specific model edits, and writes three functions, each the JAX twin of a dm_control method:
`_initialize_episode` (Task.initialize_episode), `_get_obs` (Task.get_observation) and
`_get_reward` (Task.get_reward). Everything else — loading dm_control's own XML, applying the
edits in code, the solver setting, the substep loop with dm_control's step semantics, action
clipping, observation flattening and the Brax `Env` API — lives here.

Step semantics. dm_control's `Physics.step(n)` (legacy_step, the suite's default) runs, for
integrators other than RK4, `mj_step2` (finish the step whose first half is already computed),
`n - 1` full `mj_step`s, then `mj_step1` (position and velocity stages of the *new* state); for RK4
it runs `n` full `mj_step`s then `mj_step1`. So after a control step the position- and
velocity-dependent fields (xpos, xmat, site/geom poses, subtree_com, cvel, sensors of the pos/vel
stage) describe the new state, while the acceleration-stage fields (qacc, actuator forces,
accelerometer, touch, force/torque sensors, cfrc_ext) are those of the last substep. `MjxPhysics`
reproduces exactly that sequence with MJX's stage functions, at the cost of `n` physics steps per
control step (the same as dm_control). Observation and reward code therefore reads `mjx.Data`
fields with dm_control's meaning.

Backends. All physics goes through a small backend object (`MjxPhysics`, name "mjx"). Obs and reward
code only reads `mjx.Data` fields, so a host MuJoCo C backend that fills the same fields can reuse
every task file unchanged: a class with the same methods, named in `envs.registry.BACKENDS`.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import warnings
from typing import Any, Callable, Mapping

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs import base as brax_base
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import constraint as mjx_constraint
from mujoco.mjx._src import math as mjx_math

from envs.names import SOLVER_NAMES

# dm_control's Environment checks that the control timestep is an integer multiple of the physics
# timestep with this tolerance (dm_control.rl.control.compute_n_steps).
_SUBSTEP_TOLERANCE = 1e-8

# Every Control Suite task the paper uses runs for this many control steps.
DEFAULT_EPISODE_LENGTH = 1000


# ---------------------------------------------------------------------------------------------
# Solver settings
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class SolverSetting:
    """Constraint-solver iteration caps applied to the compiled model.

    `None` keeps dm_control's own value from the XML (MuJoCo's defaults: 100 solver iterations,
    50 line-search iterations). MJX's solver exits early once converged, but under `vmap` (and on
    a GPU) the loop runs until the slowest element is done, so the caps set the cost of a step.
    """

    name: str
    iterations: int | None = None
    ls_iterations: int | None = None
    description: str = ""

    def apply(self, model: mujoco.MjModel) -> None:
        if self.iterations is not None:
            model.opt.iterations = self.iterations
        if self.ls_iterations is not None:
            model.opt.ls_iterations = self.ls_iterations


SOLVER_SETTINGS: Mapping[str, SolverSetting] = {
    "faithful": SolverSetting(
        "faithful", description="dm_control's own solver options, untouched (Newton, 100/50)."
    ),
    # 8/16 is the smallest cap we tried at which MuJoCo C's own solver, from dm_control states of every
    # paper task, reaches the same one-step result as 100/50; 4/8 is off by up to 45 (humanoid).
    # The measurements are in envs/README.md.
    "fast": SolverSetting(
        "fast",
        iterations=8,
        ls_iterations=16,
        description="8 solver / 16 line-search iterations (one-step error: envs/README.md).",
    ),
}
if set(SOLVER_SETTINGS) != set(SOLVER_NAMES):
    raise ImportError("envs.base.SOLVER_SETTINGS must hold exactly the settings named in envs.names")

# The fastest setting whose one-step dynamics stay within the stated tolerance (envs/README.md).
DEFAULT_SOLVER = "fast"


def resolve_solver(solver: str | SolverSetting) -> SolverSetting:
    """Returns the named setting (or a custom `SolverSetting` as is); ValueError if unknown."""
    if isinstance(solver, SolverSetting):
        return solver
    if solver not in SOLVER_SETTINGS:
        raise ValueError(
            f"config 'solver'={solver!r} is not valid; choose one of {sorted(SOLVER_SETTINGS)} "
            "or pass an envs.base.SolverSetting"
        )
    return SOLVER_SETTINGS[solver]


# ---------------------------------------------------------------------------------------------
# Model loading and MJX edits
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ModelEdit:
    """One named, documented change to dm_control's model, made in code so it stays visible.

    `apply` mutates the `mujoco.MjSpec` parsed from dm_control's XML before compilation. Every
    edit is listed, with its measured effect on parity, in envs/README.md.
    """

    name: str
    reason: str
    apply: Callable[[mujoco.MjSpec], None]


def disable_energy_flag() -> ModelEdit:
    """MJX refuses models with `<flag energy="enable"/>`; energy is a diagnostic, never dynamics."""

    def apply(spec: mujoco.MjSpec) -> None:
        spec.option.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)

    return ModelEdit(
        name="disable_energy",
        reason="MJX does not implement mjENBL_ENERGY; data.energy is never read by obs/reward "
        "and does not enter the dynamics.",
        apply=apply,
    )


def dm_control_model(domain: str, **model_kwargs) -> tuple[str, dict[str, bytes]]:
    """Returns dm_control's own `(xml, assets)` for a suite domain, read at run time."""
    module = importlib.import_module(f"dm_control.suite.{domain}")
    xml, assets = module.get_model_and_assets(**model_kwargs)
    if isinstance(xml, bytes):  # cartpole's multi-pole variants return lxml bytes
        xml = xml.decode()
    return xml, dict(assets)


def load_model(
    xml: str,
    assets: Mapping[str, bytes],
    edits: tuple[ModelEdit, ...] = (),
    solver: SolverSetting = SOLVER_SETTINGS["faithful"],
) -> mujoco.MjModel:
    """Parses dm_control's XML into an `MjSpec`, applies the edits, compiles, sets the solver.

    `assets` serve both as XML includes (the suite's common/*.xml) and as mesh and texture files
    (dog's STL meshes): MjSpec looks the two kinds up in separate tables.
    """
    spec = mujoco.MjSpec.from_string(xml, dict(assets), assets=dict(assets))
    for edit in edits:
        edit.apply(spec)
    with warnings.catch_warnings():
        # cheetah.xml uses <compiler settotalmass>; MuJoCo 4 still honours it but warns that it
        # is deprecated. The compiled masses equal dm_control's (checked in the tests).
        warnings.filterwarnings("ignore", message=".*settotalmass.*")
        model = spec.compile()
    solver.apply(model)
    return model


# ---------------------------------------------------------------------------------------------
# Physics backends
# ---------------------------------------------------------------------------------------------


class MjxPhysics:
    """dm_control `Physics` semantics on `mjx.Data` (the default backend, name "mjx")."""

    name = "mjx"

    def __init__(self, mj_model: mujoco.MjModel):
        self.mj_model = mj_model
        self.model = mjx.put_model(mj_model)
        # dm_control's reset and after_reset run mj_forward with actuation disabled.
        opt = self.model.opt
        self._model_no_actuation = self.model.replace(
            opt=opt.replace(disableflags=opt.disableflags | mjx.DisableBit.ACTUATION)
        )
        self._is_rk4 = mj_model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4
        self._template = mjx.make_data(self.model)
        # (plane, capsule) geom pairs that can touch: their contact frames are MuJoCo C's (below).
        self._plane_capsule = _geom_type_pairs(mj_model, mujoco.mjtGeom.mjGEOM_PLANE, mujoco.mjtGeom.mjGEOM_CAPSULE)
        # (sphere, box) geom pairs that can touch: their distances are MuJoCo C's (below).
        self._sphere_box = _geom_type_pairs(mj_model, mujoco.mjtGeom.mjGEOM_SPHERE, mujoco.mjtGeom.mjGEOM_BOX)
        if (self._plane_capsule or self._sphere_box) and self._is_rk4:
            # mjx.step runs MJX's own fwd_position, which would skip the contact corrections.
            raise NotImplementedError("RK4 with plane-capsule or sphere-box contacts is not supported")

    # -- data construction ------------------------------------------------------------------

    def make_data(self) -> mjx.Data:
        """Data at the model's reference configuration (what mj_resetData gives), not forwarded."""
        return self._template

    def put(self, mj_data: mujoco.MjData) -> mjx.Data:
        """Copies a host `MjData` (e.g. a dm_control physics) into the same pytree as `make_data`.

        put_data converts dtypes on its own terms; casting leaf by leaf to the template keeps the
        treedef, shapes and dtypes identical, so jitted `step`s do not recompile.
        """
        data = mjx.put_data(self.mj_model, mj_data)
        return jax.tree.map(
            lambda t, x: jnp.asarray(x, dtype=t.dtype).reshape(t.shape), self._template, data
        )

    # -- stages -----------------------------------------------------------------------------

    def _position_velocity(self, m: mjx.Model, d: mjx.Data) -> mjx.Data:
        """mj_step1: position and velocity stages, including their sensors."""
        d = mjx.fwd_position(m, d)
        if self._plane_capsule or self._sphere_box:
            geom_type = self.mj_model.geom_type
            if self._plane_capsule:
                d = _c_plane_capsule_frames(d, geom_type)
            if self._sphere_box:
                d = _c_sphere_box_contacts(m, d, geom_type)
            # The first build's constraint rows are unused, so XLA can drop them.
            d = mjx_constraint.make_constraint(m, d)
        d = mjx.sensor_pos(m, d)
        d = mjx.fwd_velocity(m, d)
        return mjx.sensor_vel(m, d)

    @staticmethod
    def _acceleration(m: mjx.Model, d: mjx.Data) -> mjx.Data:
        """The acceleration half of a step (mj_step2 without integration)."""
        d = mjx.fwd_actuation(m, d)
        d = mjx.fwd_acceleration(m, d)
        if d._impl.efc_J.size == 0:  # no constraint rows at all: the solver has nothing to do
            d = d.replace(qacc=d.qacc_smooth)
        else:
            d = mjx.solve(m, d)
        # MuJoCo C computes acceleration sensors whether or not there are constraints.
        return mjx.sensor_acc(m, d)

    def _integrate(self, m: mjx.Model, d: mjx.Data) -> mjx.Data:
        integrator = self.mj_model.opt.integrator
        if integrator == mujoco.mjtIntegrator.mjINT_EULER:
            return mjx.euler(m, d)
        if integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST:
            return mjx.implicit(m, d)
        raise NotImplementedError(f"integrator {integrator} is not supported by MjxPhysics")

    # -- dm_control Physics API -------------------------------------------------------------

    def forward(self, data: mjx.Data, actuation: bool = True) -> mjx.Data:
        """mj_forward; `actuation=False` mirrors dm_control's reset/after_reset."""
        m = self.model if actuation else self._model_no_actuation
        return self._acceleration(m, self._position_velocity(m, data))

    def refresh(self, data: mjx.Data) -> mjx.Data:
        """mj_step1 after qpos or qvel were edited: `step` expects that stage to be current."""
        return self._position_velocity(self.model, data)

    def step_begin(self, data: mjx.Data, nstep: int) -> mjx.Data:
        """The first half of a split `step` (see `DMCEnv.step_begin`): here, the whole step."""
        return self.step(data, nstep)

    def step_end(self, data: mjx.Data, pending: mjx.Data) -> mjx.Data:
        del data
        return pending

    def step(self, data: mjx.Data, nstep: int) -> mjx.Data:
        """dm_control `Physics.step(nstep)` with legacy_step, on data whose step1 is up to date."""
        m = self.model
        if self._is_rk4:
            # RK4 needs a full forward per step anyway: n x mj_step, then mj_step1.
            substep = lambda d: mjx.step(m, d)
            return self._position_velocity(m, _repeat(substep, nstep, data))
        # mj_step2, (n-1) x mj_step, mj_step1 == n x (mj_step2 then mj_step1): the same sequence
        # of stage calls, written so the loop body is one physics step (one copy to compile).
        substep = lambda d: self._position_velocity(m, self._integrate(m, self._acceleration(m, d)))
        return _repeat(substep, nstep, data)


def _geom_type_pairs(mj_model: mujoco.MjModel, type1: int, type2: int) -> tuple[tuple[int, int], ...]:
    """(geom of type1, geom of type2) id pairs that pass MuJoCo's contype/conaffinity filter.

    Only says whether a contact correction is needed (no model we load has explicit `<pair>`s).
    """
    no_contacts = mujoco.mjtDisableBit.mjDSBL_CONTACT | mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    if mj_model.opt.disableflags & int(no_contacts):
        return ()
    types = mj_model.geom_type
    contype, conaffinity, body = mj_model.geom_contype, mj_model.geom_conaffinity, mj_model.geom_bodyid
    return tuple(
        (int(a), int(b))
        for a in np.flatnonzero(types == type1)
        for b in np.flatnonzero(types == type2)
        if body[a] != body[b] and ((contype[a] & conaffinity[b]) or (contype[b] & conaffinity[a]))
    )


def _c_plane_capsule_frames(d: mjx.Data, geom_type: np.ndarray) -> mjx.Data:
    """Gives plane-capsule contacts MuJoCo C's tangent frame (the caller rebuilds the constraints).

    C (mjc_PlaneCapsule + mju_makeFrame) takes the first tangent as the capsule axis made
    orthogonal to the plane normal. MJX (collision_primitive.plane_capsule) does the same only while
    that projection has norm >= 0.5, i.e. for capsules more than 30 degrees from the normal; a
    steeper capsule gets the fixed axis (0, 1, 0). The pyramidal friction cone (dm_control's
    default) is not rotation invariant, so such a contact (a humanoid foot or a quadruped leg
    pointing down) pushes differently: one-step velocity errors up to 0.7 (envs/README.md).
    """
    contact = d._impl.contact
    geom = contact.geom
    # Both MJX and C order a pair's geoms by type, so the plane is geom 0 of the contact.
    geom_type = jnp.asarray(geom_type)
    is_pair = (geom_type[geom[:, 0]] == int(mujoco.mjtGeom.mjGEOM_PLANE)) & (
        geom_type[geom[:, 1]] == int(mujoco.mjtGeom.mjGEOM_CAPSULE)
    )
    normal = contact.frame[:, 0]
    axis = d.geom_xmat[geom[:, 1], :, 2]
    tangent = axis - normal * jnp.sum(normal * axis, axis=-1, keepdims=True)
    norm = jnp.linalg.norm(tangent, axis=-1, keepdims=True)
    # A capsule exactly along the normal has no projected axis; keep MJX's fallback there.
    use = is_pair[:, None] & (norm > 1e-6)
    tangent = jnp.where(use, tangent / jnp.where(use, norm, 1.0), contact.frame[:, 1])
    frame = jnp.stack([normal, tangent, jnp.cross(normal, tangent)], axis=1)
    return d.tree_replace({"_impl.contact.frame": frame})


# MuJoCo's mjMINVAL: a sphere centre closer than this to the box is inside it.
_MJMINVAL = 1e-15


def _c_sphere_box_contacts(m: mjx.Model, d: mjx.Data, geom_type: np.ndarray) -> mjx.Data:
    """Gives sphere-box contacts MuJoCo C's distance, position and normal (mjraw_SphereBox).

    MJX (collision_convex.sphere_convex) reports no contact (distance 1) whenever the sphere does
    not penetrate the box, so it ignores the contact margin: a sphere resting within the margin
    of a wall feels no force in MJX and is stopped in C (PointMaze: a ball pushed into a wall moved
    on at 0.16 m/s in MJX). C takes the closest point of the box to the sphere centre: distance
    |closest - centre| - radius, normal from the centre to that point, position midway between
    it and the sphere's deepest point; a centre inside the box is pushed out of its nearest face.
    """
    contact = d._impl.contact
    geom = contact.geom
    geom_type = jnp.asarray(geom_type)
    # MJX and C order a pair's geoms by type, so the sphere is geom 0 of the contact.
    is_pair = (geom_type[geom[:, 0]] == int(mujoco.mjtGeom.mjGEOM_SPHERE)) & (
        geom_type[geom[:, 1]] == int(mujoco.mjtGeom.mjGEOM_BOX)
    )
    radius = m.geom_size[geom[:, 0], 0]
    box_pos, box_mat, size = d.geom_xpos[geom[:, 1]], d.geom_xmat[geom[:, 1]], m.geom_size[geom[:, 1]]
    to_local = lambda v: jnp.einsum("nji,nj->ni", box_mat, v)  # box_mat^T v
    to_world = lambda v: jnp.einsum("nij,nj->ni", box_mat, v)
    centre = to_local(d.geom_xpos[geom[:, 0]] - box_pos)
    clamped = jnp.clip(centre, -size, size)
    offset = clamped - centre
    norm = jnp.linalg.norm(offset, axis=-1, keepdims=True)
    inside = norm[:, 0] <= _MJMINVAL
    # Outside the box: towards the closest point.
    normal_out = offset / jnp.where(inside[:, None], 1.0, norm)
    pos_out = 0.5 * clamped + 0.5 * (centre + normal_out * radius[:, None])
    # Inside: the nearest of the faces -x, +x, -y, +y, -z, +z (C's order; the first of equals).
    face_gap = jnp.stack([size + centre, size - centre], axis=-1).reshape(-1, 6)
    k = jnp.argmin(face_gap, axis=-1)
    closest = jnp.take_along_axis(face_gap, k[:, None], axis=-1)[:, 0]
    normal_in = jax.nn.one_hot(k // 2, 3, dtype=centre.dtype) * jnp.where(k % 2 == 0, 1.0, -1.0)[:, None]
    pos_in = centre + normal_in * ((radius - closest) / 2)[:, None]
    normal = to_world(jnp.where(inside[:, None], normal_in, normal_out))
    pos = to_world(jnp.where(inside[:, None], pos_in, pos_out)) + box_pos
    dist = jnp.where(inside, -closest, norm[:, 0]) - radius
    frame = jax.vmap(mjx_math.make_frame)(normal)
    use = is_pair[:, None]
    return d.tree_replace({
        "_impl.contact.dist": jnp.where(is_pair, dist, contact.dist),
        "_impl.contact.pos": jnp.where(use, pos, contact.pos),
        "_impl.contact.frame": jnp.where(use[:, :, None], frame, contact.frame),
    })


def _repeat(fn: Callable[[Any], Any], n: int, x: Any) -> Any:
    """fn applied n times; a single call is inlined, more run in a loop (compiled once)."""
    if n == 1:
        return fn(x)
    return jax.lax.fori_loop(0, n, lambda _, y: fn(y), x)


# ---------------------------------------------------------------------------------------------
# The env base class
# ---------------------------------------------------------------------------------------------


@struct.dataclass
class PendingStep:
    """A step between `DMCEnv.step_begin` and `step_end`: the state with its new ctrl, and what the
    backend's `step_begin` returned (MJX: the stepped data; host: a ticket for the running job)."""

    state: brax_base.State
    physics: Any


class DMCEnv(brax_base.Env):
    """A dm_control suite task as a Brax `Env` (reset/step on device, no time limit).

    Subclasses set the class constants below and implement `_initialize_episode`, `_get_obs` and
    `_get_reward`; optionally `_setup` (look up ids once) and `_info_from_dm_control` (per-episode
    task variables for the parity hook). Per-episode task variables live in `State.info`.
    """

    # -- set by subclasses ------------------------------------------------------------------
    DOMAIN: str = ""  # dm_control.suite module name, e.g. "cheetah"
    TASK: str = ""  # dm_control task function name, e.g. "run"
    MODEL_EDITS: tuple[ModelEdit, ...] = ()  # MJX-specific edits (envs/README.md)
    TIME_LIMIT: float = 10.0  # seconds (dm_control's _DEFAULT_TIME_LIMIT)
    CONTROL_TIMESTEP: float | None = None  # seconds; None: one physics step per control step

    def __init__(self, solver: str | SolverSetting = DEFAULT_SOLVER, physics: type = MjxPhysics):
        """`physics`: the backend class (`envs.registry.BACKENDS` names them; `envs.make` picks one)."""
        self.solver = resolve_solver(solver)
        self.mj_model = load_model(*self._xml_and_assets(), self.MODEL_EDITS, self.solver)
        self._physics = physics(self.mj_model)
        self.model = self._physics.model

        physics_dt = float(self.mj_model.opt.timestep)
        control_dt = self.CONTROL_TIMESTEP or physics_dt
        self.n_substeps = _n_substeps(control_dt, physics_dt)
        self.control_dt = physics_dt * self.n_substeps
        # dm_control's step limit: time_limit / (physics dt * substeps).
        self.episode_length = int(round(self.TIME_LIMIT / self.control_dt))

        limited = self.mj_model.actuator_ctrllimited.astype(bool)
        lower, upper = self.mj_model.actuator_ctrlrange.T
        # Actions of unlimited actuators pass through unclipped, as in MuJoCo.
        self._ctrl_lower = jnp.asarray(np.where(limited, lower, -np.inf), jnp.float32)
        self._ctrl_upper = jnp.asarray(np.where(limited, upper, np.inf), jnp.float32)
        self._setup()
        self._observe_jit = jax.jit(self._observe)
        bind = getattr(self._physics, "bind", None)  # a backend that needs the task (host.py)
        if bind is not None:
            bind(self)

    # -- hooks for subclasses ---------------------------------------------------------------

    def _xml_and_assets(self) -> tuple[str, dict[str, bytes]]:
        """dm_control's model; override for domains whose model takes arguments."""
        return dm_control_model(self.DOMAIN)

    def _setup(self) -> None:
        """Look up named ids on `self.mj_model` once (runs at the end of __init__)."""

    def _initialize_episode(
        self, key: jax.Array, data: mjx.Data, model: mjx.Model
    ) -> tuple[mjx.Data, dict[str, jax.Array]]:
        """Task.initialize_episode: returns data with the new qpos/qvel and the episode's info.

        `data` is at the reference configuration (as after mj_resetData), not forwarded. The base
        class runs the final `forward` (dm_control's after_reset) itself.
        """
        raise NotImplementedError

    def _get_obs(self, data: mjx.Data, info: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        """Task.get_observation, as a dict in dm_control's key order."""
        raise NotImplementedError

    def _get_reward(
        self, data: mjx.Data, action: jax.Array, info: Mapping[str, jax.Array]
    ) -> jax.Array:
        """Task.get_reward; `action` is the (clipped) control, i.e. `data.ctrl`."""
        raise NotImplementedError

    def _info_from_dm_control(self, physics, task) -> dict[str, jax.Array]:
        """Per-episode task variables read from a dm_control physics/task (for the parity hook)."""
        del physics, task
        return {}

    # -- Brax Env API -----------------------------------------------------------------------

    def reset(self, rng: jax.Array) -> brax_base.State:
        data, info = self._initialize_episode(rng, self._physics.make_data(), self.model)
        data = self._physics.forward(data, actuation=False)  # dm_control's after_reset
        obs, _ = self._observe(data, info)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(
            pipeline_state=data, obs=obs, reward=zero, done=zero, metrics={}, info=dict(info)
        )

    def step(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        state = self._with_ctrl(state, action)
        return self._observed(state, self._physics.step(state.pipeline_state, self.n_substeps))

    def step_begin(self, state: brax_base.State, action: jax.Array) -> PendingStep:
        """`step` in two halves, `step_end(step_begin(s, a)) == step(s, a)`: with the host backend
        the physics runs on host threads between the two, so device work placed between them (the
        trainer's `overlap`, `envs.wrappers.step_begin`) overlaps it. With MJX the step is all here.
        `step` itself stays one physics call (on the host: one callback, no dispatcher thread)."""
        state = self._with_ctrl(state, action)
        return PendingStep(state=state, physics=self._physics.step_begin(state.pipeline_state, self.n_substeps))

    def step_end(self, pending: PendingStep) -> brax_base.State:
        state = pending.state
        return self._observed(state, self._physics.step_end(state.pipeline_state, pending.physics))

    def _with_ctrl(self, state: brax_base.State, action: jax.Array) -> brax_base.State:
        ctrl = jnp.clip(action, self._ctrl_lower, self._ctrl_upper).astype(jnp.float32)
        return state.replace(pipeline_state=state.pipeline_state.replace(ctrl=ctrl))

    def _observed(self, state: brax_base.State, data: mjx.Data) -> brax_base.State:
        obs, reward = self._observe(data, state.info)
        # A fresh dict: Brax's wrappers update info in place.
        return state.replace(pipeline_state=data, obs=obs, reward=reward, info=dict(state.info))

    @property
    def observation_size(self) -> int:
        return self._obs_size

    @functools.cached_property
    def _obs_size(self) -> int:
        return int(jax.eval_shape(self.reset, jax.random.PRNGKey(0)).obs.shape[-1])

    @property
    def action_size(self) -> int:
        return int(self.mj_model.nu)

    @property
    def backend(self) -> str:
        return self._physics.name

    @property
    def name(self) -> str:
        return f"{self.DOMAIN}-{self.TASK}"

    # -- helpers ----------------------------------------------------------------------------

    def _observe(
        self, data: mjx.Data, info: Mapping[str, jax.Array]
    ) -> tuple[jax.Array, jax.Array]:
        """(flat float32 obs, float32 reward) exactly as `step` computes them."""
        obs = flatten_observation(self._get_obs(data, info))
        reward = jnp.asarray(self._get_reward(data, data.ctrl, info), jnp.float32)
        return obs, reward

    def from_dm_control(self, physics, task=None) -> brax_base.State:
        """This port's State for the physical state held by a dm_control `Physics`."""
        data = self._physics.put(physics.data.ptr)
        info = {
            k: jnp.asarray(v, jnp.float32)
            for k, v in self._info_from_dm_control(physics, task).items()
        }
        obs, reward = self._observe_jit(data, info)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(
            pipeline_state=data, obs=obs, reward=reward, done=zero, metrics={}, info=info
        )

    def body_id(self, name: str) -> int:
        return _name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, name)

    def geom_id(self, name: str) -> int:
        return _name2id(self.mj_model, mujoco.mjtObj.mjOBJ_GEOM, name)

    def site_id(self, name: str) -> int:
        return _name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SITE, name)

    def joint_qpos_address(self, name: str) -> int:
        return int(self.mj_model.jnt_qposadr[_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_JOINT, name)])

    def sensor_slice(self, name: str) -> slice:
        """Slice of `data.sensordata` holding sensor `name` (dm_control's named sensordata)."""
        i = _name2id(self.mj_model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        start = int(self.mj_model.sensor_adr[i])
        return slice(start, start + int(self.mj_model.sensor_dim[i]))


def flatten_observation(obs: Mapping[str, jax.Array]) -> jax.Array:
    """Concatenates the values in key order (dm_control's flatten_observation) as float32."""
    return jnp.concatenate([jnp.ravel(jnp.asarray(v, jnp.float32)) for v in obs.values()])


def _n_substeps(control_dt: float, physics_dt: float) -> int:
    """dm_control.rl.control.compute_n_steps."""
    if control_dt < physics_dt:
        raise ValueError(f"control timestep {control_dt} < physics timestep {physics_dt}")
    ratio = control_dt / physics_dt
    if abs(ratio - round(ratio)) > _SUBSTEP_TOLERANCE:
        raise ValueError(f"control timestep {control_dt} is not a multiple of {physics_dt}")
    return int(round(ratio))


def _name2id(model: mujoco.MjModel, obj: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, obj, name)
    if i < 0:
        raise KeyError(f"no {obj.name} named {name!r} in the model")
    return int(i)


def uniform(key: jax.Array, lower, upper, shape=()) -> jax.Array:
    """numpy RandomState.uniform(lower, upper): U[lower, upper), float32."""
    return jax.random.uniform(key, shape, jnp.float32, minval=lower, maxval=upper)


__all__ = [
    "DEFAULT_EPISODE_LENGTH",
    "DEFAULT_SOLVER",
    "DMCEnv",
    "ModelEdit",
    "MjxPhysics",
    "PendingStep",
    "SOLVER_SETTINGS",
    "SolverSetting",
    "disable_energy_flag",
    "dm_control_model",
    "flatten_observation",
    "load_model",
    "resolve_solver",
    "uniform",
]
