"""The Python API starts quietly: no GLFW attempt without a display, and absl's known MuJoCo
deprecation (dm_control's cheetah.xml) dropped while other warnings still reach the log.

Each case runs in a fresh process: dm_control picks its GL backend once, at its first import, and
the test session has set MUJOCO_GL=disabled (conftest.py)."""
import os
import subprocess
import sys

from envs import quiet

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _python(code: str, **env):
    clean = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY", "WAYLAND_DISPLAY")}
    return subprocess.run([sys.executable, "-c", code], env={**clean, "PYTHONPATH": REPO, **env},
                          capture_output=True, text=True, timeout=300)


def test_an_env_made_without_a_display_tries_no_glfw():
    done = _python("import os, envs; envs.make('cheetah-run', backend='mujoco'); "
                   "from dm_control import _render; print(os.environ['MUJOCO_GL'], _render.BACKEND)")
    assert done.returncode == 0, done.stderr
    assert "GLFW" not in done.stdout + done.stderr and "DISPLAY" not in done.stderr
    chosen = next((name for name, libraries in quiet.GL_LIBRARIES.items() if quiet.loadable(libraries)), "disabled")
    gl, backend = done.stdout.split()
    assert gl == chosen and backend in (chosen, "disable")  # dm_control's own choice, minus the GLFW attempt


def test_a_set_mujoco_gl_or_a_display_is_left_alone(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert quiet.headless_gl_default() is None and os.environ["MUJOCO_GL"] == "osmesa"
    monkeypatch.delenv("MUJOCO_GL")
    monkeypatch.setenv("DISPLAY", ":0")
    assert quiet.headless_gl_default() is None and "MUJOCO_GL" not in os.environ


def test_absl_drops_the_settotalmass_deprecation_and_keeps_other_warnings():
    code = ("import envs.registry\n"
            "from dm_control import suite\n"
            "suite.load('cheetah', 'run')\n"  # MuJoCo compiles cheetah.xml through dm_control's callback
            "from absl import logging\n"
            "logging.warning('a real problem')\n")
    done = _python(code, MUJOCO_GL="disabled")
    assert done.returncode == 0, done.stderr
    assert "settotalmass" not in done.stderr
    assert "a real problem" in done.stderr
    unfiltered = _python("from dm_control import suite\nsuite.load('cheetah', 'run')\n", MUJOCO_GL="disabled")
    assert "settotalmass" in unfiltered.stderr  # the message this filter exists for
