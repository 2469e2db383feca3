"""`boxd_mjx.tools.render`: a policy's dm_control episode rendered to MP4/GIF, or a clear error without GL;
and a PointMaze policy's gymnasium-robotics episode, the one `boxd_mjx.tools.rescore` plays.

The DMC policy is exported straight from freshly initialised actors (no training), the maze policy
is tests/maze_policy.py's goal-seeking controller. Rendering runs in a
subprocess: the test session has set MUJOCO_GL=disabled (conftest.py), and dm_control fixes its
backend at import. Which branch the CLI test checks comes from probing egl and osmesa with plain
dm_control in subprocesses: frames and files where one renders, the exit-2 error where none does.
"""
import json
import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import maze_policy
from boxd_mjx.agents import networks
from boxd_mjx.tools import render, rescore
from boxd_mjx.training import policy

TASK, OBS_SIZE, ACTION_SIZE = "cartpole-balance", 5, 1  # dm_control's position (3) + velocity (2); slider force
HIDDEN = (16, 16)
STEPS = 5
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PROBE = """
from dm_control import suite
env = suite.load("cartpole", "balance", task_kwargs={"random": 0})
env.reset()
assert env.physics.render(24, 32, camera_id=0).shape == (24, 32, 3)
"""


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    return {**env, "PYTHONPATH": REPO, **extra}


@pytest.fixture(scope="module")
def gl_backend():
    """The first of egl, osmesa that renders here with plain dm_control, or None."""
    for backend in render.BACKENDS:
        probe = subprocess.run([sys.executable, "-c", PROBE], env=_env(MUJOCO_GL=backend),
                               capture_output=True, timeout=120)
        if probe.returncode == 0:
            return backend
    return None


@pytest.fixture(scope="module")
def policy_path(tmp_path_factory):
    actor = networks.DeterministicActor(action_size=ACTION_SIZE, hidden_sizes=HIDDEN)
    params = [actor.init(jax.random.PRNGKey(seed), jnp.zeros((1, OBS_SIZE))) for seed in (0, 1)]
    stacked = jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *params)
    run_dir = str(tmp_path_factory.mktemp("run"))
    policy.export(run_dir, {"task": stacked}, task=TASK, algo="td3", seeds=[0, 1], step=0,
                  obs_size=OBS_SIZE, action_size=ACTION_SIZE, hidden_sizes=HIDDEN)
    return run_dir


def _run_script(script: str, gl_backend):
    """Runs `script` in a fresh process; without a GL backend checks the install hint and returns None."""
    done = subprocess.run([sys.executable, "-c", script], env=_env(), capture_output=True, text=True, timeout=300)
    if gl_backend is None:
        assert done.returncode == 2, done.stderr
        assert "egl" in done.stderr and "osmesa" in done.stderr and "apt-get install" in done.stderr
        return None
    return done


def test_cli_renders_an_episode_or_explains_the_missing_backend(gl_backend, policy_path, tmp_path):
    mp4_writer = not render.mp4_writer_missing()
    out = str(tmp_path / ("video.mp4" if mp4_writer else "video.gif"))
    argv = [policy_path, "--seed", "1", "--steps", str(STEPS), "--frame-every", "1", "--gif",
            "--width", "64", "--height", "48", "--fps", "10", "--out", out]
    api = dict(path=policy_path, seed=1, out=str(tmp_path / "api.gif"), steps=STEPS, width=64, height=48,
               frame_every=2)  # frames of steps 0, 2 and 4
    # The CLI, then (if it rendered) the API in the same fresh process.
    os.makedirs(tmp_path / "videos")
    into = [policy_path, "--seed", "1", "--steps", "2", "--width", "64", "--height", "48", "--gif",
            "--out", str(tmp_path / "videos")]  # a directory: the video goes inside it, named as by default
    script = ("import json, sys; from boxd_mjx.tools import render\n"
              f"rc = render.main({argv!r})\n"
              f"if rc == 0: print('INFO', json.dumps(render.render_episode(**{api!r})))\n"
              f"if rc == 0: rc = render.main({into!r})\n"
              "sys.exit(rc)\n")
    done = _run_script(script, gl_backend)
    if done is None:
        return
    assert done.returncode == 0, done.stderr
    assert f"over {STEPS} steps, {STEPS + 1} frames" in done.stdout, done.stdout  # the initial state + every step
    written = re.findall(r"^wrote (.+)$", done.stdout, re.M)
    assert str(tmp_path / "video.gif") in written
    assert out in written
    for path in written:
        assert os.path.getsize(path) > 0
    from PIL import Image

    with Image.open(tmp_path / "video.gif") as gif:
        assert gif.size == (64, 48) and 1 <= gif.n_frames <= STEPS + 1  # Pillow merges identical frames
    info = json.loads(done.stdout.split("INFO ", 1)[1].splitlines()[0])
    assert info["frames"] == 3 and info["steps"] == STEPS and info["episode_seed"] == 1000
    assert info["paths"] == [str(tmp_path / "api.gif")] and np.isfinite(info["return"]) and 0 <= info["return"] <= STEPS
    printed = float(re.search(r"return (\S+) over", done.stdout).group(1))
    assert printed == pytest.approx(info["return"], abs=0.05)  # the same episode, printed to 0.1
    assert (tmp_path / "videos" / "render_seed1.gif").stat().st_size > 0
    assert not (tmp_path / "videos.gif").exists() and not (tmp_path / "videos.mp4").exists()


