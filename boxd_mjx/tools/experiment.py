"""Run an experiment: every (task, algorithm, grid point) run, packed into as few compiled programs as they allow.

    boxd-experiment --tasks hopper-hop hopper-stand --algos td3 boxd-td3 --seeds 0-9 \
        --steps 1000000 --out runs/hopper -- --schedule-steps 3000000 --preset paper
    boxd-experiment --tasks cheetah-run --algos boxd-td3 --grid dropout=0.01,0.1 schedule=step,linear ...

Each run trains all its seeds and writes its own run directory, `OUT/<task>_<algo>[_<grid point>]/`,
exactly as `boxd-train` would (flags after `--` go to every run). Runs that can share a compiled
program are packed into one (`--pack on`, the default): tasks of one domain and grid points of
hyperparameters are rows of one learner's update; different algorithms are groups of one loop body
whose envs step together. Each program is a process of its own; `--pack off` gives one process per
run. `--concurrent N` runs N programs at once (on a GPU each gets an equal share of its memory).
`--launcher ray` runs each program as a Ray task on a Ray cluster instead, one GPU each where the
cluster has GPUs; --out must then be storage every node sees at the same path.

The experiment can be stopped and started again with the same command: a finished run is skipped,
an unfinished one resumes from its latest checkpoint (runs resume packed with the runs at the same
step), and one that never reached a checkpoint starts over (its old directory is kept aside as
`<name>.restarted-<time>`). `OUT/manifest.json` records every program (its runs, command, status and
wall time) and every run's status and final IQM, with the versions and the device. Each program's
output goes to `OUT/<program>.log`; its evaluation lines are echoed here as they come.
"""
from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Optional, Sequence

MANIFEST = "manifest.json"
PROGRAMS = "programs"  # OUT/programs/<name>.json: the configs one program trains
EXPERIMENT = [sys.executable, "-m", "boxd_mjx.tools.experiment"]  # a program's process runs this with --program
LAUNCHERS = ("local", "ray")
SUMMARY_REMEDY = "delete it (resuming the run writes it again), then run the command again"


@dataclasses.dataclass(frozen=True)
class Run:
    """One run of the experiment: its name (its directory under OUT) and its config."""

    name: str
    config: Any  # a TrainConfig, out and name set; resume set when it continues a checkpoint
    state: str  # 'new', 'resumable' or 'finished' (see `run_state`)
    step: int = 0  # the step it continues from


def run_state(run_dir: str) -> tuple[str, int]:
    """('new' | 'finished' | 'resumable' | 'stale', the step to continue from) of a run directory:
    resumable has a checkpoint, stale is a directory without one."""
    from boxd_mjx.training import files

    if not os.path.isdir(run_dir) or not os.listdir(run_dir):
        return "new", 0
    summary = os.path.join(run_dir, "summary.json")
    if os.path.exists(summary) and files.read_json(summary, SUMMARY_REMEDY).get("status") == "finished":
        return "finished", 0
    checkpoints = os.path.join(run_dir, "checkpoints")
    steps = sorted(int(n) for n in os.listdir(checkpoints) if n.isdigit()) if os.path.isdir(checkpoints) else []
    return ("resumable", steps[-1]) if steps else ("stale", 0)


def run_name(task: str, algo: str, point: str = "") -> str:
    return f"{task}_{algo}" + (f"_{point}" if point else "")


def experiment_runs(tasks: Sequence[str], algos: Sequence[str], base_flags: Sequence[str], out: str,
                    grid_specs: Sequence[str] = (), log=print) -> list[Run]:
    """Every run of the experiment, each config parsed and settled before anything runs (the
    training command's own checks); finished runs are kept (state 'finished'), stale ones set aside."""
    from boxd_mjx.tools import train
    from boxd_mjx.training import build, grid
    from boxd_mjx.training import config as config_lib

    removed = config_lib.removed_flag(base_flags)
    if removed:
        raise config_lib.ConfigError(removed)
    points = grid.parse(grid_specs)
    runs = []
    for task in tasks:
        for algo in algos:
            config_lib.check_choice("task", task)
            config_lib.check_choice("algo", algo)
            try:
                base = train.parse_args(["--task", task, "--algo", algo, "--out", out, "--no-progress", *base_flags])
            except SystemExit as error:  # tyro's own parse error, already printed
                raise config_lib.ConfigError(f"{task} / {algo}: the flags {list(base_flags)} do not parse") from error
            for point in grid.expand(base, points):
                name = run_name(task, algo, point.label)
                try:
                    build.settle(point.config)
                except config_lib.ConfigError as error:
                    raise config_lib.ConfigError(f"{name}: {error}") from None
                runs.append(_with_state(Run(name=name, config=point.config.replace(name=name), state="new"), out, log))
    return runs


