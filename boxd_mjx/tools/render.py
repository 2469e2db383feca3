"""Renders one reference episode of an exported policy to a video (MP4 or GIF).

    boxd-render RUN_DIR_OR_POLICY --seed S [--out video.mp4] [--episode-seed R]
        [--steps 1000] [--width 480 --height 360] [--camera 0] [--fps 30] [--frame-every N] [--gif] [--explore]

    from boxd_mjx.tools.render import render_episode
    info = render_episode("runs/cheetah-run_td3_.../", seed=0, out="cheetah.mp4")
    info["paths"], info["return"], info["frames"]

Seed S's deterministic task actor (`--explore`: BOXD's explore actor) plays the env that
`boxd_mjx.tools.rescore` plays (dm_control's, or for a PointMaze gymnasium-robotics', for the same
number of steps); by default its episode 0 (`--episode-seed` = S * 1000), so the printed return is
that episode's return there. Frames come from the suite's own renderer (dm_control's
`physics.render`, gymnasium-robotics' `render_mode="rgb_array"`): one of the initial state, then
one every `--frame-every` control steps, i.e. 1 + steps // frame_every frames. The default
frame_every is round(1 / (fps * control timestep)), about real time: 3 at 30 fps for cheetah-run
(0.01 s steps, so 1000 steps = 10 s of sim time make an 11 s video at 0.9x speed). The default
camera is the task's camera 0, or the free camera (-1) of a model without cameras (the mazes).

An MP4 needs `imageio` and `imageio-ffmpeg` (pip install "boxd-mjx[video]"); an --out ending in
.mp4 without them is an error before anything renders, naming what to install. A GIF (an --out
ending in .gif, or with --gif as well) needs only Pillow; the default --out is an MP4 where the
writer is installed, else a GIF. The GL backend is MuJoCo's `MUJOCO_GL`: a value of
egl, osmesa or glfw is used as given; unset (or "disabled", the default other boxd_mjx modules set
in processes that never render) means the first of egl, osmesa whose library loads. dm_control fixes
the backend when first imported, so the choice is made before that; a backend that loads but cannot
render fails at the first frame. Either failure is a RenderError naming what was tried (CLI: exit 2).
"""
from __future__ import annotations

import argparse
import os
import sys
import warnings
from typing import Optional

import numpy as np

from boxd_mjx.training import files, rundir
from boxd_mjx.training import policy as policy_lib
from envs import quiet

BACKENDS = {  # MUJOCO_GL value -> (shared libraries it loads, what to install when they are missing)
    "egl": (quiet.GL_LIBRARIES["egl"], "apt-get install libegl1 (plus the NVIDIA driver, or Mesa's libegl-mesa0 on a CPU)"),
    "osmesa": (quiet.GL_LIBRARIES["osmesa"], "apt-get install libosmesa6"),
}
AUTO = (None, "", "off", "disable", "disabled", "false", "0")  # MUJOCO_GL values that let us choose


class RenderError(RuntimeError):
    """No GL backend works, or the arguments cannot be rendered."""


