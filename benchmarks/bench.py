"""Throughput of the real training program: `python -m benchmarks.bench` (from the repository root).

    python -m benchmarks.bench --tasks cheetah-run humanoid-run --algo boxd-td3 \
        --backends mjx mujoco --seeds 10 100 --iters 200
    python -m benchmarks.bench --tasks cheetah-run --backends mujoco --seeds 10 --algo all --iters 50

For each (task, algorithm, backend, seed count) it builds the trainer's own program (`build` and
`make_train` of a `TrainConfig`, warm-up 0 so every iteration acts, steps, stores and updates) and
reports:

- `iter_ms`: one full iteration of all seeds: the median over `--reps` timed chunks of `--iters`
  iterations, after two warm-up chunks; the clock is read after `block_until_ready`;
- `seed_steps_per_s`: seeds x iterations / time;
- `env_ms`: a loop of the step's own `choose_policy`, `act` and `env_step` (auto-reset included);
- `update_ms`: a loop of the step's own `prefetch` (a minibatch of the filled buffer) and `update`;
- `compile_s` of the full chunk, `device_bytes` (XLA's memory analysis of the compiled chunk:
  arguments + outputs + temporaries - donated aliases), `update_flops` (XLA's cost analysis of one
  vmapped update of all seeds) and `update_tflops` (those FLOPs over `update_ms`).

Task by task, all cases' programs are lowered first and compiled at once on a thread pool (`--compile-workers`;
XLA compiles outside the GIL), then the cases are timed one after another, each alone on the
device with its own freshly allocated state. `compile_s` is therefore measured under that
concurrency (an upper bound on compiling the program alone); the JSON's `compile` block gives the
wall time of the whole compilation and the sum of the programs' times. `--precision` takes
several values (a row each). Each algorithm runs with its own defaults (e.g. BRO's batch of 128) unless
`--batch-size` says otherwise; a row records the resolved trainer config (`config`) and the learner's
resolved settings (`learner_settings`, network sizes included).

env_ms and update_ms run the functions of `boxd_mjx.training.step` on the program's own parts, so they time
exactly what the training step runs. Results print as a table and go to
benchmarks/results/<date>_<device>_bench.json (or --out).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import functools
import itertools
import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Sequence, get_args

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp

import envs
from envs.host import HOST_CALLBACKS
from benchmarks.envs_bench import compile_all, default_workers
from boxd_mjx.agents import registry
from boxd_mjx.agents.names import ALL_LEARNERS
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training import build, program as program_lib, step
from boxd_mjx.training.config import ConfigError, NonFinitePolicy, TrainConfig


def device_tag() -> str:
    dev = jax.devices()[0]
    kind = getattr(dev, "device_kind", dev.platform) or dev.platform
    return "".join(c if c.isalnum() else "-" for c in kind).strip("-").lower() or dev.platform


def versions() -> dict[str, str]:
    import importlib

    out = {"python": platform.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "mujoco", "mujoco.mjx", "brax", "numpy"):
        try:
            module = importlib.import_module(name)
            out[name] = str(getattr(module, "__version__", "?"))
        except Exception:  # noqa: BLE001 - a missing optional package is just not listed
            pass
    return out


def write_result(rows: list[dict], name: str, out: str | None, argv) -> dict:
    """Writes `rows` as a results JSON with the device, versions, date and arguments, to `out` or to
    benchmarks/results/<date>_<device>_<name>.json; returns what was written."""
    date = datetime.date.today().isoformat()
    result = {"date": date, "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
              "cpu_count": os.cpu_count(), "versions": versions(),
              "argv": list(sys.argv[1:] if argv is None else argv), "rows": rows}
    out = out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", f"{date}_{device_tag()}_{name}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    with open(out, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {out}")
    return result


def peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


def _load_average() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:  # not every platform reports it
        return None


def _flops(compiled) -> float | None:
    try:
        cost = compiled.cost_analysis()
    except Exception:  # noqa: BLE001
        return None
    if isinstance(cost, (list, tuple)):
        cost = cost[0] if cost else None
    if not cost or "flops" not in cost:
        return None
    return float(cost["flops"])


def _timed(fn, state, n: int, reps: int) -> tuple[list[float], Any]:
    """Per-iteration seconds of `reps` calls of fn(state, n) after two warm-up calls.

    Two, because the first call's output can carry another sharding than its input (e.g. the
    trainer's sharded state into a plain jit), and jit compiles again for that; the second warm-up
    call pays it, so no timed call ever includes a compilation."""
    for _ in range(2):
        state = jax.block_until_ready(fn(state, n))
    times = []
    for _ in range(reps):
        tick = time.perf_counter()
        state = jax.block_until_ready(fn(state, n))
        times.append((time.perf_counter() - tick) / int(n))
    return times, state


def _on_one_device(tree):
    """`tree` committed to the first device with a plain sharding: the component programs below
    are plain jits, so their inputs and outputs then always carry the same sharding."""
    return jax.device_put(tree, jax.devices()[0])


def _abstract(tree):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


@dataclasses.dataclass
class Case:
    """One row's programs, lowered (nothing compiled or allocated yet), and what runs them."""

    row: dict
    program: Any  # the trainer's TrainProgram
    lowered: dict  # name -> jax.stages.Lowered: what to compile
    components: bool
    update_flops: float | None = None  # from the lowered one-update program, where the backend can tell