def grid_runs(config: Any, grid_specs: Sequence[str], log=print) -> list[Run]:
    """`config` (out: the grid's directory) at every point of the grid, a run each named by its point."""
    from boxd_mjx.training import build, grid
    from boxd_mjx.training import config as config_lib

    runs = []
    for point in grid.expand(config, grid.parse(grid_specs)):
        try:
            build.settle(point.config)
        except config_lib.ConfigError as error:
            raise config_lib.ConfigError(f"--grid point {point.label}: {error}") from None
        runs.append(_with_state(Run(name=point.label, config=point.config.replace(name=point.label), state="new"),
                                config.out, log))
    return runs


def _with_state(run: Run, out: str, log=print) -> Run:
    run_dir = os.path.join(out, run.name)
    state, step = run_state(run_dir)
    if state == "stale":
        aside = f"{run_dir}.restarted-{datetime.datetime.now():%Y%m%d-%H%M%S}"
        os.rename(run_dir, aside)
        log(f"{run.name}: no checkpoint to resume from; the old directory is now {aside}")
        state = "new"
    config = run.config.replace(resume=run_dir) if state == "resumable" else run.config
    return dataclasses.replace(run, config=config, state=state, step=step)


def plan_programs(runs: Sequence[Run], pack: bool) -> list[list[Run]]:
    """The unfinished runs grouped into programs: with `pack`, those that share one (`pack.plan`)
    and continue from the same step; else one program a run."""
    from boxd_mjx.training import build, pack as pack_lib, resume

    todo = [run for run in runs if run.state != "finished"]
    if not pack:
        return [[run] for run in todo]
    programs = []
    for step in sorted({run.step for run in todo}):
        at_step = [run for run in todo if run.step == step]
        settled = [resume.read_run_config(r.config.resume) if r.config.resume else build.settle(r.config)
                   for r in at_step]
        programs += [[at_step[i] for i in members] for members in pack_lib.plan(settled)]
    return programs


def program_name(runs: Sequence[Run]) -> str:
    if len(runs) == 1:
        return runs[0].name
    tasks = "+".join(dict.fromkeys(r.config.task for r in runs))
    return f"{tasks}_{len(runs)}runs"


# ---------------------------------------------------------------------------------------------
# Running the programs: one process each, `concurrent` at a time
# ---------------------------------------------------------------------------------------------


def _environment(concurrent: int) -> dict[str, str]:
    env = dict(os.environ)
    # The programs import the package this process imported (a checkout's, or the installed one).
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


class LocalProgram:
    """A program's process on this machine, its output appended to `log_path`."""

    def __init__(self, command: list[str], log_path: str, concurrent: int):
        with open(log_path, "a") as log_file:
            self.process = subprocess.Popen(command, stdout=log_file, stderr=subprocess.STDOUT,
                                            env=_environment(concurrent))
        self.result: Optional[dict] = None
        self.error: Optional[str] = None
        self.cancelled = False

    def poll(self) -> Optional[int]:
        return self.process.poll()

    def interrupt(self) -> None:
        self.process.send_signal(signal.SIGINT)

    def wait(self) -> None:
        self.process.wait()


@dataclasses.dataclass
class Running:
    """A program's process or Ray task (`handle`), its log (and how far this process has echoed
    it) and when it started (None while a Ray task waits for its resources)."""

    name: str
    runs: list[Run]
    handle: Any  # LocalProgram or ray_launcher.RayProgram
    log_path: str
    started: Optional[float]
    echoed: int = 0


