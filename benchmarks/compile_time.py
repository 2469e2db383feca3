#!/usr/bin/env python3
"""How long the trainer's programs take to compile, and how large they are, without training.

    python -m benchmarks.compile_time --tasks humanoid-run humanoid-stand humanoid-walk --algos td3 boxd-td3
    python -m benchmarks.compile_time --tasks hopper-hop --algos td3 --seeds 10

The runs named (every task x algorithm) are packed as `boxd-experiment` packs them
(`training.pack`), and each of the two programs, the training chunk and the evaluation, is lowered and
compiled apart, as a run does before its first step (`program.compile_once`). For each: the seconds
to lower and to compile, the lowered StableHLO's op count and the compiled HLO's instruction count.
Prints a table and writes JSON (device, versions, date) to benchmarks/results/.
"""
from __future__ import annotations

import argparse
import os
import re
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)


def measure(tasks, algos, seeds: int, args) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from benchmarks.pack_bench import run_configs
    from boxd_mjx.training import pack

    tick = time.perf_counter()
    program = pack.make_packed_train(pack.build_pack(run_configs(tasks, algos, seeds, args)))
    abstract = program.abstract_state()
    build_s = time.perf_counter() - tick
    steps = jax.ShapeDtypeStruct((), jnp.int32, sharding=program.layout.replicated)
    rows = []
    for name, fn, inputs in (("chunk", program.run_chunk, (abstract, steps)), ("evaluate", program.evaluate, (abstract,))):
        tick = time.perf_counter()
        lowered = fn.lower(*inputs)
        lower_s = time.perf_counter() - tick
        stablehlo = lowered.as_text()
        tick = time.perf_counter()
        compiled = lowered.compile()
        compile_s = time.perf_counter() - tick
        hlo = compiled.as_text()
        rows.append({"tasks": list(tasks), "algos": list(algos), "seeds": seeds, "groups": len(program.groups),
                     "program": name, "build_s": build_s, "lower_s": lower_s, "compile_s": compile_s,
                     "stablehlo_ops": len(re.findall(r"= \"?[a-z_]+\.[a-z_.]+", stablehlo)),
                     "stablehlo_whiles": stablehlo.count("stablehlo.while"),
                     "hlo_instructions": sum(1 for line in hlo.splitlines() if " = " in line)})
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    return rows


def format_table(rows: list[dict]) -> str:
    lines = ["| runs | program | lower s | compile s | StableHLO ops | HLO instructions |", "|---|---|---|---|---|---|"]
    for r in rows:
        runs = f"{' '.join(r['tasks'])} x {' '.join(r['algos'])}, {r['seeds']} seeds"
        lines.append(f"| {runs} | {r['program']} | {r['lower_s']:.1f} | {r['compile_s']:.1f} | "
                     f"{r['stablehlo_ops']:,} | {r['hlo_instructions']:,} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    import typing

    from boxd_mjx.training.config import MatmulPrecision, Preset
    from envs.names import BACKEND_NAMES

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["humanoid-run", "humanoid-stand", "humanoid-walk"])
    parser.add_argument("--algos", nargs="+", default=["td3", "boxd-td3"])
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--precision", default="highest", choices=typing.get_args(MatmulPrecision))
    parser.add_argument("--backend", default="auto", choices=("auto",) + BACKEND_NAMES)
    parser.add_argument("--preset", default="default", choices=typing.get_args(Preset))
    parser.add_argument("--buffer-size", type=int, default=100_000)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error(f"--seeds must be at least 1, got {args.seeds}")
    args.overlap, args.eval_every = "off", 10_000

    from benchmarks.bench import write_result

    rows = measure(args.tasks, args.algos, args.seeds, args)
    print(format_table(rows))
    result = write_result(rows, "compile_time", args.out, argv)
    return result


if __name__ == "__main__":
    main()
