"""Control steps per second of the ports, per task, batch size and solver setting, beside dm_control.

    python -m benchmarks.envs_bench                                   # every task, batches 1 10 100 1000
    python -m benchmarks.envs_bench --tasks cheetah-run --batches 1 10 --steps 50
    python -m benchmarks.envs_bench --tasks dog-run --backends mujoco mjx --solvers fast --batches 10 --steps 5

For each (task, physics, batch) one jitted program runs `--steps` control steps of the vmapped raw
env (no time limit, random actions drawn on device) in a `lax.scan`; its wall time after a warm-up
call gives steps/s (batch x steps / seconds) and the time of one sequential iteration, which is
what bounds a 3M-step training run at small batch. Physics: MJX with each `--solvers` setting and,
with `--backends mjx mujoco`, MuJoCo C on host threads (the `backend="mujoco"` env, called from the
same jitted scan), which gives the crossover batch size between the two. Task by task, all
programs are compiled at once on a thread pool, then timed one at a time. dm_control runs the same task in this process,
pinned to one CPU core. dog (`envs.HARD_TASKS`) is the largest model: its MJX step takes minutes to
compile and seconds to run on a CPU, so time it with few steps there. The table is printed and written as JSON to benchmarks/results/ with the
device, library versions and date.
"""

from __future__ import annotations

import argparse
import datetime
import importlib.metadata
import json
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Hashable, Mapping, Sequence

os.environ.setdefault("MUJOCO_GL", "disabled")  # dm_control rendering is never needed here

import jax
import jax.numpy as jnp
import numpy as np

from envs import parity, registry

DEFAULT_BATCHES = (1, 10, 100, 1000)
DEFAULT_STEPS = 100  # control steps per timed MJX call
DEFAULT_DM_STEPS = 1000  # control steps timed for dm_control (one episode)
RESULTS_DIR = os.path.join("benchmarks", "results")
_PACKAGES = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "dm-control", "numpy")


def default_workers() -> int:
    """Programs compiled at once by default: half the CPUs (XLA's GPU compiler threads too)."""
    return max(1, (os.cpu_count() or 2) // 2)


def compile_all(lowered: Mapping[Hashable, Any], workers: int | None = None) -> tuple[dict, dict, float]:
    """Compile every `jax.stages.Lowered` in `lowered` at once, on a thread pool.

    XLA compiles outside Python's GIL, so on a many-core host (the GPU machine has 16) a benchmark's
    dozens of programs take about as long as the slowest few rather than their sum. Returns
    (compiled or the exception raised, per key; seconds per program, measured under this
    concurrency, so each is an upper bound on compiling it alone; wall seconds of the whole).
    `workers` defaults to half the CPU count (at least 1); 1 compiles one after another."""
    workers = workers or default_workers()

    def one(key):
        tick = time.perf_counter()
        try:
            result = lowered[key].compile()
        except Exception as e:  # noqa: BLE001 - handed back: the caller reports it for that case
            result = e
        return key, result, time.perf_counter() - tick

    start = time.perf_counter()
    with ThreadPoolExecutor(max(1, min(workers, len(lowered) or 1))) as pool:
        done = list(pool.map(one, list(lowered)))
    return {k: c for k, c, _ in done}, {k: t for k, _, t in done}, time.perf_counter() - start


def lower_reset(env):
    """`env.reset`, lowered (one program per env; every batch size broadcasts its output)."""
    return jax.jit(env.reset).lower(jax.ShapeDtypeStruct((2,), jnp.uint32))


def lower_run(env, batch: int, steps: int):
    """`steps` control steps of `batch` vmapped raw envs (no time limit, random actions drawn on
    device) in a `lax.scan`, lowered from abstract shapes (nothing runs)."""
    step = jax.vmap(env.step)

    def run(state, key):
        def body(state, key):
            action = jax.random.uniform(key, (batch, env.action_size), minval=-1.0, maxval=1.0)
            state = step(state, action)
            return state, state.reward

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    one = jax.eval_shape(env.reset, jax.ShapeDtypeStruct((2,), jnp.uint32))
    state = jax.tree.map(lambda x: jax.ShapeDtypeStruct((batch,) + x.shape, x.dtype), one)
    return jax.jit(run).lower(state, jax.ShapeDtypeStruct((2,), jnp.uint32))


def time_run(run, reset, batch: int, steps: int, repeats: int = 2) -> dict:
    """Best of `repeats` timed `run` calls after a warm-up call. Every env starts from the same
    reset state; the random actions make them diverge at once."""
    one = reset(jax.random.PRNGKey(0))
    state = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch,) + jnp.shape(x)), one)
    state, _ = jax.block_until_ready(run(state, jax.random.PRNGKey(2)))  # warm-up
    best = float("inf")
    for i in range(repeats):
        start = time.perf_counter()
        state, rewards = jax.block_until_ready(run(state, jax.random.PRNGKey(3 + i)))
        best = min(best, time.perf_counter() - start)
    if not np.all(np.isfinite(np.asarray(rewards))):
        raise FloatingPointError(f"non-finite reward at batch {batch}")
    return dict(batch=batch, steps=steps, seconds=best, steps_per_s=batch * steps / best,
                ms_per_iteration=1000 * best / steps)


