"""Many runs on one device: packed into one program, against one process a run, at once.

    python -m benchmarks.pack_bench --tasks hopper-hop hopper-stand --algos td3 boxd-td3 --seeds 10
    python -m benchmarks.pack_bench --tasks humanoid-run humanoid-stand humanoid-walk --algos td3 boxd-td3

The runs are every (task, algorithm) pair, each of `--seeds` seeds, with warm-up 0 so every step
acts, steps, stores and updates. Modes (`--modes`):

- `packed`: the runs as one packed program (`boxd_mjx.training.pack`): the chunk of `--iters`
  steps timed (median of `--reps` after two warm-up calls), and one evaluation of every run;
- `processes`: one process a run, all at once on the device (each its run's own program, as
  `boxd-experiment --pack off --concurrent N` runs them), timed together after a barrier;
- `alone`: each run's own program, alone on the device, one after another (the rate each gets).

For each mode it reports seed-steps/s of all runs together, training only and with the evaluation
protocol's cost (`--eval-every` steps between evaluations of `--eval-episodes` episodes; the
packed evaluation is timed, the processes' is each program's own evaluation timed alone). JSON goes
to benchmarks/results/<date>_<device>_pack_bench.json (or --out).
"""
from __future__ import annotations

import argparse
import datetime
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
from typing import Sequence

os.environ.setdefault("MUJOCO_GL", "disabled")
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # several processes may share the device

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_configs(tasks, algos, seeds: int, args):
    from boxd_mjx.training.config import TrainConfig

    return [TrainConfig(task=t, algo=a, seeds=f"0-{seeds - 1}", steps=10**7, warmup=0, buffer_size=args.buffer_size,
                        matmul_precision=args.precision, overlap=args.overlap == "on", progress=False,
                        tensorboard=False, eval_episodes=args.eval_episodes, eval_every=args.eval_every,
                        backend=args.backend, preset=args.preset)
            for t in tasks for a in algos]


def time_program(program, iters: int, reps: int) -> dict:
    """A program's chunk per step and one evaluation, in seconds (compile time apart)."""
    import jax

    from benchmarks.bench import _timed as bench_timed

    tick = time.perf_counter()
    run_chunk, evaluate = program.compiled()
    compile_s = time.perf_counter() - tick
    state = program.initial_state()
    n = program.steps_array(iters)
    times, state = bench_timed(lambda s, k: run_chunk(s, k)[0], state, n, reps)  # seconds per step
    jax.block_until_ready(evaluate(state))  # the evaluation's first call
    tick = time.perf_counter()
    jax.block_until_ready(evaluate(state))
    return {"step_s": statistics.median(times), "step_s_all": times,
            "eval_s": time.perf_counter() - tick, "compile_s": compile_s}


def rates(rows: int, step_s: float, eval_s: float, eval_every: int) -> dict:
    return {"seed_steps_per_s": rows / step_s,
            "seed_steps_per_s_with_eval": rows * eval_every / (eval_every * step_s + eval_s)}


def packed(configs, args) -> dict:
    from boxd_mjx.training import pack

    program = pack.make_packed_train(pack.build_pack(configs))
    row = time_program(program, args.iters, args.reps)
    rows = sum(len(c.seed_list) for c in configs)
    return {"mode": "packed", "runs": len(configs), "rows": rows, "groups": len(program.groups), **row,
            **rates(rows, row["step_s"], row["eval_s"], args.eval_every)}


def alone_row(config, args) -> dict:
    from boxd_mjx.training import program as program_lib

    row = time_program(program_lib.make_train(config), args.iters, args.reps)
    return {"task": config.task, "algo": config.algo, **row,
            **rates(len(config.seed_list), row["step_s"], row["eval_s"], args.eval_every)}


def alone(configs, args) -> dict:
    rows = [alone_row(c, args) for c in configs]
    return {"mode": "alone", "runs": len(configs), "rows": sum(len(c.seed_list) for c in configs), "each": rows,
            # one after another in one process: the time of a step of every run is their sum
            **rates(sum(len(c.seed_list) for c in configs), sum(r["step_s"] for r in rows),
                    sum(r["eval_s"] for r in rows), args.eval_every)}


