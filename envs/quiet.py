"""Third-party start-up noise kept out of a quiet process, each silenced where it starts.

- dm_control picks its GL backend when first imported. With MUJOCO_GL unset it tries GLFW first,
  which without a display fails with glfw's `GLFWError: (65550) ... DISPLAY` warning before
  dm_control moves on to EGL, then OSMesa. `headless_gl_default` makes dm_control's own choice
  without that attempt: on a machine with no display and MUJOCO_GL unset, MUJOCO_GL becomes the
  first of egl, osmesa whose library loads ("disabled" if neither does: dm_control would end with
  no renderer too). A set MUJOCO_GL, or a display, leaves everything to dm_control.
- Once dm_control.mujoco is imported, MuJoCo's warnings go to absl's logger. Compiling
  dm_control's cheetah.xml then logs that `<compiler settotalmass>` is deprecated (MuJoCo 4 still
  applies it; the compiled masses equal dm_control's, tests/test_envs_parity.py). `quiet_absl`
  drops that one message; every other warning and error still reaches the log.

`envs` calls both before its first module other than `envs.names` loads.
"""
from __future__ import annotations

import ctypes
import logging
import os
import sys
from typing import Optional

# MUJOCO_GL value -> the shared libraries it loads (the first that loads is enough).
GL_LIBRARIES = {
    "egl": ("libEGL.so.1", "libEGL.so"),
    "osmesa": ("libOSMesa.so.8", "libOSMesa.so.6", "libOSMesa.so"),
}
KNOWN_NOISE = ("compiler attribute 'settotalmass' is deprecated",)


def loadable(names: tuple[str, ...]) -> bool:
    """Whether one of the shared libraries `names` loads."""
    for name in names:
        try:
            ctypes.CDLL(name)
            return True
        except OSError:
            pass
    return False


def headless_gl_default() -> Optional[str]:
    """MUJOCO_GL for a machine without a display, set where it was unset (see the module docstring);
    returns what it set, or None where it left MUJOCO_GL alone."""
    if ("MUJOCO_GL" in os.environ or os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            or "dm_control._render" in sys.modules):  # a display, a choice made, or dm_control's already made
        return None
    backend = next((name for name, libraries in GL_LIBRARIES.items() if loadable(libraries)), "disabled")
    os.environ["MUJOCO_GL"] = backend
    return backend


class _KnownNoise(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return not any(text in record.getMessage() for text in KNOWN_NOISE)


def quiet_absl() -> None:
    """Drops the KNOWN_NOISE messages from absl's logger (once; idempotent)."""
    from absl import logging as absl_logging  # absl makes its logger first (its own class)

    logger = absl_logging.get_absl_logger()
    if not any(isinstance(f, _KnownNoise) for f in logger.filters):
        logger.addFilter(_KnownNoise())


def quiet_start() -> None:
    headless_gl_default()
    quiet_absl()
