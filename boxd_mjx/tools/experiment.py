"""Run every (task, algorithm) pair of an experiment, each as its own training run.

    boxd-experiment --tasks cheetah-run hopper-hop --algos td3 boxd-td3 \
        --seeds 0-9 --steps 1000000 --out runs/first --concurrent 2 -- --schedule-steps 3000000

Each pair trains all its seeds in one program, in `OUT/<task>_<algo>/`, as `boxd-train` would (flags
after `--` go to every run; each run is a process of its own, importing this very package). The experiment can be stopped and started again with the same command:
a finished pair is skipped, an unfinished one resumes from its latest checkpoint, and one that never
reached a checkpoint starts over (its old directory is kept aside as `<name>.restarted-<time>`).
`--concurrent N` runs N pairs at once as separate processes, which share the machine (on a GPU each
gets an equal share of its memory). `OUT/manifest.json` records every pair's command, status, wall
time and final IQM (on the PointMazes also the final success rates), with the versions and the device.
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import subprocess
import sys
import time
from typing import Optional, Sequence

MANIFEST = "manifest.json"
SUMMARY_REMEDY = "delete it (resuming the run writes it again), then run the command again"
TRAIN = [sys.executable, "-m", "boxd_mjx.tools.train"]  # the training command of every pair


def pair_name(task: str, algo: str) -> str:
    return f"{task}_{algo}"


def pair_state(run_dir: str) -> str:
    """'new', 'finished', 'resumable' (has a checkpoint) or 'stale' (a directory without one)."""
    from boxd_mjx.training import files

    if not os.path.isdir(run_dir) or not os.listdir(run_dir):
        return "new"
    summary = os.path.join(run_dir, "summary.json")
    if os.path.exists(summary) and files.read_json(summary, SUMMARY_REMEDY).get("status") == "finished":
        return "finished"
    checkpoints = os.path.join(run_dir, "checkpoints")
    has_checkpoint = os.path.isdir(checkpoints) and any(name.isdigit() for name in os.listdir(checkpoints))
    return "resumable" if has_checkpoint else "stale"


def pair_command(task: str, algo: str, args: argparse.Namespace, extra: Sequence[str], resume: bool) -> list[str]:
    run_dir = os.path.join(args.out, pair_name(task, algo))
    if resume:
        return [*TRAIN, "--resume", run_dir, "--no-progress"]
    return [*TRAIN, "--task", task, "--algo", algo, "--seeds", args.seeds,
            "--steps", str(args.steps), "--out", args.out, "--name", pair_name(task, algo), "--no-progress", *extra]


def check_pairs(args: argparse.Namespace, extra: Sequence[str]) -> None:
    """Every pair's config is parsed and validated before any run starts (the training command's own checks)."""
    from boxd_mjx.tools import train
    from boxd_mjx.training import build
    from boxd_mjx.training import config as config_lib

    for task in args.tasks:
        for algo in args.algos:
            command = pair_command(task, algo, args, extra, resume=False)[len(TRAIN):]
            try:
                config_lib.check_choice("task", task)
                config_lib.check_choice("algo", algo)
                removed = config_lib.removed_flag(command)
                if removed:
                    raise config_lib.ConfigError(removed)
                build.settle(train.parse_args(command))
            except SystemExit as error:  # tyro's own parse error, already printed
                raise config_lib.ConfigError(f"{task} / {algo}: the flags {list(extra)} do not parse") from error
            except config_lib.ConfigError as error:
                raise config_lib.ConfigError(f"{task} / {algo}: {error}") from None


def _environment(concurrent: int) -> dict[str, str]:
    env = dict(os.environ)
    # The runs import the package this process imported (a checkout's, or the installed one).
    package_root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    if concurrent > 1:  # each process would otherwise take 75 % of the GPU's memory
        env.setdefault("XLA_PYTHON_CLIENT_MEM_FRACTION", f"{0.9 / concurrent:.3f}")
    return env


def _versions() -> dict[str, str]:
    from importlib import metadata

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "dm-control"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def _device() -> str:
    try:
        out = subprocess.run(["nvidia-smi", "--query-gpu=name", "--format=csv,noheader"], capture_output=True,
                             text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip().splitlines()[0]
    except (OSError, subprocess.SubprocessError):
        pass
    return f"cpu ({os.cpu_count()} cores)"


def run_experiment(args: argparse.Namespace, extra: Sequence[str], log=print) -> dict:
    """Every pair not finished yet, `args.concurrent` at a time; the manifest, kept up to date."""
    from boxd_mjx.training import files

    files.make_dir(args.out, link_ok=True)
    manifest = open_manifest(args, extra)
    queue = plan_pairs(args, extra, log)
    running: dict[str, tuple[subprocess.Popen, float]] = {}
    failures = 0
    try:
        while queue or running:
            while queue and len(running) < args.concurrent:
                name, command = queue.pop(0)
                running[name] = start_pair(args, manifest, name, command, log)
            time.sleep(args.poll_s)
            for name, (process, started) in list(running.items()):
                if process.poll() is not None:
                    del running[name]
                    failures += not finish_pair(args, manifest, name, process.returncode, started, log)
    except KeyboardInterrupt:
        for name, (process, _) in running.items():
            process.send_signal(2)
        for name, (process, _) in running.items():
            process.wait()
            manifest["pairs"][name]["status"] = "interrupted"
        write_manifest(args, manifest)
        raise
    manifest["failures"] = failures
    write_manifest(args, manifest)
    return manifest


def open_manifest(args: argparse.Namespace, extra: Sequence[str]) -> dict:
    """This call's manifest, keeping the pairs an earlier call recorded."""
    manifest = {"command": sys.argv, "tasks": args.tasks, "algos": args.algos, "seeds": args.seeds,
                "steps": args.steps, "extra_flags": list(extra), "concurrent": args.concurrent,
                "versions": _versions(), "device": _device(), "pairs": {}}
    path = os.path.join(args.out, MANIFEST)
    if os.path.exists(path):
        from boxd_mjx.training import files

        pairs = files.read_json(path, "delete it (the experiment writes it again; each pair's own directory says "
                                      "where it stands), then run the command again").get("pairs", {})
        manifest["pairs"] = pairs if isinstance(pairs, dict) else {}
    return manifest