def test_no_backend_is_a_clear_error(policy_path, monkeypatch, capsys):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delitem(sys.modules, "dm_control._render", raising=False)  # as if dm_control were not imported yet
    missing = {backend: (("libnothing-such.so",), hint) for backend, (_, hint) in render.BACKENDS.items()}
    monkeypatch.setattr(render, "BACKENDS", missing)
    with pytest.raises(render.RenderError, match="tried MUJOCO_GL=egl and osmesa"):
        render.choose_backend()
    assert render.main([policy_path, "--seed", "0"]) == 2
    error = capsys.readouterr().err
    assert "libosmesa6" in error and "libegl1" in error
    assert "MUJOCO_GL" not in os.environ  # nothing was chosen


def test_bad_arguments_exit_2_before_any_rendering(policy_path, tmp_path, capsys):
    assert render.main([policy_path, "--seed", "7"]) == 2
    assert "seeds are [0, 1]" in capsys.readouterr().err
    assert render.main([policy_path, "--seed", "0", "--explore"]) == 2
    assert "no explore actor" in capsys.readouterr().err
    assert render.main([str(tmp_path / "nothing"), "--seed", "0"]) == 2


def test_an_mp4_without_its_writer_is_refused_before_rendering(policy_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(render, "mp4_writer_missing", lambda: ["imageio-ffmpeg"])
    monkeypatch.setattr(render, "choose_backend", lambda **_: (_ for _ in ()).throw(AssertionError("rendered")))
    assert render.main([policy_path, "--seed", "0", "--out", str(tmp_path / "x.mp4")]) == 2
    error = capsys.readouterr().err
    assert "an MP4 needs imageio-ffmpeg" in error and "pip install imageio-ffmpeg" in error and "--out NAME.gif" in error
    assert not os.path.exists(tmp_path / "x.gif")
    with pytest.raises(render.RenderError, match="imageio-ffmpeg"):
        render.write_video([np.zeros((4, 4, 3), np.uint8)], str(tmp_path / "y.mp4"), fps=10)


@pytest.mark.skipif(bool(render.mp4_writer_missing()), reason="imageio-ffmpeg is not installed")
def test_mp4_is_written_with_every_frame(tmp_path):
    import imageio.v2 as imageio

    frames = [np.full((16, 24, 3), 40 * i, np.uint8) for i in range(5)]
    assert render.write_video(frames, str(tmp_path / "clip.mp4"), fps=10) == [str(tmp_path / "clip.mp4")]
    read = imageio.mimread(str(tmp_path / "clip.mp4"), format="FFMPEG")
    assert len(read) == 5 and read[0].shape == (16, 24, 3)


def test_gif_keeps_every_frame(tmp_path):
    frames = [np.full((8, 12, 3), 20 * i, np.uint8) for i in range(4)]  # distinct, so Pillow merges none
    paths = render.write_video(frames, str(tmp_path / "clip.gif"), fps=10)
    assert paths == [str(tmp_path / "clip.gif")]
    from PIL import Image

    with Image.open(paths[0]) as gif:
        assert gif.n_frames == 4 and gif.size == (12, 8)


@pytest.fixture(scope="module")
def maze_policy_path(tmp_path_factory):
    run_dir = str(tmp_path_factory.mktemp("maze_run"))  # no config.json: gymnasium's own 600 steps
    maze_policy.export(run_dir, {0: 4.0, 1: 2.5})
    return run_dir


def test_maze_renders_evaluates_gymnasium_episode(gl_backend, maze_policy_path, tmp_path):
    pytest.importorskip("gymnasium_robotics")
    out = str(tmp_path / "maze.gif")
    argv = [maze_policy_path, "--seed", "1", "--frame-every", "100", "--width", "64", "--height", "48", "--out", out]
    script = ("import sys; from boxd_mjx.tools import render\n"
              f"rc = render.main({argv!r})\n"
              f"if rc == 0: rc = 3 * render.main({argv[:3] + ['--camera', '0', '--out', out]!r})\n"
              "sys.exit(rc)\n")
    done = _run_script(script, gl_backend)
    if done is None:
        return
    assert done.returncode == 6, done.stdout + done.stderr  # the first renders, the second refuses camera 0
    assert "camera 0: pointmaze-medium has cameras -1 (free) to -1" in done.stderr
    # The whole episode to gymnasium-robotics' step limit: the initial frame and one every 100 steps.
    assert "(episode seed 1000)" in done.stdout and "over 600 steps, 7 frames" in done.stdout, done.stdout
    assert "MUJOCO_GL=" in done.stdout and os.path.getsize(out) > 0
    from PIL import Image

    with Image.open(out) as gif:
        assert gif.size == (64, 48)
    # The return is that of boxd_mjx.tools.rescore's episode 0 of seed 1 (printed to 0.1).
    played = rescore.evaluate(maze_policy_path, episodes=1, seeds="1", out=str(tmp_path / "eval.json"))
    printed = float(re.search(r"return (\S+) over", done.stdout).group(1))
    assert played["dm_control"]["returns"]["1"][0] > 0 and printed == pytest.approx(played["dm_control"]["returns"]["1"][0], abs=2)