def choose_backend(dm_control: bool = True) -> str:
    """Sets MUJOCO_GL to a backend that can work (see the module docstring) and returns it.
    `dm_control`: the episode renders with dm_control, whose backend is fixed once imported."""
    hint = "; ".join(f"{b}: {install}" for b, (_, install) in BACKENDS.items())
    loaded = sys.modules.get("dm_control._render") if dm_control else None
    if loaded is not None:  # dm_control already chose; it cannot be changed in this process
        if loaded.BACKEND in AUTO:
            raise RenderError(f"dm_control was imported in this process with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                              "(no rendering); render in a fresh process, e.g. boxd-render")
        return loaded.BACKEND
    wanted = os.environ.get("MUJOCO_GL")
    if wanted not in AUTO:
        return wanted  # the user's choice; a failure shows at the first frame
    for backend, (libraries, _) in BACKENDS.items():
        if quiet.loadable(libraries):
            os.environ["MUJOCO_GL"] = backend
            return backend
    raise RenderError(f"no GL backend for MuJoCo: tried MUJOCO_GL={' and '.join(BACKENDS)}, whose libraries are "
                      f"missing. Install one ({hint}) or set MUJOCO_GL yourself")


def mp4_writer_missing() -> list[str]:
    """The packages an MP4 needs that are not installed (imageio, imageio-ffmpeg): [] where it can be written."""
    import importlib.util

    return [name for name, module in (("imageio", "imageio"), ("imageio-ffmpeg", "imageio_ffmpeg"))
            if importlib.util.find_spec(module) is None]


def check_writer(out: str) -> None:
    """RenderError if `out` is an MP4 this environment cannot write."""
    missing = mp4_writer_missing()
    if not out.lower().endswith(".gif") and missing:
        raise RenderError(f"{out}: an MP4 needs {' and '.join(missing)}, not installed here: pip install "
                          f"{' '.join(missing)} (or pip install \"boxd-mjx[video]\"); or write a GIF with --out NAME.gif")


def write_video(frames: list, out: str, fps: int, gif: bool = False) -> list[str]:
    """Writes `out` as MP4 (imageio-ffmpeg) or, for a .gif, as GIF (Pillow); with `gif` a GIF beside the
    MP4 as well. Returns the paths written."""
    check_writer(out)
    files.make_dir(os.path.dirname(os.path.abspath(out)), link_ok=True)
    stem, ext = os.path.splitext(out)
    for path in (out, stem + ".gif"):
        rundir.refuse_symlink(path)  # the video may land in a run directory: never through a link
    paths = []
    if ext.lower() != ".gif":
        import imageio.v2 as imageio

        with warnings.catch_warnings():  # ffmpeg starts as a subprocess (fork + exec), which JAX warns of
            warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
            imageio.mimwrite(out, frames, format="FFMPEG", fps=fps, macro_block_size=2)  # yuv420p: even sizes
        paths.append(out)
    if ext.lower() == ".gif" or gif:
        from PIL import Image

        images = [Image.fromarray(frame) for frame in frames]
        path = stem + ".gif"
        images[0].save(path, save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
        paths.append(path)
    return paths


def video_path(out: Optional[str], run_dir: str, seed: int) -> str:
    """Where the video goes: `out`, or RUN_DIR/render_seed{seed}.mp4 (.gif without an MP4 writer);
    inside `out` if it is a directory. RenderError for another extension than .mp4 or .gif."""
    name = f"render_seed{seed}.{'gif' if mp4_writer_missing() else 'mp4'}"
    out = out or os.path.join(run_dir, name)
    if os.path.isdir(out) or out.endswith(os.sep):
        out = os.path.join(out, name)
    if os.path.splitext(out)[1].lower() not in (".mp4", ".gif"):
        raise RenderError(f"--out {out!r}: give a .mp4 or .gif path, or a directory to write {name} in")
    return out


def render_episode(path: str, seed: int, out: Optional[str] = None, episode_seed: Optional[int] = None,
                   steps: int = 1000, width: int = 480, height: int = 360, camera: int | str | None = None,
                   fps: int = 30, frame_every: Optional[int] = None, explore: bool = False, gif: bool = False,
                   log=lambda _: None) -> dict:
    """Plays and renders one episode (see the module docstring); `out` defaults to
    RUN_DIR/render_seed{seed}.mp4, and an `out` that is a directory gets that name inside it.
    Returns the paths written, the return, the frame count and more; `log` is given a note for a
    policy written without array hashes."""
    from boxd_mjx.training import config as config_lib
    from boxd_mjx.tools import rescore

    policy = policy_lib.load(path)
    if not policy.verified:
        log(rescore.unverified_note(policy_lib.policy_dir(path)))
    if seed not in policy.seeds:
        raise RenderError(f"seed {seed} is not in this policy; its seeds are {list(policy.seeds)}")
    if explore and not policy.has_explore:
        raise RenderError(f"this {policy.algo} policy has no explore actor (only BOXD policies do)")
    if steps < 0 or fps < 1 or (frame_every is not None and frame_every < 1) or width < 1 or height < 1:
        raise RenderError("steps must be >= 0, fps, frame_every, width and height >= 1")
    run_dir = os.path.dirname(os.path.abspath(policy_lib.policy_dir(path)))
    try:  # the suite evaluate plays, for as many steps
        reference = rescore.reference_of(policy.task)
        reference.check_installed()
        horizon = rescore.reference_horizon(policy.task, run_dir)
    except (rescore.EvaluateError, config_lib.ConfigError) as error:
        raise RenderError(str(error)) from error
    out = video_path(out, run_dir, seed)
    check_writer(out)  # before anything renders
    if camera is not None:
        camera = int(camera) if str(camera).lstrip("-").isdigit() else camera
    backend = choose_backend(dm_control=reference is rescore.DM_CONTROL)  # before dm_control is imported
    import mujoco
    episode_seed = rescore.episode_seed(seed, 0) if episode_seed is None else episode_seed
    try:  # the backend opens at import (EGL: its display) and the context at the first frame
        env = reference.episode(policy.task, episode_seed, horizon, frame=(height, width, camera))
        model, camera = env.model, env.camera
        buffer = model.vis.global_  # the offscreen buffer the suite renders into
        if width > buffer.offwidth or height > buffer.offheight:
            raise RenderError(f"{width}x{height} exceeds {policy.task}'s offscreen buffer, "
                              f"{buffer.offwidth}x{buffer.offheight}")
        if isinstance(camera, int) and not -1 <= camera < model.ncam:
            raise RenderError(f"camera {camera}: {policy.task} has cameras -1 (free) to {model.ncam - 1}")
        if isinstance(camera, str) and mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
            names = [model.camera(i).name for i in range(model.ncam)]
            raise RenderError(f"camera {camera!r}: {policy.task} has no such camera; its cameras: {names or 'none'}")
        obs = env.reset()
        frames = [env.frame()]
    except RenderError:
        raise
    except Exception as error:
        raise RenderError(f"rendering with MUJOCO_GL={backend} failed: {type(error).__name__}: {str(error).rstrip('.')}. "
                          f"Set MUJOCO_GL to another backend (egl, osmesa) or install one: "
                          + "; ".join(install for _, install in BACKENDS.values())) from error
    frame_every = frame_every or max(1, round(1 / (fps * env.control_timestep)))
    total, played, done = 0.0, 0, False
    while played < steps and not done:
        obs, reward, done, _ = env.step(policy.act(obs, seed, explore=explore))
        total, played = total + reward, played + 1
        if played % frame_every == 0:
            frames.append(env.frame())
    paths = write_video(frames, out, fps, gif=gif)
    return {"paths": [os.path.abspath(p) for p in paths], "return": float(total), "frames": len(frames),
            "steps": played, "task": policy.task, "seed": seed, "episode_seed": episode_seed,
            "reference": reference.name, "camera": camera, "frame_every": frame_every, "fps": fps, "backend": backend,
            "speed": frame_every * env.control_timestep * fps}  # sim seconds per video second


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="boxd-render", description=__doc__.split("\n\n")[0])
    parser.add_argument("path", help="a run directory or its policy/ directory")
    parser.add_argument("--seed", type=int, required=True, help="the policy seed to play")
    parser.add_argument("--out", default=None, help="video path, .mp4 (needs imageio-ffmpeg) or .gif, or a "
                                                    "directory to write it in (default RUN_DIR/render_seed{S}.mp4, "
                                                    "or .gif without imageio-ffmpeg)")
    parser.add_argument("--episode-seed", type=int, default=None,
                        help="the env's seed: dm_control's random, gymnasium's reset seed (default S * 1000)")
    parser.add_argument("--steps", type=int, default=1000, help="control steps at most (default 1000)")
    parser.add_argument("--width", type=int, default=480)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--camera", default=None, help="camera id or name (default 0; -1, the free camera, for the mazes)")
    parser.add_argument("--fps", type=int, default=30)
    parser.add_argument("--frame-every", type=int, default=None, help="control steps per frame (default: about real time)")
    parser.add_argument("--gif", action="store_true", help="write a GIF next to the MP4 as well")
    parser.add_argument("--explore", action="store_true", help="play BOXD's explore actor instead of the task actor")
    args = parser.parse_args(argv)
    try:
        info = render_episode(args.path, args.seed, args.out, args.episode_seed, args.steps, args.width, args.height,
                              args.camera, args.fps, args.frame_every, args.explore, args.gif,
                              log=lambda line: print(line, file=sys.stderr))
    except (policy_lib.PolicyError, files.RunFileError, rundir.UnsafePathError, RenderError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for p in info["paths"]:
        print(f"wrote {p}")
    print(f"{info['task']} seed {info['seed']} (episode seed {info['episode_seed']}): return {info['return']:.1f} "
          f"over {info['steps']} steps, {info['frames']} frames at {info['fps']} fps "
          f"({info['speed']:.2f}x real time, MUJOCO_GL={info['backend']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