def bench_config(task: str, algo: str, backend: str, num_seeds: int, solver: str, precision: str,
                 buffer_size: int, episode_length: int, overlap: bool = False, fuse: str = "off",
                 batch_size: int | None = None, hidden_sizes: tuple[int, ...] | None = None,
                 nonfinite: str = "freeze") -> TrainConfig:
    """The trainer config a row times: warm-up 0, so every iteration acts, steps, stores and updates.
    `batch_size` / `hidden_sizes` None: the algorithm's own, as in the trainer."""
    return TrainConfig(
        task=task, algo=algo, seeds=f"0-{num_seeds - 1}", steps=10**7, warmup=0,
        buffer_size=buffer_size, solver=solver, backend=backend, matmul_precision=precision,
        episode_length=episode_length, progress=False, overlap=overlap, boxd_fuse=fuse, batch_size=batch_size,
        hidden_sizes=hidden_sizes, nonfinite=nonfinite,
    )


@contextlib.contextmanager
def _environment(**values: str):
    """Environment variables set for the block, then as they were."""
    saved = {name: os.environ.get(name) for name in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def prepare_case(task: str, algo: str, backend: str, num_seeds: int, iters: int, reps: int,
                 solver: str, precision: str, buffer_size: int, episode_length: int,
                 compiler_options: dict | None = None, overlap: bool = False, components: bool = True,
                 fuse: str = "off", platform_options: bool = True, batch_size: int | None = None,
                 hidden_sizes: tuple[int, ...] | None = None, nonfinite: str = "freeze",
                 delay: str = "auto", host_callback: str = "auto") -> Case:
    """Build one row's programs and lower them from abstract shapes. `overlap`: the trainer's
    `overlap` setting. `delay`: a delayed learner step as a branch or a select (`build.Parts.
    branch_delays`; auto: as the trainer has it on this platform). `host_callback`: how the host
    physics' step is called (`envs.host.host_callback`). `components=False` lowers only the full
    iteration (env_ms / update_ms / FLOPs do not depend on `overlap`, so its second row skips them).
    `batch_size` None: the algorithm's own default, as in the trainer."""
    config = bench_config(task, algo, backend, num_seeds, solver, precision, buffer_size, episode_length,
                          overlap, fuse, batch_size, hidden_sizes, nonfinite)
    with _environment(BOXD_HOST_CALLBACK=host_callback):  # read as build makes the envs
        parts = build.build(config)
    if delay != "auto":
        parts = dataclasses.replace(parts, branch_delays=delay == "branch")
    program = program_lib.make_train(parts, compiler_options=compiler_options, platform_options=platform_options)
    config = program.config  # "auto" resolved: a row is timed, and recorded, as what it became here
    backend, fuse = config.backend, config.boxd_fuse == "on"
    row: dict[str, Any] = {"task": task, "algo": algo, "backend": backend, "seeds": num_seeds,
                           "iters": iters, "reps": reps, "solver": solver, "matmul_precision": precision,
                           "buffer_size": buffer_size, "episode_length": episode_length, "overlap": overlap,
                           "fuse": fuse, "platform_options": platform_options,
                           "compiler_options": program.compiler_options, "batch_size": config.batch_size,
                           "hidden_sizes": config.hidden_sizes, "nonfinite": config.nonfinite,
                           "delay": "branch" if parts.branch_delays else "select",
                           "host_callback": host_callback if backend == "mujoco" else None,
                           "config": _jsonable(config.to_dict()), "learner_settings": resolved_settings(config)}
    abstract = program.abstract_state()
    n = jax.ShapeDtypeStruct((), jnp.int32)
    # The full iteration: the trainer's own chunk, with its shardings and donation.
    lowered = {"chunk": program.run_chunk.lower(abstract, n), "init": program.init.lower(*program.init_args())}
    flops = None
    if components:
        lowered.update(_component_programs(program, _abstract(abstract.seeds), num_seeds))
        # The one-update program is only there for its FLOPs: compiled only where the backend cannot
        # analyse the lowered module (as on the H100).
        flops = _flops(lowered["one_update"])
        if flops is not None:
            del lowered["one_update"]
    return Case(row, program, lowered, components, flops)


def resolved_settings(config: TrainConfig) -> dict:
    """The learner's settings as the registry resolves them for `config`: its defaults under the
    config's values (what `registry.make_learner` builds from), network sizes included."""
    return _jsonable(registry.resolved_settings(config.algo, **build.learner_settings(config)))


def _jsonable(tree):
    if isinstance(tree, dict):
        return {str(k): _jsonable(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_jsonable(v) for v in tree]
    if hasattr(tree, "tolist"):  # numpy scalars and arrays (a swept setting)
        return tree.tolist()
    return tree


def _component_programs(program, seeds_state, num_seeds: int) -> dict:
    """env / update / one-update (for FLOPs) programs of the step's own functions on the program's
    parts, lowered for a plain one-device state. Arrays go in as arguments, never closed over: a
    closed-over buffer or parameter set would be baked into the executable as a constant."""
    parts, config = program.parts, program.config
    key = jax.ShapeDtypeStruct((num_seeds, 2), jnp.uint32)
    n = jax.ShapeDtypeStruct((), jnp.int32)
    learning = jnp.asarray(True)

    def env_chunk(carry, seeds, k):  # choose, act and step the env: no store, no update
        def body(_, c):
            env_state, key = c
            keys, now = step.step_keys(key), seeds.replace(env=env_state)
            explore = step.choose_policy(parts.schedule, now, keys.choose, jnp.int32(0), jnp.int32(1))
            action = step.act(parts.learner, now, keys.act, explore, learning)
            return step.env_step(parts.env, env_state, action)[0], keys.next
        with program_lib.numerics(config.matmul_precision):
            return jax.lax.fori_loop(0, k, body, carry)

    def one_update(learner_state, replay, key):  # a minibatch of the filled buffer, and the update
        keys = step.step_keys(key)
        batch = step.prefetch(replay, keys, config.batch_size, overlap=True).rows
        return step.update(parts.learner, learner_state, batch, keys.update, learning)[0], keys.next

    def update_chunk(carry, replay, k):
        with program_lib.numerics(config.matmul_precision):
            return jax.lax.fori_loop(0, k, lambda _, c: one_update(c[0], replay, c[1]), carry)

    def single_update(learner_state, replay, key):
        with program_lib.numerics(config.matmul_precision):
            return one_update(learner_state, replay, key)[0]

    jit = functools.partial(jax.jit, compiler_options=program.compiler_options)
    return {
        "env": jit(env_chunk).lower((seeds_state.env, key), seeds_state, n),
        "update": jit(update_chunk).lower((seeds_state.learner, key), seeds_state.buffer, n),
        # For FLOPs only (dot FLOPs do not change under XLA's optimisations).
        "one_update": jit(single_update).lower(seeds_state.learner, seeds_state.buffer, key),
    }


def in_turn(calls: dict, rounds: int, warmup: int) -> dict:
    """{name: seconds of each timed round}: every call (no arguments; it returns when its work is done)
    run once a round, A B A B ..., the first `warmup` rounds untimed, so that a shared machine's drift
    falls on every call alike."""
    times: dict = {name: [] for name in calls}
    for round_ in range(warmup + rounds):
        for name, call in calls.items():
            tick = time.perf_counter()
            call()
            if round_ >= warmup:
                times[name].append(time.perf_counter() - tick)
    return times


def time_in_turn(cases: dict, iters: int, reps: int) -> dict:
    """{i: per-iteration seconds of `reps` chunks}: the cases' full iterations (i -> (case, compiled))
    timed chunk by chunk in turn (`in_turn`) after two warm-up chunks each. Every case's state is alive
    at once."""
    n = jnp.asarray(iters, jnp.int32)
    states = {i: compiled["init"](*case.program.init_args()) for i, (case, compiled) in cases.items()}

    def advance(i: int, chunk):
        def call():
            states[i] = jax.block_until_ready(chunk(states[i], n)[0])
        return call

    seconds = in_turn({i: advance(i, compiled["chunk"]) for i, (_, compiled) in cases.items()}, reps, warmup=2)
    return {i: [t / iters for t in ts] for i, ts in seconds.items()}


def run_case(case: Case, compiled: dict, compile_s: dict, iter_times: list | None = None) -> dict:
    """Time a prepared case with its compiled programs; the state is allocated here and freed
    when the row is done, so cases never share device memory. `iter_times`: the full iteration's
    times already taken (`time_in_turn`), so only the components are timed here."""
    row, program, iters, reps = dict(case.row), case.program, case.row["iters"], case.row["reps"]
    for name, c in compiled.items():
        if isinstance(c, Exception) and name != "one_update":  # without it, the row has no FLOPs
            raise RuntimeError(f"compiling {name}: {type(c).__name__}: {c}") from c
    n = jnp.asarray(iters, jnp.int32)
    chunk = compiled["chunk"]
    row["compile_s"] = compile_s["chunk"]
    row["device_bytes"] = buffer_lib.program_bytes(chunk)  # exact, and per program, unlike the process peak
    state = compiled["init"](*program.init_args())
    if iter_times is None:
        times, state = _timed(lambda s, k: chunk(s, k)[0], state, n, reps)
    else:
        times = iter_times
    row["iter_ms"] = 1e3 * statistics.median(times)
    row["iter_ms_all"] = [1e3 * t for t in times]
    row["seed_steps_per_s"] = row["seeds"] / statistics.median(times)
    if not case.components:
        return row

    seeds_state = _on_one_device(state.seeds)
    del state
    env_run, update_run = compiled["env"], compiled["update"]
    env_times, _ = _timed(lambda c, k: env_run(c, seeds_state, k), (seeds_state.env, _keys(1, row["seeds"])), n, reps)
    row["env_ms"] = 1e3 * statistics.median(env_times)
    replay = seeds_state.buffer
    upd_times, _ = _timed(lambda c, k: update_run(c, replay, k), (seeds_state.learner, _keys(2, row["seeds"])), n,
                          reps)
    row["update_ms"] = 1e3 * statistics.median(upd_times)
    flops = case.update_flops
    if flops is None and not isinstance(compiled.get("one_update", Exception()), Exception):
        flops = _flops(compiled["one_update"])
    row["update_flops"] = flops
    row["update_tflops"] = (flops / (row["update_ms"] * 1e-3) / 1e12) if flops else None
    return row


def _keys(seed: int, num_seeds: int) -> jax.Array:
    return _on_one_device(jax.random.split(jax.random.PRNGKey(seed), num_seeds))


def format_table(rows: Sequence[dict]) -> str:
    head = (f"{'task':<14} {'algo':<9} {'batch':>5} {'backend':<7} {'prec':<7} {'ovl':>3} {'fuse':>4} {'plat':>4} {'chk':>3} {'dly':>3} {'cb':>3} {'seeds':>5} {'iter ms':>8} {'seed-st/s':>10} "
            f"{'env ms':>7} "
            f"{'upd ms':>7} {'compile s':>9} {'GFLOP/upd':>9} {'TFLOP/s':>7} {'prog MB':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['task']:<14} {r.get('algo', '?'):<9} {'':>5} {r['backend']:<7} {r['seeds']:>5}  "
                         f"ERROR {r['error'][:60]}")
            continue
        gf = f"{r['update_flops'] / 1e9:.2f}" if r.get("update_flops") else "-"
        tf = f"{r['update_tflops']:.3f}" if r.get("update_tflops") else "-"
        pk = f"{r['device_bytes'] / 2**20:.0f}" if r.get("device_bytes") else "-"
        ms = lambda key: f"{r[key]:.3f}" if r.get(key) is not None else "-"
        lines.append(
            f"{r['task']:<14} {r.get('algo', '?'):<9} {r.get('batch_size') or '-':>5} {r['backend']:<7} "
            f"{r.get('matmul_precision', '?'):<7} "
            f"{'on' if r.get('overlap') else 'off':>3} "
            f"{on_off(r.get('fuse')):>4} {'off' if r.get('platform_options') is False else 'on':>4} "
            f"{'off' if r.get('nonfinite') == 'off' else 'on':>3} "
            f"{(r.get('delay') or 'sel')[:3]:>3} "
            f"{(r.get('host_callback') or '-')[:3]:>3} "
            f"{r['seeds']:>5} "
            f"{r['iter_ms']:>8.3f} {r['seed_steps_per_s']:>10.0f} "
            f"{ms('env_ms'):>7} {ms('update_ms'):>7} {r['compile_s']:>9.1f} {gf:>9} {tf:>7} {pk:>8}")
    return "\n".join(lines)


def algo_names(names: Sequence[str]) -> list[str]:
    """--algo's names in order, "all" expanded to every algorithm, each once."""
    return list(dict.fromkeys(a for name in names for a in (ALL_LEARNERS if name == "all" else [name])))


def fuse_values(algo: str, fuses: Sequence[str]) -> list[str]:
    """The --fuse values that make distinct rows for `algo`: one ("auto", i.e. off) for an algorithm
    without a fused form."""
    return list(dict.fromkeys(fuses)) if "boxd_fuse" in registry.default_settings(algo) else ["auto"]


def on_off(flag) -> str:
    """A row's bool flag as on/off; an error row keeps what was asked ("auto")."""
    return flag if isinstance(flag, str) else ("on" if flag else "off")


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["cheetah-run"], choices=envs.available_tasks(), metavar="TASK",
                   help="tasks to time: any of envs.available_tasks(), the dog tasks (envs.HARD_TASKS) included")
    p.add_argument("--algo", "--algos", dest="algo", nargs="+", choices=(*ALL_LEARNERS, "all"), default=["boxd-td3"],
                   metavar="ALGO", help="algorithm(s), a row each, in this order: " + ", ".join(ALL_LEARNERS)
                   + "; all: every one")
    p.add_argument("--backends", nargs="+", default=["mjx", "mujoco"])
    p.add_argument("--seeds", nargs="+", type=int, default=[10])
    p.add_argument("--iters", type=int, default=200, help="iterations per timed chunk")
    p.add_argument("--reps", type=int, default=3, help="timed chunks (median) after two warm-up chunks")
    p.add_argument("--solver", default="fast")
    p.add_argument("--precision", nargs="+", default=["highest"],
                   help="matmul precision(s), one row each (default: the trainer's default, highest)")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--batch-size", type=int, default=None,
                   help="minibatch size for every algorithm (default: each algorithm's own, as the trainer's)")
    p.add_argument("--hidden-sizes", nargs="+", type=int, default=None,
                   help="hidden layer widths of every network (default: each algorithm's own)")
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--overlap", choices=("off", "on", "both"), default="off",
                   help="the trainer's --overlap; 'both' adds an overlapped row (full iteration only) after each case")
    p.add_argument("--fuse", nargs="+", choices=("auto", "off", "on"), default=["auto"],
                   help="BOXD's fused update (--boxd-fuse), one row each (default: auto, as the trainer)")
    p.add_argument("--platform-options", nargs="+", choices=("on", "off"), default=["on"],
                   help="the trainer's own compiler options for the platform, one row each")
    p.add_argument("--nonfinite", nargs="+", choices=get_args(NonFinitePolicy), default=["freeze"],
                   help="the trainer's --nonfinite, one row each (off: no per-step check of the new learner state)")
    p.add_argument("--delay", nargs="+", choices=("auto", "branch", "select"), default=["auto"],
                   help="a delayed learner step (TD3's actor) as a real branch or a select, one row each "
                        "(auto: as the trainer, a branch on the CPU and a select on a GPU)")
    p.add_argument("--host-callback", nargs="+", choices=HOST_CALLBACKS, default=["auto"],
                   help="how the host physics' step is called, one row each ($BOXD_HOST_CALLBACK): writing "
                        "into XLA's buffer (in place on the CPU, CUDA copies on a GPU), jax.pure_callback, or "
                        "auto (the trainer's default: as buffer, but pure with several GPUs)")
    p.add_argument("--in-turn", action="store_true",
                   help="time each task's full iterations chunk by chunk in turn across its rows (A B A B), "
                        "so that a shared machine's drift falls on every row alike")
    p.add_argument("--opt-level", type=int, default=None,
                   help="XLA backend optimisation level (0 compiles faster; timings then understate optimised code)")
    p.add_argument("--compile-workers", type=int, default=None,
                   help="programs compiled at once (default: half the CPUs)")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/<date>_<device>_bench.json)")
    args = p.parse_args(argv)
    args.algo = algo_names(args.algo)

    date = datetime.date.today().isoformat()
    out = args.out or os.path.join("benchmarks", "results", f"{date}_{device_tag()}_bench.json")
    rows: list[dict] = []
    compile_info: dict = {}
    load_at_start = _load_average()
    compiler_options = None if args.opt_level is None else {"xla_backend_optimization_level": args.opt_level}

    def write() -> dict:
        result = {
            "date": date,
            "device": str(jax.devices()[0]),
            "device_kind": getattr(jax.devices()[0], "device_kind", None),
            "platform": jax.devices()[0].platform,
            "cpu_count": os.cpu_count(),
            "host_threads": int(os.environ.get("BOXD_HOST_THREADS", 0)) or None,
            "versions": versions(),
            "matmul_precision": args.precision,
            "compile": compile_info,
            "process_peak_bytes": peak_bytes(),
            "xla_backend_optimization_level": args.opt_level,
            "in_turn": args.in_turn,  # the rows' full iterations timed chunk by chunk in turn
            "argv": list(sys.argv[1:] if argv is None else argv),
            # The host's 1/5/15-minute load averages when the run began and at this write: a busy
            # shared host makes the timings rough.
            "load_average": {"start": load_at_start, "end": _load_average()},
            "rows": rows,
        }
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:  # rewritten after every case: a killed run keeps what it measured
            json.dump(result, f, indent=2)
        return result

    # Task by task, every case's programs are lowered first, then all compile at once on a thread
    # pool (compilation is most of a GPU run's time), then the cases are timed one at a time. A run
    # cut short by a time limit keeps the finished tasks' rows.
    # Bad input is said before anything is built or compiled: each case's config resolved as the trainer would.
    for task, algo, backend, s, precision in itertools.product(args.tasks, args.algo, args.backends, args.seeds,
                                                               args.precision):
        for fuse in fuse_values(algo, args.fuse):
            try:
                build.settle(bench_config(task, algo, backend, s, args.solver, precision, args.buffer_size,
                                           args.episode_length, fuse=fuse, batch_size=args.batch_size))
            except ConfigError as e:
                p.error(f"{task} {algo}: {e}")
    variants = {"off": [(False, True)], "on": [(True, True)], "both": [(False, True), (True, False)]}
    for task in args.tasks:
        cases: list[Case | dict] = []
        for algo, backend, s, precision in itertools.product(args.algo, args.backends, args.seeds, args.precision):
            for (overlap, components), fuse, platform_options, nonfinite, delay, host_callback in itertools.product(
                    variants["off" if args.overlap == "both" and backend != "mujoco" else args.overlap],
                    fuse_values(algo, args.fuse), [o == "on" for o in args.platform_options], args.nonfinite,
                    args.delay, args.host_callback if backend == "mujoco" else ["auto"]):
                try:
                    cases.append(prepare_case(task, algo, backend, s, args.iters, args.reps, args.solver,
                                              precision, args.buffer_size, args.episode_length,
                                              compiler_options, overlap=overlap, components=components,
                                              fuse=fuse, platform_options=platform_options,
                                              batch_size=args.batch_size,
                                              hidden_sizes=args.hidden_sizes and tuple(args.hidden_sizes),
                                              nonfinite=nonfinite, delay=delay, host_callback=host_callback))
                except Exception as e:  # noqa: BLE001 - report and go on with the other cases
                    cases.append({"task": task, "algo": algo, "backend": backend, "seeds": s, "overlap": overlap,
                                  "fuse": {"on": True, "off": False}.get(fuse, fuse),
                                  "matmul_precision": precision, "error": f"{type(e).__name__}: {e}"})
        lowered = {(i, name): low for i, case in enumerate(cases) if isinstance(case, Case)
                   for name, low in case.lowered.items()}
        compiled, seconds, wall = compile_all(lowered, args.compile_workers)
        compile_info[task] = dict(programs=len(lowered), wall_s=round(wall, 1), sum_s=round(sum(seconds.values()), 1),
                                  workers=args.compile_workers or default_workers())
        print(f"{task}: compiled {len(lowered)} programs in {wall:.1f} s (their compile times sum to "
              f"{sum(seconds.values()):.1f} s)", flush=True)

        programs: dict = {}
        for (j, name), c in compiled.items():
            programs.setdefault(j, {})[name] = c
        in_turn = {}
        if args.in_turn:
            ready = {i: (case, programs[i]) for i, case in enumerate(cases) if isinstance(case, Case)
                     and not any(isinstance(c, Exception) for name, c in programs[i].items() if name != "one_update")}
            in_turn = time_in_turn(ready, args.iters, args.reps)
        for i, case in enumerate(cases):
            if isinstance(case, Case):
                mine = programs[i]
                try:
                    row = run_case(case, mine, {name: t for (j, name), t in seconds.items() if j == i},
                                   in_turn.get(i))
                except Exception as e:  # noqa: BLE001 - report and go on with the other cases
                    row = {key: case.row[key] for key in ("task", "algo", "backend", "seeds", "overlap", "fuse",
                                                          "matmul_precision")}
                    row["error"] = f"{type(e).__name__}: {e}"[:500]
                cases[i] = case = row
            rows.append(case)
            write()
            print(format_table([case]).splitlines()[-1], flush=True)
        del compiled, programs, cases

    result = write()
    print()
    print(format_table(rows))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
