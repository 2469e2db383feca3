"""The task classes, `make(name, **config)`, and registration with Brax's env registry.

Adding a domain is one file plus two lines: write `envs/<domain>.py` with one `DMCEnv` subclass
per task, name each `domain-task` in `envs/names.py`, and map it to `"<domain>:<ClassName>"` in
`_TASK_CLASSES`.
The paper's tasks are listed already; a name whose domain file does not exist yet is reported by
`make` as "not ported yet", and `available_tasks()` leaves it out (so the parameterised tests pick
new domains up automatically).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
from typing import Any

import brax.envs

from envs import base, host, tasksets
from envs.names import ALL_TASKS, BACKEND_NAMES, HARD_TASKS, SPARSE_TASKS, TASKS, TEST_TASKS

# The physics backends by name (the names' one list is envs.names.BACKEND_NAMES).
BACKENDS: dict[str, type] = {"mjx": base.MjxPhysics, "mujoco": host.MujocoPhysics}

# name -> "module:Class" inside the envs package. One line per task.
_TASK_CLASSES: dict[str, str] = {
    "cartpole-balance": "cartpole:Balance",
    "cheetah-run": "cheetah:Run",
    "dog-run": "dog:Run",
    "dog-stand": "dog:Stand",
    "dog-trot": "dog:Trot",
    "dog-walk": "dog:Walk",
    "finger-turn_hard": "finger:TurnHard",
    "fish-swim": "fish:Swim",
    "hopper-hop": "hopper:Hop",
    "hopper-stand": "hopper:Stand",
    "humanoid-run": "humanoid:Run",
    "humanoid-stand": "humanoid:Stand",
    "humanoid-walk": "humanoid:Walk",
    "point_mass-easy": "point_mass:Easy",
    "pointmaze-large": "pointmaze:Large",
    "pointmaze-medium": "pointmaze:Medium",
    "quadruped-run": "quadruped:Run",
    "quadruped-walk": "quadruped:Walk",
    "walker-run": "walker:Run",
}

if tuple(BACKENDS) != BACKEND_NAMES or set(_TASK_CLASSES) != set(ALL_TASKS):
    raise ImportError("envs.registry's tables must name exactly the backends and tasks of envs.names")

# Config accepted by every task: key -> (default, description for errors and docs).
CONFIG_KEYS: dict[str, tuple[Any, str]] = {
    "solver": (base.DEFAULT_SOLVER, f"one of {sorted(base.SOLVER_SETTINGS)} or a SolverSetting"),
    "backend": ("mjx", f"one of {sorted(BACKENDS)}"),
}


def _is_ported(name: str) -> bool:
    module = _TASK_CLASSES[name].split(":")[0]
    return importlib.util.find_spec(f"envs.{module}") is not None


def available_tasks() -> tuple[str, ...]:
    """The task names whose domain file exists, in `ALL_TASKS` order."""
    return tuple(name for name in ALL_TASKS if _is_ported(name))


def dm_control_tasks() -> tuple[str, ...]:
    """The available tasks whose reference is dm_control (all but `SPARSE_TASKS`)."""
    return tuple(name for name in available_tasks() if name not in SPARSE_TASKS)


def task_class(name: str) -> type[base.DMCEnv]:
    """The `DMCEnv` subclass for `name`; ValueError for unknown or not-yet-ported names."""
    if name not in _TASK_CLASSES:
        raise ValueError(f"unknown task {name!r}; valid names: {', '.join(ALL_TASKS)}")
    if not _is_ported(name):
        raise ValueError(
            f"task {name!r} is not ported yet (no envs/{_TASK_CLASSES[name].split(':')[0]}.py); "
            f"available: {', '.join(available_tasks())}"
        )
    module_name, class_name = _TASK_CLASSES[name].split(":")
    return getattr(importlib.import_module(f"envs.{module_name}"), class_name)


def make(name: str, **config) -> base.DMCEnv:
    """Builds task `name` (e.g. "cheetah-run") without a time limit; see `envs.wrappers.wrap`.

    Config: `solver` ("fast" default, "faithful", or an `envs.base.SolverSetting`) and `backend`
    ("mjx"). Unknown keys and bad values raise ValueError naming the key.
    """
    cls = task_class(name)
    solver, backend = _checked_config(f"make({name!r})", config)
    return cls(solver=solver, physics=BACKENDS[backend])


def make_task_set(names, **config) -> tasksets.TaskSet:
    """Tasks of one domain (e.g. hopper-stand and hopper-hop) as one env of one physics model, each
    row playing the task it was reset to (`envs.tasksets`). Config as `make`'s; tasks that cannot
    share a model raise ValueError naming them."""
    names = tuple(names)
    classes = [task_class(name) for name in names]
    if len(set(names)) != len(names):
        raise ValueError(f"a task set names each task once, got {list(names)}")
    solver, backend = _checked_config(f"make_task_set({list(names)})", config)
    return tasksets.TaskSet(classes, solver=solver, physics=BACKENDS[backend])


def domain_of(name: str) -> str:
    """The dm_control domain of task `name` (its env class's DOMAIN), e.g. "hopper"."""
    return task_class(name).DOMAIN


def _checked_config(call: str, config: dict) -> tuple[Any, str]:
    """(solver, backend) of a make call's config; ValueError naming a bad key or value."""
    unknown = sorted(set(config) - set(CONFIG_KEYS))
    if unknown:
        valid = ", ".join(f"{k} ({doc})" for k, (_, doc) in CONFIG_KEYS.items())
        raise ValueError(f"unknown config key(s) {unknown} for {call}; valid keys: {valid}")
    # Validate values here so errors name the key before any model is compiled.
    solver = config.get("solver", CONFIG_KEYS["solver"][0])
    if not isinstance(solver, (str, base.SolverSetting)):
        raise ValueError(f"config 'solver' must be a str or SolverSetting, got {type(solver).__name__}")
    base.resolve_solver(solver)
    backend = config.get("backend", CONFIG_KEYS["backend"][0])
    if backend not in BACKENDS:
        raise ValueError(f"config 'backend'={backend!r} is not valid; choose one of {sorted(BACKENDS)}")
    return solver, backend


# The physics backend that serves a batch of envs fastest (measured: docs/performance.md):
# "mujoco" (MuJoCo C on host threads) up to and including this many envs, "mjx" above it.
AUTO_MUJOCO_MAX_BATCH: dict[str, float] = {"cpu": float("inf"), "gpu": 1000, "cuda": 1000, "tpu": 0}


def auto_backend(batch_size: int, platform: str | None = None) -> str:
    """`backend="auto"` resolved for `batch_size` envs stepped together on `platform`
    (default: JAX's default backend)."""
    if platform is None:
        import jax

        platform = jax.default_backend()
    limit = AUTO_MUJOCO_MAX_BATCH.get(platform, 0)
    return "mujoco" if batch_size <= limit else "mjx"


def from_dm_control(env, physics, task=None):
    """The port's `State` for the physical state of a dm_control `Physics` of the same task.

    `env` may be wrapped (its `.unwrapped` is used). Per-episode task variables are read from
    `physics` (and `task`, the dm_control Task, where a port needs it). `obs` and `reward` are
    computed exactly as `step` computes them after a step; `done` is 0.
    """
    return env.unwrapped.from_dm_control(physics, task)


def from_gymnasium(env, gym_env):
    """The port's `State` for the state of a gymnasium-robotics env of the same task (PointMaze).

    `env` and `gym_env` may be wrapped. The goal is read from `gym_env`; `obs`, `reward` and
    `info["success"]` are computed exactly as `step` computes them; `done` is 0.
    """
    return env.unwrapped.from_gymnasium(gym_env)


def _register_with_brax() -> None:
    for name in available_tasks():
        brax.envs.register_environment(name, functools.partial(make, name))


_register_with_brax()
