"""MJX ports of the DeepMind Control Suite tasks used by BOXD, with dm_control's semantics.

    import envs
    env = envs.make("cheetah-run")               # Brax Env: reset(key), step(state, action)
    env = envs.wrappers.wrap(env)                # 1000-step limit + fresh auto-reset
    state = envs.from_dm_control(env, physics)   # parity hook against dm_control

See envs/README.md for model edits, solver settings and measured parity.
"""

import contextlib as _contextlib
import io as _io

# mujoco-mjx prints "Failed to import warp" when its optional Warp backend is absent (we run MJX's
# JAX backend): imported here first, so that line stays out of every command's output.
with _contextlib.redirect_stdout(_io.StringIO()):
    import mujoco.mjx  # noqa: F401

from envs import base, rewards, wrappers
from envs.base import DEFAULT_SOLVER, SOLVER_SETTINGS, DMCEnv, SolverSetting
from envs.registry import (
    ALL_TASKS,
    AUTO_MUJOCO_MAX_BATCH,
    BACKENDS,
    HARD_TASKS,
    SPARSE_TASKS,
    TASKS,
    TEST_TASKS,
    auto_backend,
    available_tasks,
    dm_control_tasks,
    from_dm_control,
    from_gymnasium,
    make,
    task_class,
)

__all__ = [
    "ALL_TASKS",
    "AUTO_MUJOCO_MAX_BATCH",
    "BACKENDS",
    "DEFAULT_SOLVER",
    "DMCEnv",
    "HARD_TASKS",
    "SOLVER_SETTINGS",
    "SPARSE_TASKS",
    "SolverSetting",
    "TASKS",
    "TEST_TASKS",
    "auto_backend",
    "available_tasks",
    "base",
    "dm_control_tasks",
    "from_dm_control",
    "from_gymnasium",
    "make",
    "rewards",
    "task_class",
    "wrappers",
]
