"""The dropout masks' generator: the BOXD update with threefry's bits against the counter hash.

    python -m benchmarks.dropout_bits --algos boxd-td3 boxd-sac --seeds 10

The two updates (`benchmarks.update_ab`: timed in turn in one process) differ only in where
`networks.critic_values` takes its mask bits from: `jax.random.bits` (threefry, as the trainer drew
them before) or `networks.dropout_bits` (the trainer's). JSON goes to
benchmarks/results/<date>_<device>_dropout_bits.json (or --out).
"""
from __future__ import annotations

import argparse
import os
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks import update_ab  # noqa: E402
from boxd_mjx.agents import networks  # noqa: E402

GENERATORS = {
    "threefry": lambda key, shape: jax.random.bits(key, tuple(shape), jnp.uint32),
    "hash": networks.dropout_bits,
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    update_ab.add_update_args(p, algos=["boxd-td3"], calls=20, reps=7)
    args = p.parse_args(argv)
    rows = []
    for algo in args.algos:
        calls = {name: update_ab.update_program(algo, args, {"dropout_bits": gen})[0]
                 for name, gen in GENERATORS.items()}
        median, times = update_ab.time_in_turn(calls, args)
        rows.append({"algo": algo, "seeds": args.seeds, "batch_size": args.batch_size,
                     "threefry_ms": median["threefry"], "hash_ms": median["hash"],
                     "speedup": median["threefry"] / median["hash"], "rounds_ms": times})
    update_ab.report(
        "dropout_bits", args, rows,
        ["algo", "seeds", "batch", "update ms, threefry", "update ms, hash", "threefry / hash"],
        [[r["algo"], str(r["seeds"]), str(r["batch_size"]), f"{r['threefry_ms']:.1f}", f"{r['hash_ms']:.1f}",
          f"{r['speedup']:.2f}"] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