def _process(config_dict, args_dict, barrier, queue) -> None:
    sys.path.insert(0, _ROOT)
    try:
        import jax

        from boxd_mjx.training import program as program_lib
        from boxd_mjx.training.config import TrainConfig

        args = argparse.Namespace(**args_dict)
        config = TrainConfig.from_dict(config_dict)
        program = program_lib.make_train(config)
        run_chunk, evaluate = program.compiled()
        state = program.initial_state()
        n = program.steps_array(args.iters)
        for _ in range(2):
            state = jax.block_until_ready(run_chunk(state, n)[0])
        barrier.wait()  # every process compiled and warm: time them together
        tick = time.perf_counter()
        for _ in range(args.reps):
            state = jax.block_until_ready(run_chunk(state, n)[0])
        step_s = (time.perf_counter() - tick) / (args.reps * args.iters)
        barrier.wait()
        tick = time.perf_counter()
        jax.block_until_ready(evaluate(state))
        queue.put({"task": config.task, "algo": config.algo, "step_s": step_s, "eval_s": time.perf_counter() - tick})
    except Exception as error:  # noqa: BLE001 - reported as the row's error
        barrier.abort()
        queue.put({"error": f"{type(error).__name__}: {error}"})


def processes(configs, args) -> dict:
    import dataclasses

    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(len(configs)), ctx.Queue()
    procs = [ctx.Process(target=_process, args=(dataclasses.asdict(c), vars(args), barrier, queue)) for c in configs]
    for p in procs:
        p.start()
    rows = [queue.get() for _ in procs]
    for p in procs:
        p.join()
    errors = [r["error"] for r in rows if "error" in r]
    if errors:
        return {"mode": "processes", "error": errors[0]}
    seeds = len(configs[0].seed_list)
    total = sum(seeds / r["step_s"] for r in rows)
    with_eval = sum(seeds * args.eval_every / (args.eval_every * r["step_s"] + r["eval_s"]) for r in rows)
    return {"mode": "processes", "runs": len(configs), "rows": seeds * len(configs), "each": rows,
            "seed_steps_per_s": total, "seed_steps_per_s_with_eval": with_eval}


def main(argv: Sequence[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["hopper-hop", "hopper-stand"])
    p.add_argument("--algos", nargs="+", default=["td3", "boxd-td3"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--iters", type=int, default=200)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--modes", nargs="+", choices=("packed", "processes", "alone"), default=["packed", "processes"])
    p.add_argument("--precision", default="highest", choices=("default", "high", "highest"))
    p.add_argument("--overlap", default="off", choices=("on", "off"))
    p.add_argument("--backend", default="auto", choices=("auto", "mjx", "mujoco"))
    p.add_argument("--preset", default="default", choices=("default", "paper"))
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--eval-every", type=int, default=10_000)
    p.add_argument("--eval-episodes", type=int, default=20)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    sys.path.insert(0, _ROOT)
    import jax

    from benchmarks.bench import device_tag, versions
    from envs.host import host_callback

    configs = run_configs(args.tasks, args.algos, args.seeds, args)
    results = {"device": str(jax.devices()[0]), "device_kind": getattr(jax.devices()[0], "device_kind", "cpu"),
               "cpu_count": os.cpu_count(), "versions": versions(), "args": vars(args),
               "host_callback": host_callback(), "rows": []}  # how the host physics' step is called
    path = args.out or os.path.join(_ROOT, "benchmarks", "results",
                                    f"{datetime.date.today():%Y-%m-%d}_{device_tag()}_pack_bench.json")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    print(f"{results['device_kind']}, {len(configs)} runs of {args.seeds} seeds: {', '.join(args.tasks)} x "
          f"{', '.join(args.algos)}")
    print("| mode | seed-steps/s | with evaluation | compile s |")
    print("|---|---|---|---|")
    for mode in args.modes:
        row = {"packed": packed, "processes": processes, "alone": alone}[mode](configs, args)
        results["rows"].append(row)
        rate = row.get("seed_steps_per_s")
        print(f"| {mode} | " + (f"{rate:,.0f} | {row['seed_steps_per_s_with_eval']:,.0f} | "
                                f"{row.get('compile_s', float('nan')):.1f} |" if rate else f"{row.get('error', '?')} | | |"),
              flush=True)
        with open(path, "w") as f:  # after every mode: a run cut short keeps what it measured
            json.dump(results, f, indent=1)
    print(f"wrote {path}")
    return results


if __name__ == "__main__":
    main()