class Experiment:
    """The experiment's directory, its manifest and its programs' processes (or Ray tasks)."""

    def __init__(self, args: argparse.Namespace, extra: Sequence[str], log=print, ray_cluster: Optional[dict] = None):
        self.args, self.extra, self.log = args, list(extra), log
        self.ray_cluster = ray_cluster  # with --launcher ray: ray_launcher.cluster()
        self.manifest = self._open_manifest()

    def _open_manifest(self) -> dict:
        """This call's manifest, keeping the runs and programs an earlier call recorded."""
        args = self.args
        manifest = {"command": sys.argv, "tasks": args.tasks, "algos": args.algos, "seeds": args.seeds,
                    "steps": args.steps, "grid": args.grid, "pack": args.pack, "extra_flags": self.extra,
                    "launcher": args.launcher, "concurrent": args.concurrent, "versions": _versions()}
        if self.ray_cluster is None:
            manifest["device"] = _device()
        else:
            from boxd_mjx.tools import ray_launcher

            manifest["device"] = ray_launcher.describe(self.ray_cluster)
            manifest["ray"] = {**self.ray_cluster, "cpus_per_program": args.ray_cpus_per_program,
                               "gpus_per_program": args.ray_gpus_per_program}
        manifest.update(programs={}, runs={})
        path = os.path.join(args.out, MANIFEST)
        if os.path.exists(path):
            from boxd_mjx.training import files

            earlier = files.read_json(path, "delete it (the experiment writes it again; each run's own directory "
                                            "says where it stands), then run the command again")
            for key in ("programs", "runs"):
                manifest[key] = earlier.get(key) if isinstance(earlier.get(key), dict) else {}
        return manifest

    def write_manifest(self) -> None:
        from boxd_mjx.training import files

        files.write_json(os.path.join(self.args.out, MANIFEST), self.manifest)

    def run(self, programs: list[list[Run]]) -> int:
        """Every program, `concurrent` at a time (with Ray and no --concurrent: all submitted, the
        cluster's resources deciding how many run at once); the number that failed."""
        queue, running, failures = list(programs), [], 0
        at_once = self.args.concurrent or (len(programs) if self.ray_cluster is not None else 1)
        try:
            while queue or running:
                while queue and len(running) < at_once:
                    running.append(self.start(queue.pop(0)))
                time.sleep(self.args.poll_s)
                for program in list(running):
                    self.echo(program)
                    if program.handle.poll() is not None:
                        self.echo(program)  # what it wrote since the last look
                        running.remove(program)
                        failures += not self.finish(program)
        except KeyboardInterrupt:
            for program in running:
                program.handle.interrupt()
            for program in running:
                program.handle.wait()
                self.echo(program)
                self._interrupted(program)
            self.write_manifest()
            raise
        self.manifest["failures"] = failures
        self.write_manifest()
        return failures

    def start(self, runs: list[Run]) -> Running:
        """The program's process (or Ray task), started on its config file with its output in
        OUT/<program>.log."""
        out, name = self.args.out, program_name(runs)
        from boxd_mjx.training import files

        files.make_dir(os.path.join(out, PROGRAMS))
        spec = os.path.join(out, PROGRAMS, f"{name}.json")
        files.write_json(spec, {"runs": [dataclasses.asdict(run.config) for run in runs]})
        command = [*EXPERIMENT, "--program", spec]
        verb = "resuming" if runs[0].state == "resumable" else "starting"
        where = " as a Ray task" if self.ray_cluster is not None else ""
        self.log(f"{name}: {verb} {len(runs)} run{'s' if len(runs) != 1 else ''} in one program{where}: "
                 + ", ".join(run.name for run in runs))
        log_path = os.path.join(out, f"{name}.log")
        echoed = os.path.getsize(log_path) if os.path.exists(log_path) else 0
        now = datetime.datetime.now().isoformat(timespec="seconds")
        entry = {"runs": [run.name for run in runs], "command": command}
        if self.ray_cluster is None:
            handle, started, status = LocalProgram(command, log_path, self.args.concurrent), time.time(), "running"
            entry["started"] = now
        else:
            from boxd_mjx.tools import ray_launcher

            cpus, gpus = self.args.ray_cpus_per_program, self.args.ray_gpus_per_program
            handle = ray_launcher.RayProgram(os.path.abspath(spec), os.path.abspath(log_path), name, cpus, gpus)
            started, status = None, "queued"  # running once the task's first line is in the log
            entry.update(launcher="ray", cpus=cpus, gpus=gpus, submitted=now)
        self.manifest["programs"][name] = {**entry, "status": status}
        for run in runs:
            self.manifest["runs"][run.name] = {"program": name, "status": status}
        self.write_manifest()
        return Running(name=name, runs=runs, handle=handle, log_path=log_path, started=started, echoed=echoed)

    def echo(self, program: Running) -> None:
        """The program's new evaluation, warning and error lines, prefixed by its name; a Ray
        task's first line marks the program running."""
        try:
            with open(program.log_path) as f:
                f.seek(program.echoed)
                text = f.read()
                program.echoed = f.tell()
        except OSError:
            return
        from boxd_mjx.tools.ray_launcher import STARTED

        for line in text.splitlines():
            if line.startswith(STARTED) and program.started is None:
                program.started = time.time()
                self.manifest["programs"][program.name].update(
                    status="running", node=line[len(STARTED):],
                    started=datetime.datetime.now().isoformat(timespec="seconds"))
                for run in program.runs:
                    self.manifest["runs"][run.name]["status"] = "running"
                self.write_manifest()
                self.log(f"  [{program.name}] {line}")
            elif line.startswith(("step ", "WARNING", "error", "estimate", "compiled")) or " step " in line[:80]:
                self.log(f"  [{program.name}] {line}")

    def _wall_s(self, program: Running) -> float:
        if program.handle.result is not None:  # a Ray task's own clock
            return program.handle.result["wall_s"]
        return time.time() - program.started if program.started is not None else 0.0

    def _interrupted(self, program: Running) -> None:
        entry = self.manifest["programs"][program.name]
        if program.handle.cancelled and program.started is None:  # a Ray task that never started
            entry["status"] = "cancelled before it started"
            for run in program.runs:
                self.manifest["runs"][run.name]["status"] = "not started"
            return
        entry["status"] = "interrupted"
        entry["wall_s"] = entry.get("wall_s", 0.0) + self._wall_s(program)
        for run in program.runs:
            self.manifest["runs"][run.name]["status"] = "interrupted"

    def finish(self, program: Running) -> bool:
        """A program's ended process recorded in the manifest with its runs' final scores; success."""
        returncode = program.handle.poll()
        entry = self.manifest["programs"][program.name]
        entry["returncode"] = returncode
        entry["wall_s"] = entry.get("wall_s", 0.0) + self._wall_s(program)
        if program.handle.error:
            entry["status"] = f"failed ({program.handle.error})"
        else:
            entry["status"] = "finished" if returncode == 0 else f"failed (rc {returncode})"
        from boxd_mjx.training import files

        for run in program.runs:
            record = self.manifest["runs"][run.name]
            path = os.path.join(self.args.out, run.name, "summary.json")
            try:
                summary = files.read_json(path, SUMMARY_REMEDY) if os.path.exists(path) else None
            except files.RunFileError as error:
                self.log(f"{run.name}: {error}")
                summary = None
            if summary is None:  # a run refused before it started has none
                record["status"] = entry["status"]
            else:
                record.update(status=summary.get("status"), step=summary.get("step"), final=summary.get("final"))
                if "final_success" in summary:  # a goal task (the PointMazes): its success rates too
                    record["final_success"] = summary["final_success"]
            iqm = (record.get("final") or {}).get("iqm")
            self.log(f"{run.name}: {record['status']}" + (f", final IQM {iqm:.1f}" if iqm is not None else ""))
        self.log(f"{program.name}: {entry['status']}, {entry['wall_s']:.0f} s")
        self.write_manifest()
        return returncode == 0


