"""MJX ports of the DeepMind Control Suite tasks used by BOXD, with dm_control's semantics.

    import envs
    env = envs.make("cheetah-run")               # Brax Env: reset(key), step(state, action)
    env = envs.wrappers.wrap(env)                # 1000-step limit + fresh auto-reset
    state = envs.from_dm_control(env, physics)   # parity hook against dm_control

`import envs` is cheap: the task, backend and solver names (`envs.names`) import nothing, and
everything else, MuJoCo, JAX and the registry's registration of every task with Brax, loads on
first use of a name below (or with `import envs.registry`).
See envs/README.md for model edits, solver settings and measured parity.
"""

import contextlib as _contextlib
import importlib as _importlib
import importlib.util as _importlib_util
import io as _io
import sys as _sys

from envs.names import ALL_TASKS, HARD_TASKS, SPARSE_TASKS, TASKS, TEST_TASKS


class _QuietStart:
    """Before the first envs module other than `envs.names` loads: `envs.quiet.quiet_start` (no
    GLFW attempt without a display, absl's known deprecation dropped), and mujoco.mjx imported with
    its stdout swallowed: mujoco-mjx prints "Failed to import warp" when its optional Warp backend is
    absent (we run MJX's JAX backend), and that line stays out of every command's output."""

    @classmethod
    def find_spec(cls, fullname, path=None, target=None):
        if fullname.startswith("envs.") and fullname not in ("envs.names", "envs.quiet") and cls in _sys.meta_path:
            _sys.meta_path.remove(cls)
            from envs import quiet

            quiet.quiet_start()
            if "mujoco.mjx" not in _sys.modules:
                with _contextlib.redirect_stdout(_io.StringIO()):
                    import mujoco.mjx  # noqa: F401
        return None  # the usual finders load the module itself


_sys.meta_path.insert(0, _QuietStart)

# name -> the module that defines it, imported on first use.
_EXPORTS = {
    "DEFAULT_SOLVER": "envs.base",
    "SOLVER_SETTINGS": "envs.base",
    "DMCEnv": "envs.base",
    "SolverSetting": "envs.base",
    **{name: "envs.registry" for name in (
        "AUTO_MUJOCO_MAX_BATCH", "BACKENDS", "auto_backend", "available_tasks", "dm_control_tasks",
        "domain_of", "from_dm_control", "from_gymnasium", "make", "make_task_set", "task_class")},
}

__all__ = sorted([*_EXPORTS, "ALL_TASKS", "HARD_TASKS", "SPARSE_TASKS", "TASKS", "TEST_TASKS", "base", "names",
                  "rewards", "wrappers"])


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(_importlib.import_module(_EXPORTS[name]), name)
    if not name.startswith("_") and _importlib_util.find_spec(f"envs.{name}") is not None:
        return _importlib.import_module(f"envs.{name}")  # a submodule: envs.wrappers, envs.parity, ...
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
