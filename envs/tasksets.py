"""Several tasks of one domain as one env, each row of a batch playing its own task.

hopper-stand and hopper-hop, the three humanoid tasks, quadruped-walk and -run and the four dog
tasks each share one physics model and differ only in reward (and, in general, in initial state).
A `TaskSet` steps them as one model, so one batch of envs, and one host-physics call, can hold rows
of every task of the set. A row's task is an index into `TaskSet.tasks`, chosen at reset
(`reset_task(rng, task)`) and carried in `State.info["task"]`; the wrappers keep it across
auto-resets (`envs.wrappers`).

Each task of the set is its own task object, so its observation, reward and initial state are its
own code, run on the set's physics: a row of task `t` steps, resets and scores exactly as the task
`t` alone does on the same backend (`tests/test_envs_tasksets.py` compares the bits). Every task's
reward and observation are computed for every row and each row keeps its own: cheap beside physics.
An episode start that several tasks share (the same computation) is traced once for all of them.

Tasks may share a set only if their compiled models are the same physics. They may differ in the
size of plane geoms, which only rendering reads (a plane collides as an infinite plane): dm_control
sizes the quadruped's and the dog's floor by the task's speed.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs import base as brax_base

from envs import base

TASK_KEY = "task"  # State.info key of a row's task index


def physics_differences(a: mujoco.MjModel, b: mujoco.MjModel) -> list[str]:
    """The model arrays in which `a` and `b` differ as physics: every array but plane geoms' sizes."""
    planes = np.asarray(a.geom_type) == mujoco.mjtGeom.mjGEOM_PLANE
    different = []
    for name in dir(a):
        value = getattr(a, name, None)
        if name.startswith("_") or not isinstance(value, np.ndarray):
            continue
        other = getattr(b, name)
        if name == "geom_size" and value.shape == other.shape:
            value, other = value[~planes], other[~planes]
        if value.shape != other.shape or not np.array_equal(value, other):
            different.append(name)
    return different


def select_task(task: jax.Array, options: Sequence[Any]) -> Any:
    """Leafwise, the entry `task` of `options` (pytrees of one structure); a single option as it is."""
    if len(options) == 1:
        return options[0]
    return jax.tree.map(lambda *leaves: jnp.select([task == i for i in range(len(leaves))], leaves), *options)


class TaskSet(base.DMCEnv):
    """The tasks `names` (classes of one domain, one physics model) as one env; see the module docstring.

    `reset(rng)` resets to the first task (Brax's API has no task argument); `reset_task(rng, task)`
    to any. The set's physics backend is the one every task runs on."""

    def __init__(self, classes: Sequence[type[base.DMCEnv]], solver: Any = base.DEFAULT_SOLVER,
                 physics: type = base.MjxPhysics):
        if not classes:
            raise ValueError("a task set needs at least one task")
        members = tuple(cls(solver=solver) for cls in classes)
        first = members[0]
        for member in members[1:]:
            same = (member.DOMAIN, member.TIME_LIMIT, member.CONTROL_TIMESTEP, member.MODEL_EDITS) == (
                first.DOMAIN, first.TIME_LIMIT, first.CONTROL_TIMESTEP, first.MODEL_EDITS)
            different = physics_differences(first.mj_model, member.mj_model) if same else ["domain or timing"]
            if different:
                raise ValueError(f"{first.name} and {member.name} cannot share one physics model "
                                 f"(they differ in {', '.join(different[:5])})")
        self._members = members
        self._owners: list[int] | None = None  # see _start_owners
        self.DOMAIN, self.TASK = first.DOMAIN, "+".join(m.TASK for m in members)
        self.TIME_LIMIT, self.CONTROL_TIMESTEP, self.MODEL_EDITS = first.TIME_LIMIT, first.CONTROL_TIMESTEP, first.MODEL_EDITS
        super().__init__(solver=solver, physics=physics)
        for member in members:  # every task's own code runs on the set's physics
            member._physics, member.model = self._physics, self.model

    @property
    def tasks(self) -> tuple[str, ...]:
        """The task names, in index order."""
        return tuple(m.name for m in self._members)

    def _xml_and_assets(self):
        return self._members[0]._xml_and_assets()

    def reset(self, rng: jax.Array) -> brax_base.State:
        return self.reset_task(rng, jnp.zeros((), jnp.int32))

    def reset_task(self, rng: jax.Array, task: jax.Array) -> brax_base.State:
        """A fresh episode of task `task` (an index into `tasks`), as that task's own `reset`."""
        task = jnp.asarray(task, jnp.int32)
        template = self._physics.make_data()
        owners = self._start_owners(rng, template)
        shared = sorted(set(owners))  # each distinct episode start is traced once
        starts = [self._members[i]._initialize_episode(rng, template, self.model) for i in shared]
        infos = [info for _, info in starts]
        if any(jax.tree.structure(info) != jax.tree.structure(infos[0]) for info in infos):
            raise ValueError(f"the tasks of {self.name} keep different per-episode variables")
        start = jnp.asarray([shared.index(owner) for owner in owners], jnp.int32)[task]
        data = select_task(start, [data for data, _ in starts])
        info = {**select_task(start, infos), TASK_KEY: task}
        data = self._physics.forward(data, actuation=False)  # dm_control's after_reset
        obs, _ = self._observe(data, info)
        zero = jnp.zeros((), jnp.float32)
        return brax_base.State(pipeline_state=data, obs=obs, reward=zero, done=zero, metrics={}, info=info)

    def _start_owners(self, rng: jax.Array, template: Any) -> list[int]:
        """For each task, the first task whose episode start is the same computation: equal jaxprs,
        constants and output structure. Tasks that differ only in reward (the humanoid trio) then
        share one traced start, which is most of a reset's compiled code."""
        if self._owners is None:
            def traced(member):
                jaxpr, shape = jax.make_jaxpr(member._initialize_episode, return_shape=True)(rng, template, self.model)
                return str(jaxpr.jaxpr), jaxpr.consts, jax.tree.structure(shape)

            def same(a, b):
                return a[0] == b[0] and a[2] == b[2] and len(a[1]) == len(b[1]) and all(
                    np.shape(x) == np.shape(y) and np.array_equal(x, y) for x, y in zip(a[1], b[1]))

            traces = [traced(m) for m in self._members]
            self._owners = [next(j for j in range(i + 1) if same(traces[j], traces[i])) for i in range(len(traces))]
        return self._owners

    def _initialize_episode(self, key, data, model):
        raise NotImplementedError("a task set resets through reset_task")

    def _get_obs(self, data: Any, info: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        observations = [m._get_obs(data, info) for m in self._members]
        # Key by key, so the dict keeps dm_control's key order (tree.map would sort the keys).
        return {key: select_task(info[TASK_KEY], [obs[key] for obs in observations]) for key in observations[0]}

    def _get_reward(self, data: Any, action: jax.Array, info: Mapping[str, jax.Array]) -> jax.Array:
        rewards = [jnp.asarray(m._get_reward(data, action, info), jnp.float32) for m in self._members]
        return select_task(info[TASK_KEY], rewards)