def run_program(spec_path: str) -> int:
    """A program's process: its runs trained as one packed program (or alone, for one run)."""
    os.environ.setdefault("MUJOCO_GL", "disabled")
    from boxd_mjx.training import pacing

    # As boxd-train: a signal asks for a stop from the start; a second one ends the process at once.
    stop = pacing.StopSignals(waiting_for="set-up, before training starts", exit_at_once=True)
    stop.on_stop_now = pacing.stopped_at_once_before_the_run
    from boxd_mjx.tools import train
    from boxd_mjx.training import files, trainer
    from boxd_mjx.training.config import TrainConfig

    try:
        configs = [TrainConfig.from_dict(data) for data in files.read_json(spec_path, "run the experiment again")["runs"]]
        if configs[0].compile_cache:
            train.enable_compile_cache()
        try:
            if len(configs) == 1:
                trainer.run(configs[0])
            else:
                trainer.run_pack(configs)
        finally:  # the runs have said what they kept: one more signal just ends the process
            stop.on_stop_now = pacing.stopped_at_once
    except train.failures() as error:
        return train.report_failure(error)
    finally:
        stop.restore()
    return 0


def parse(argv: Sequence[str]) -> tuple[argparse.Namespace, list[str]]:
    from boxd_mjx.training.config import TrainConfig

    argv, extra = list(argv), []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1:]
    defaults = TrainConfig()
    parser = argparse.ArgumentParser(prog="boxd-experiment", description=__doc__.split("\n\n")[0],
                                     epilog="Flags after -- are passed to every run, as boxd-train takes them.")
    parser.add_argument("--tasks", nargs="+", required=True, help="tasks, e.g. hopper-hop hopper-stand")
    parser.add_argument("--algos", nargs="+", required=True,
                        help="algorithms, e.g. td3 boxd-td3 (any of boxd-train's --algo: boxd-train --help)")
    parser.add_argument("--seeds", default=defaults.seeds, help=f"seeds of every run (default {defaults.seeds})")
    parser.add_argument("--steps", type=int, default=defaults.steps,
                        help=f"environment steps per seed (default {defaults.steps:,}, as boxd-train's)")
    parser.add_argument("--grid", nargs="+", default=[], metavar="SETTING=V1,V2",
                        help="a run per point of the product of these settings' values, e.g. lr=1e-4,3e-4 "
                             "schedule=step,linear (any boxd-train setting)")
    parser.add_argument("--out", required=True, help="the experiment's directory")
    parser.add_argument("--pack", choices=("on", "off"), default="on",
                        help="on: runs that can share a compiled program train in one (default); off: one "
                             "process a run")
    parser.add_argument("--concurrent", type=int, default=None,
                        help="programs at once (default: 1 with the local launcher; with Ray, as many as the "
                             "cluster's resources allow)")
    parser.add_argument("--launcher", choices=LAUNCHERS, default="local",
                        help="local: each program a process on this machine (default); ray: each program a Ray "
                             "task on a Ray cluster (pip install \"boxd-mjx[ray]\"); --out must then be storage "
                             "every node sees at the same path")
    parser.add_argument("--ray-address", default=None, metavar="ADDRESS",
                        help="the Ray cluster: HOST:PORT of its head node, auto (a running cluster, or fail) or "
                             "local (always a new one on this machine); default: $RAY_ADDRESS, else a cluster "
                             "that `ray start` runs on this machine, else a new local one")
    parser.add_argument("--ray-gpus-per-program", type=float, default=None, metavar="N",
                        help="GPUs each program's Ray task asks for (default 1 where the cluster has GPUs, else "
                             "0; a fraction shares a GPU, each program taking that share of its memory)")
    parser.add_argument("--ray-cpus-per-program", type=float, default=None, metavar="N",
                        help="CPUs each program's Ray task asks for (default 1; more leaves the node's cores to "
                             "fewer programs at once, e.g. for --backend mujoco)")
    parser.add_argument("--poll-s", type=float, default=2.0, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    return args, ["--seeds", args.seeds, "--steps", str(args.steps), *extra]


def _check_launcher(args: argparse.Namespace) -> None:
    """The launcher's flags, and Ray installed where it is asked for (before any run is looked at)."""
    from boxd_mjx.training import config as config_lib

    if args.concurrent is not None and args.concurrent < 1:
        raise config_lib.ConfigError(f"--concurrent {args.concurrent}: must be at least 1")
    ray_flags = {"--ray-address": args.ray_address, "--ray-gpus-per-program": args.ray_gpus_per_program,
                 "--ray-cpus-per-program": args.ray_cpus_per_program}
    if args.launcher == "local":
        given = [flag for flag, value in ray_flags.items() if value is not None]
        if given:
            raise config_lib.ConfigError(f"{', '.join(given)}: only with --launcher ray")
        args.concurrent = args.concurrent or 1
        return
    for flag in ("--ray-gpus-per-program", "--ray-cpus-per-program"):
        value = getattr(args, flag[2:].replace("-", "_"))
        if value is not None and value < 0:
            raise config_lib.ConfigError(f"{flag} {value:g}: must be at least 0")
    from boxd_mjx.tools import ray_launcher

    missing = ray_launcher.missing()
    if missing:
        raise config_lib.ConfigError(missing)
    args.ray_cpus_per_program = 1.0 if args.ray_cpus_per_program is None else args.ray_cpus_per_program


def _connect_ray(args: argparse.Namespace) -> tuple[dict, bool]:
    """The Ray cluster's description and whether this call connected; the per-program GPUs settled
    (1 where the cluster has GPUs, else 0), and a request no node can meet refused."""
    from boxd_mjx.tools import ray_launcher
    from boxd_mjx.training import config as config_lib

    connected = ray_launcher.connect(args.ray_address)
    info = ray_launcher.cluster()
    if args.ray_gpus_per_program is None:
        args.ray_gpus_per_program = 1.0 if info["gpus"] > 0 else 0.0
    for flag, asked, most in (("--ray-gpus-per-program", args.ray_gpus_per_program, info["most_gpus_on_a_node"]),
                              ("--ray-cpus-per-program", args.ray_cpus_per_program, info["most_cpus_on_a_node"])):
        if asked > most:  # Ray would hold such a task back for ever
            if connected:
                import ray

                ray.shutdown()
            raise config_lib.ConfigError(f"{flag} {asked:g}: no node has that many (at most {most:g} on one "
                                         f"node of the {ray_launcher.describe(info)})")
    return info, connected


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def main(argv: Optional[Sequence[str]] = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "disabled")  # nothing renders here; dm_control would look for a display
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--program"] and len(argv) == 2:  # a program's own process (see Experiment.start)
        return run_program(argv[1])
    args, flags = parse(argv)
    from boxd_mjx.training import config as config_lib
    from boxd_mjx.training import files

    ray_cluster, connected = None, False
    try:
        _check_launcher(args)
        runs = experiment_runs(args.tasks, args.algos, flags, args.out, args.grid)
        programs = plan_programs(runs, pack=args.pack == "on")
        files.make_dir(args.out, link_ok=True)
        if args.launcher == "ray" and programs:
            ray_cluster, connected = _connect_ray(args)
    except (config_lib.ConfigError, files.RunFileError, ConnectionError) as error:
        # a bad flag, a damaged run's summary, no Ray cluster to connect to
        print(f"error: {error}", file=sys.stderr)
        return 2
    except OSError as error:  # files.WriteError too
        print(f"error: --out {args.out!r}: cannot create the experiment's directory "
              f"({getattr(error, 'cause', None) or error.strerror or error})", file=sys.stderr)
        return 2
    for run in runs:
        if run.state == "finished":
            print(f"{run.name}: finished already, skipped")
    # SIGINT and SIGTERM both stop the programs (Experiment.run), also where SIGINT came ignored (a
    # script's background job) or SIGTERM is how the stop comes (a batch system's).
    previous = ({signum: signal.signal(signum, _interrupt) for signum in (signal.SIGINT, signal.SIGTERM)}
                if threading.current_thread() is threading.main_thread() else {})
    try:
        experiment = Experiment(args, flags, ray_cluster=ray_cluster)
        failures = experiment.run(programs)
    except (files.WriteError, files.RunFileError) as error:  # --out unusable, a damaged manifest
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)
        if connected:  # after the tasks have ended: a local cluster goes down with them
            import ray

            ray.shutdown()
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
