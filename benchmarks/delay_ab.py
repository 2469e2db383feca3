"""TD3's delayed actor step as a select (a GPU's program) against a branch on the update index (the CPU's).

    python -m benchmarks.delay_ab --algos td3 boxd-td3 --seeds 10

The two updates (`benchmarks.update_ab`: timed in turn in one process) differ only in the batch: the
branch's carries `update_index` (`types.Batch`), so the actor's gradient is computed in a `lax.cond`
on policy steps only. Each round runs `--calls` updates at consecutive update indices, so half of
the branch's calls take the actor step, as in training. JSON goes to
benchmarks/results/<date>_<device>_delay_ab.json (or --out).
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


def branch_program(algo: str, args):
    """(call, compiled) as `update_ab.update_program`'s, with the update index in every seed's batch;
    the call steps the index on each call."""
    learner, state, batch, keys = update_ab.update_inputs(algo, args)

    def update(s, b, k, index):
        return jax.vmap(lambda s, b, k: learner.update(s, b.replace(update_index=index), k))(s, b, k)

    with_index = jax.jit(update, compiler_options=update_ab.compiler_options() or None
                         ).lower(state, batch, keys, jnp.int32(0)).compile()
    counter = iter(range(10**9))
    return (lambda: jax.block_until_ready(with_index(state, batch, keys, jnp.int32(next(counter))))), with_index


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    update_ab.add_update_args(p, algos=["td3", "boxd-td3"], calls=6, reps=8)
    args = p.parse_args(argv)
    rows = []
    for algo in args.algos:
        calls = {"select": update_ab.update_program(algo, args, {})[0], "branch": branch_program(algo, args)[0]}
        median, times = update_ab.time_in_turn(calls, args)
        rows.append({"algo": algo, "seeds": args.seeds, "batch_size": args.batch_size, "select_ms": median["select"],
                     "branch_ms": median["branch"], "ratio": update_ab.round_ratio(times["branch"], times["select"]),
                     "rounds_ms": times})
    update_ab.report(
        "delay_ab", args, rows,
        ["algo", "seeds", "batch", "update ms, select", "update ms, branch", "branch / select (rounds' median)"],
        [[r["algo"], str(r["seeds"]), str(r["batch_size"]), f"{r['select_ms']:.2f}", f"{r['branch_ms']:.2f}",
          f"{r['ratio']:.3f}"] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