def write_manifest(args: argparse.Namespace, manifest: dict) -> None:
    from boxd_mjx.training import files

    files.write_json(os.path.join(args.out, MANIFEST), manifest)


def plan_pairs(args: argparse.Namespace, extra: Sequence[str], log=print) -> list[tuple[str, list[str]]]:
    """(name, command) of every pair to run: finished ones are skipped, one with a checkpoint
    resumes, and one that never reached a checkpoint starts over (its directory set aside)."""
    queue = []
    for task in args.tasks:
        for algo in args.algos:
            name = pair_name(task, algo)
            run_dir = os.path.join(args.out, name)
            state = pair_state(run_dir)
            if state == "finished":
                log(f"{name}: finished already, skipped")
                continue
            if state == "stale":
                aside = f"{run_dir}.restarted-{datetime.datetime.now():%Y%m%d-%H%M%S}"
                os.rename(run_dir, aside)
                log(f"{name}: no checkpoint to resume from; the old directory is now {aside}")
            queue.append((name, pair_command(task, algo, args, extra, resume=state == "resumable")))
    return queue


def start_pair(args: argparse.Namespace, manifest: dict, name: str, command: list[str],
               log=print) -> tuple[subprocess.Popen, float]:
    """The pair's process, started with its output appended to OUT/<name>.log, and its start time."""
    log(f"{name}: {'resuming' if '--resume' in command else 'starting'}")
    with open(os.path.join(args.out, f"{name}.log"), "a") as out:
        process = subprocess.Popen(command, stdout=out, stderr=subprocess.STDOUT, env=_environment(args.concurrent))
    manifest["pairs"][name] = {"command": command, "status": "running",
                               "started": datetime.datetime.now().isoformat(timespec="seconds")}
    write_manifest(args, manifest)
    return process, time.time()


def finish_pair(args: argparse.Namespace, manifest: dict, name: str, returncode: int, started: float,
                log=print) -> bool:
    """A pair's ended process recorded in the manifest, with its final scores; whether it succeeded."""
    entry = manifest["pairs"][name]
    entry["returncode"] = returncode
    entry["wall_s"] = entry.get("wall_s", 0.0) + time.time() - started
    entry["status"] = "finished" if returncode == 0 else f"failed (rc {returncode})"
    from boxd_mjx.training import files

    path = os.path.join(args.out, name, "summary.json")
    if os.path.exists(path):  # a run refused before it started has none
        try:
            summary = files.read_json(path, SUMMARY_REMEDY)
        except files.RunFileError as error:
            log(f"{name}: {error}")
        else:
            entry["final"] = summary.get("final")
            if "final_success" in summary:  # a goal task (the PointMazes): its success rates too
                entry["final_success"] = summary["final_success"]
            entry["step"] = summary.get("step")
    log(f"{name}: {entry['status']}, {entry['wall_s']:.0f} s" + (
        f", final IQM {entry['final']['iqm']:.1f}" if entry.get("final", {}).get("iqm") is not None else ""))
    write_manifest(args, manifest)
    return returncode == 0


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    parser = argparse.ArgumentParser(prog="boxd-experiment", description=__doc__.split("\n\n")[0],
                                     epilog="Flags after -- are passed to every boxd-train run.")
    parser.add_argument("--tasks", nargs="+", required=True, help="tasks, e.g. cheetah-run hopper-hop")
    parser.add_argument("--algos", nargs="+", required=True,
                        help="algorithms, e.g. td3 boxd-td3 (any of boxd-train's --algo: boxd-train --help)")
    parser.add_argument("--seeds", default="0-9", help="seeds of every run (default 0-9)")
    parser.add_argument("--steps", type=int, default=1_000_000, help="environment steps per seed (default 1,000,000)")
    parser.add_argument("--out", required=True, help="the experiment's directory")
    parser.add_argument("--concurrent", type=int, default=1, help="runs at once (default 1)")
    parser.add_argument("--poll-s", type=float, default=2.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    from boxd_mjx.training import config as config_lib

    try:
        if args.concurrent < 1:
            raise config_lib.ConfigError(f"--concurrent {args.concurrent}: must be at least 1")
        check_pairs(args, extra)
    except config_lib.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    from boxd_mjx.training import files

    try:
        files.make_dir(args.out, link_ok=True)
    except (files.WriteError, OSError) as error:
        print(f"error: --out {args.out!r}: cannot create the experiment's directory ({getattr(error, 'cause', error)})",
              file=sys.stderr)
        return 2
    try:
        manifest = run_experiment(args, extra)
    except (files.WriteError, files.RunFileError) as error:  # --out unusable, a damaged manifest or summary
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: run the same command again to resume", file=sys.stderr)
        return 130
    return 1 if manifest["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