def time_dm_control(name: str, steps: int) -> dict:
    """dm_control steps/s on one CPU core (the process is pinned while it runs)."""
    env = parity.load_dm_control(name, seed=0)
    spec = env.action_spec()
    rng = np.random.RandomState(0)
    actions = rng.uniform(spec.minimum, spec.maximum, (steps,) + spec.shape)
    previous = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    if previous:
        os.sched_setaffinity(0, {min(previous)})
    try:
        env.reset()
        start = time.perf_counter()
        for action in actions:
            if env.step(action).last():
                env.reset()
        seconds = time.perf_counter() - start
    finally:
        if previous:
            os.sched_setaffinity(0, previous)
    return dict(steps=steps, seconds=seconds, steps_per_s=steps / seconds)


def device_description() -> dict:
    device = jax.devices()[0]
    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return dict(
        platform=device.platform,
        device_kind=device.device_kind,
        device_count=jax.device_count(),
        cpu=cpu,
        cpu_count=os.cpu_count(),
        # A shared machine's other work slows every column alike; record how busy it was.
        load_average_1m=os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
    )


def versions() -> dict:
    found = {}
    for package in _PACKAGES:
        try:
            found[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            found[package] = None
    found["python"] = platform.python_version()
    return found


def format_table(results: list[dict], dm_results: dict, batches: Sequence[int]) -> str:
    header = "| task | physics | dm_control 1 core | " + " | ".join(f"batch {b}" for b in batches)
    lines = [header + " |", "|" + "---|" * (3 + len(batches))]
    keyed = {(r["task"], r["solver"], r["batch"]): r for r in results}
    for task, solver in dict.fromkeys((r["task"], r["solver"]) for r in results):
        dm = dm_results.get(task)
        cells = [f"{dm['steps_per_s']:,.0f}" if dm else "-"]
        for b in batches:
            r = keyed.get((task, solver, b))
            cells.append("-" if r is None else "error" if "error" in r
                         else f"{r['steps_per_s']:,.0f} ({r['ms_per_iteration']:.2f} ms)")
        lines.append(f"| {task} | {solver} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n\nsteps/s (ms per sequential iteration of the whole batch)"


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", nargs="+", default=list(registry.dm_control_tasks()),
                        choices=registry.dm_control_tasks(), metavar="TASK",
                        help="tasks to time (default: every dm_control task, the dog tasks included)")
    parser.add_argument(
        "--solvers", nargs="+", default=["fast", "faithful"], help='names or "ITER/LS_ITER"'
    )
    parser.add_argument("--batches", nargs="+", type=int, default=list(DEFAULT_BATCHES))
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="control steps per timing")
    parser.add_argument("--dm-steps", type=int, default=DEFAULT_DM_STEPS)
    parser.add_argument("--backends", nargs="+", choices=("mjx", "mujoco"), default=["mjx"],
                        help="mjx: each --solvers setting; mujoco: MuJoCo C on host threads, dm_control's solver")
    parser.add_argument("--compile-workers", type=int, default=None,
                        help="programs compiled at once (default: half the CPUs)")
    parser.add_argument("--no-dm-control", action="store_true", help="skip the dm_control column")
    parser.add_argument("--out", default=RESULTS_DIR, help="directory for the JSON file")
    parser.add_argument("--tag", default="", help="suffix for the JSON file name")
    args = parser.parse_args(argv)

    results, dm_results, compile_info = [], {}, {}
    now = datetime.datetime.now(datetime.timezone.utc)
    device = device_description()
    tag = f"_{args.tag}" if args.tag else ""
    path = os.path.join(
        args.out, f"envs_bench_{device['platform']}_{now.strftime('%Y%m%dT%H%M%S')}{tag}.json"
    )
    os.makedirs(args.out, exist_ok=True)

    def write() -> dict:
        # Rewritten after every row, so a run cut short by a time limit keeps what it measured.
        report = dict(
            meta=dict(
                date=now.isoformat(timespec="seconds"),
                device=device,
                versions=versions(),
                argv=list(argv) if argv is not None else sys.argv[1:],
                steps=args.steps,
                dm_steps=args.dm_steps,
                compile=compile_info,
                host_threads=int(os.environ.get("BOXD_HOST_THREADS", 0)) or None,  # None: envs.host's default
            ),
            mjx=results,
            dm_control=dm_results,
        )
        with open(path + ".tmp", "w") as f:
            json.dump(report, f, indent=2)
        os.replace(path + ".tmp", path)
        return report

    # Task by task, every program is lowered first, then all compile at once (compile_all), then
    # each is timed alone, one after another: compilation is most of a GPU run's time, and a run cut
    # short by a time limit keeps the tasks it finished.
    physics = [("mujoco", None) if backend == "mujoco" else ("mjx", solver)
               for backend in args.backends for solver in (args.solvers if backend == "mjx" else [None])]
    for task in args.tasks:
        lowered, cases = {}, []
        for backend, solver in physics:
            config = {"backend": backend}
            if solver is not None:
                config["solver"] = parity.parse_solver(solver)
            env = registry.make(task, **config)
            label = solver or "host MuJoCo C"
            lowered[(task, backend, label, "reset")] = lower_reset(env)
            for batch in args.batches:
                case = (task, backend, label, batch)
                lowered[case] = lower_run(env, batch, args.steps)
                cases.append(case)
        compiled, seconds, wall = compile_all(lowered, args.compile_workers)
        compile_info[task] = dict(programs=len(lowered), wall_s=round(wall, 1),
                                  sum_s=round(sum(seconds.values()), 1),
                                  workers=args.compile_workers or default_workers())
        print(f"{task}: compiled {len(lowered)} programs in {wall:.1f} s", flush=True)

        if not args.no_dm_control:
            dm_results[task] = time_dm_control(task, args.dm_steps)
            print(f"{task} dm_control: {dm_results[task]['steps_per_s']:,.0f} steps/s", flush=True)
            write()
        for case in cases:
            _, backend, label, batch = case
            row = dict(task=task, backend=backend, solver=label, batch=batch, compile_s=round(seconds[case], 2))
            run, reset = compiled[case], compiled[(task, backend, label, "reset")]
            try:
                for program in (run, reset):
                    if isinstance(program, Exception):
                        raise program
                row.update(time_run(run, reset, batch, args.steps))
                print(f"{task} {label} batch {batch}: {row['steps_per_s']:,.0f} steps/s, "
                      f"{row['ms_per_iteration']:.2f} ms/iteration (compile {row['compile_s']} s)", flush=True)
            except Exception as e:  # noqa: BLE001 - report it and go on with the other cases
                row["error"] = f"{type(e).__name__}: {e}"[:300]
                print(f"{task} {label} batch {batch}: ERROR {row['error']}", flush=True)
            results.append(row)
            write()

    report = write()
    print(format_table(results, dm_results, args.batches))
    print(f"wrote {path}")
    return report


if __name__ == "__main__":
    main()
