"""Throughput of the real training program: `python -m boxd_mjx.bench`.

    python -m boxd_mjx.bench --tasks cheetah-run humanoid-run --algo boxd-td3 \
        --backends mjx mujoco --seeds 10 100 --iters 200

For each (task, backend, seed count) it builds the trainer's own program (`make_train` with a
`TrainConfig`, warm-up 0 so every iteration acts, steps, stores and updates) and reports:

- `iter_ms`: one full iteration of all seeds: the median over `--reps` timed chunks of `--iters`
  iterations, after two warm-up chunks; the clock is read after `block_until_ready`;
- `seed_steps_per_s`: seeds x iterations / time;
- `env_ms`: a scan of act + batched env step (auto-reset included), no store, no update;
- `update_ms`: a scan of sample + update of every seed on the (filled) buffer, no env;
- `compile_s` of the full chunk, `peak_bytes` (device.memory_stats()['peak_bytes_in_use'] where
  the device reports it), `update_flops` (XLA's cost analysis of one vmapped update of all seeds)
  and `update_tflops` (those FLOPs over `update_ms`).

env_ms and update_ms are built from the same env and learner the program uses (program.env,
program.learner), with the same vmaps as `boxd_mjx.trainer.train_step`.
Results print as a table and go to benchmarks/results/<date>_<device>_bench.json (or --out).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import sys
import time
from typing import Any, Sequence

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp
import numpy as np

from boxd_mjx import buffer as buffer_lib
from boxd_mjx.config import TrainConfig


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


def peak_bytes() -> int | None:
    try:
        stats = jax.devices()[0].memory_stats()
    except Exception:  # noqa: BLE001
        return None
    return int(stats["peak_bytes_in_use"]) if stats and "peak_bytes_in_use" in stats else None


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


def bench_case(task: str, algo: str, backend: str, num_seeds: int, iters: int, reps: int,
               solver: str, precision: str, buffer_size: int, episode_length: int,
               compiler_options: dict | None = None, overlap: bool = False, components: bool = True) -> dict:
    """One row. `overlap`: the trainer's `overlap` setting. `components=False` times only the full
    iteration (env_ms / update_ms / FLOPs do not depend on `overlap`, so its second row skips them)."""
    from boxd_mjx import trainer

    config = TrainConfig(
        task=task, algo=algo, seeds=f"0-{num_seeds - 1}", steps=10**7, warmup=0,
        buffer_size=buffer_size, solver=solver, backend=backend, matmul_precision=precision,
        episode_length=episode_length, progress=False, overlap=overlap,
    )
    program = trainer.make_train(config, compiler_options=compiler_options)
    n = jnp.asarray(iters, jnp.int32)
    row: dict[str, Any] = {"task": task, "algo": algo, "backend": backend, "seeds": num_seeds,
                           "iters": iters, "reps": reps, "solver": solver, "matmul_precision": precision,
                           "buffer_size": buffer_size, "episode_length": episode_length, "overlap": overlap}

    # --- the full iteration: the trainer's own chunk ----------------------------------------
    state = program.init(program.seed_array())
    tick = time.perf_counter()
    chunk = program.run_chunk.lower(state, n).compile()
    row["compile_s"] = time.perf_counter() - tick
    times, state = _timed(lambda s, k: chunk(s, k)[0], state, n, reps)
    row["iter_ms"] = 1e3 * statistics.median(times)
    row["iter_ms_all"] = [1e3 * t for t in times]
    row["seed_steps_per_s"] = num_seeds / statistics.median(times)
    if not components:
        row["peak_bytes"] = peak_bytes()
        return row

    learner, env = program.learner, program.env
    seeds_state = state.seeds
    batch_size = config.batch_size

    # --- env only: act + batched env step ----------------------------------------------------
    # Arrays go in as arguments, never closed over: a closed-over buffer or parameter set would be
    # baked into the executable as a constant (gigabytes at 100 seeds; minutes of compilation).
    def env_chunk(carry, seeds_learner, k):
        def body(_, c):
            env_state, key = c
            key, act_key = jax.random.split(key)
            keys = jax.random.split(act_key, num_seeds)
            explore = jnp.zeros((num_seeds,), bool)
            action = jax.vmap(lambda l, o, kk, e: learner.act(l, o, kk, False, explore=e))(
                seeds_learner, env_state.obs, keys, explore)
            env_state = env.step(env_state.replace(done=jnp.zeros_like(env_state.done)), action)
            return env_state, key
        with jax.default_matmul_precision(precision):
            return jax.lax.fori_loop(0, k, body, carry)

    seeds_learner = seeds_state.learner
    env_jit = jax.jit(env_chunk, compiler_options=compiler_options)
    env_times, _ = _timed(lambda c, k: env_jit(c, seeds_learner, k), (seeds_state.env, jax.random.PRNGKey(1)), n, reps)
    row["env_ms"] = 1e3 * statistics.median(env_times)

    # --- update only: sample + update of every seed -----------------------------------------
    def one_update(learner_state, replay, key):
        sample_key, update_key = jax.random.split(key)
        batch = buffer_lib.sample(replay, sample_key, batch_size)
        return learner.update(learner_state, batch, update_key)[0]

    def update_chunk(carry, replay, k):
        def body(_, c):
            learner_state, key = c
            key, sub = jax.random.split(key)
            learner_state = jax.vmap(one_update)(learner_state, replay, jax.random.split(sub, num_seeds))
            return learner_state, key
        with jax.default_matmul_precision(precision):
            return jax.lax.fori_loop(0, k, body, carry)

    replay = seeds_state.buffer
    update_jit = jax.jit(update_chunk, compiler_options=compiler_options)
    upd_times, _ = _timed(lambda c, k: update_jit(c, replay, k), (seeds_learner, jax.random.PRNGKey(2)), n, reps)
    row["update_ms"] = 1e3 * statistics.median(upd_times)

    def single_update(learner_state, replay, keys):
        with jax.default_matmul_precision(precision):
            return jax.vmap(one_update)(learner_state, replay, keys)

    compiled_update = jax.jit(single_update, compiler_options=compiler_options).lower(
        seeds_learner, replay, jax.random.split(jax.random.PRNGKey(3), num_seeds)).compile()
    flops = _flops(compiled_update)
    row["update_flops"] = flops
    row["update_tflops"] = (flops / (row["update_ms"] * 1e-3) / 1e12) if flops else None
    row["peak_bytes"] = peak_bytes()
    return row


def format_table(rows: Sequence[dict]) -> str:
    head = (f"{'task':<14} {'backend':<7} {'ovl':>3} {'seeds':>5} {'iter ms':>8} {'seed-st/s':>10} {'env ms':>7} "
            f"{'upd ms':>7} {'compile s':>9} {'GFLOP/upd':>9} {'TFLOP/s':>7} {'peak MB':>8}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if "error" in r:
            lines.append(f"{r['task']:<14} {r['backend']:<7} {r['seeds']:>5}  ERROR {r['error'][:60]}")
            continue
        gf = f"{r['update_flops'] / 1e9:.2f}" if r.get("update_flops") else "-"
        tf = f"{r['update_tflops']:.3f}" if r.get("update_tflops") else "-"
        pk = f"{r['peak_bytes'] / 2**20:.0f}" if r.get("peak_bytes") else "-"
        ms = lambda key: f"{r[key]:.3f}" if r.get(key) is not None else "-"
        lines.append(
            f"{r['task']:<14} {r['backend']:<7} {'on' if r.get('overlap') else 'off':>3} {r['seeds']:>5} "
            f"{r['iter_ms']:>8.3f} {r['seed_steps_per_s']:>10.0f} "
            f"{ms('env_ms'):>7} {ms('update_ms'):>7} {r['compile_s']:>9.1f} {gf:>9} {tf:>7} {pk:>8}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["cheetah-run"])
    p.add_argument("--algo", default="boxd-td3")
    p.add_argument("--backends", nargs="+", default=["mjx", "mujoco"])
    p.add_argument("--seeds", nargs="+", type=int, default=[10])
    p.add_argument("--iters", type=int, default=200, help="iterations per timed chunk")
    p.add_argument("--reps", type=int, default=3, help="timed chunks (median) after two warm-up chunks")
    p.add_argument("--solver", default="fast")
    p.add_argument("--precision", default="highest", help="matmul precision (the trainer's default)")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--episode-length", type=int, default=1000)
    p.add_argument("--overlap", choices=("off", "on", "both"), default="off",
                   help="the trainer's --overlap; 'both' adds an overlapped row (full iteration only) after each case")
    p.add_argument("--opt-level", type=int, default=None,
                   help="XLA backend optimisation level (0 compiles much faster on a loaded CPU; timings then "
                        "understate optimised code). Default: XLA's own")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/<date>_<device>_bench.json)")
    args = p.parse_args(argv)

    date = datetime.date.today().isoformat()
    out = args.out or os.path.join("benchmarks", "results", f"{date}_{device_tag()}_bench.json")
    rows: list[dict] = []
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
            "xla_backend_optimization_level": args.opt_level,
            "argv": list(sys.argv[1:] if argv is None else argv),
            "rows": rows,
        }
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:  # rewritten after every case: a killed run keeps what it measured
            json.dump(result, f, indent=2)
        return result

    for task in args.tasks:
        for backend in args.backends:
            for s in args.seeds:
                variants = {"off": [(False, True)], "on": [(True, True)], "both": [(False, True), (True, False)]}
                for overlap, components in variants[args.overlap]:
                    try:
                        row = bench_case(task, args.algo, backend, s, args.iters, args.reps, args.solver,
                                         args.precision, args.buffer_size, args.episode_length, compiler_options,
                                         overlap=overlap, components=components)
                    except Exception as e:  # noqa: BLE001 - report and go on with the other cases
                        row = {"task": task, "backend": backend, "seeds": s, "overlap": overlap,
                               "error": f"{type(e).__name__}: {e}"}
                    rows.append(row)
                    write()
                    print(format_table([row]).splitlines()[-1], flush=True)

    result = write()
    print()
    print(format_table(rows))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
