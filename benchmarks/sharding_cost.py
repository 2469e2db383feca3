"""Does the seed mesh cost anything on one device? The trainer's sharded chunk against the plain
`jax.jit(chunk_fn)` on the same state: the same instructions (`boxd_mjx.training.sharding.hlo_instructions`)?
the same speed? ('s one-GPU check)

    python benchmarks/sharding_cost.py --task cheetah-run --seeds 0-9 > sharding_1gpu.json
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Optional, Sequence

import jax

from boxd_mjx.training import build, program as program_lib, sharding
from boxd_mjx.training.config import TrainConfig


def compare_with_unsharded(config, iters: int = 200, reps: int = 5) -> dict:
    """The trainer's chunk (sharded over `config.devices`) against `jax.jit(chunk_fn)`, the plain
    one-device program, on the same initial state: whether they compile to the same instructions,
    and ms per iteration of each (median of `reps` chunks of `iters` steps, interleaved, after one
    warm-up chunk each). On one device they should be the same program at the same speed."""
    program = program_lib.make_train(config)
    steps = program.steps_array(iters)
    sharded, _ = program.compiled()
    plain = jax.jit(program.chunk_fn, donate_argnums=0, compiler_options=program.compiler_options)
    plain = plain.lower(program.abstract_state(), steps).compile()
    chunks = {"sharded": sharded, "plain": plain}
    states = {name: program.initial_state() for name in chunks}
    for name, chunk in chunks.items():
        states[name] = jax.block_until_ready(chunk(states[name], steps)[0])
    times = {name: [] for name in chunks}
    for _ in range(reps):
        for name, chunk in chunks.items():
            tick = time.perf_counter()
            states[name] = jax.block_until_ready(chunk(states[name], steps)[0])
            times[name].append((time.perf_counter() - tick) / iters)
    ms = {name: 1e3 * statistics.median(t) for name, t in times.items()}
    return {
        "task": config.task, "algo": config.algo, "seeds": len(program.seeds),
        "devices": [str(d) for d in program.layout.mesh.devices.ravel()],
        "same_instructions": sharding.hlo_instructions(sharded.as_text()) == sharding.hlo_instructions(plain.as_text()),
        "sharded_iter_ms": ms["sharded"], "plain_iter_ms": ms["plain"],
        "sharded_over_plain": ms["sharded"] / ms["plain"],
        "sharded_seed_steps_per_s": len(program.layout.run_seeds) / (ms["sharded"] / 1e3),
        "iters": iters, "reps": reps,
        "all_ms": {name: [1e3 * x for x in t] for name, t in times.items()},
    }


def main(argv: Optional[Sequence[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=compare_with_unsharded.__doc__)
    parser.add_argument("--task", default="cheetah-run")
    parser.add_argument("--algo", default="boxd-td3")
    parser.add_argument("--seeds", default="0-9")
    parser.add_argument("--devices", type=int, default=None)
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--buffer-size", type=int, default=1_000_000)
    args = parser.parse_args(argv)
    config = build.settle(TrainConfig(task=args.task, algo=args.algo, seeds=args.seeds, devices=args.devices,
                                  steps=10**7, warmup=0, buffer_size=args.buffer_size, progress=False))
    print(json.dumps(compare_with_unsharded(config, args.iters, args.reps), indent=1))


if __name__ == "__main__":
    main()
