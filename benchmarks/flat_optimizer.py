"""The optimiser over flattened leaves: Adam and the Polyak average on one vector per parameter tree.

    python -m benchmarks.flat_optimizer --algos td3 boxd-td3 --seeds 10

The learners' Adam step (`networks._descend`) and target average (`networks.polyak`) run per leaf:
one elementwise kernel (or fusion) each for every weight and bias. The flat variant ravels each tree
into one vector, updates it in one elementwise pass and unravels it, which should leave fewer,
larger kernels where the update is launch-bound. Both variants are the registry learner's real
update of all seeds, timed in turn in one process (`benchmarks.update_ab`). Reported: the time, the kernels the
compiled module launches (fusions and unfused ops outside fusions) and the largest difference of
the updated state between the variants. JSON goes to
benchmarks/results/<date>_<device>_flat_optimizer.json (or --out).
"""
from __future__ import annotations

import argparse
import collections
import os
import re
import sys

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import numpy as np  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

from benchmarks import update_ab  # noqa: E402
from boxd_mjx.agents import networks  # noqa: E402


def flat_descend(adam, state, grads, learning_rate):
    """`networks._descend` on one raveled vector of the parameters, gradients and moments."""
    params, unravel = ravel_pytree(state.params)
    moments = state.opt_state._replace(mu=ravel_pytree(state.opt_state.mu)[0], nu=ravel_pytree(state.opt_state.nu)[0])
    direction, moments = adam.update(ravel_pytree(grads)[0], moments, params)
    return networks.Trainable(params=unravel(params - learning_rate * direction),
                              opt_state=moments._replace(mu=unravel(moments.mu), nu=unravel(moments.nu)))


def flat_polyak(target, online, tau):
    """`networks.polyak` on one raveled vector of each tree."""
    flat_target, unravel = ravel_pytree(target)
    return unravel(tau * ravel_pytree(online)[0] + (1.0 - tau) * flat_target)


VARIANTS = {"per_leaf": {}, "flat": {"_descend": flat_descend, "polyak": flat_polyak}}


def kernel_counts(compiled) -> dict[str, int]:
    """Ops of the compiled module outside fused computations, by kind (each a kernel or a call)."""
    counts: collections.Counter = collections.Counter()
    inside_fused = False
    for line in compiled.as_text().splitlines():
        if not line.startswith(" "):  # a computation's header (or its closing brace)
            inside_fused = "fused" in line or "wrapped" in line
            continue
        match = re.search(r"=\s*\S+\s+([a-z-]+)\(", line)
        if match and not inside_fused and match.group(1) not in ("parameter", "constant", "get-tuple-element",
                                                                 "tuple", "bitcast"):
            counts[match.group(1)] += 1
    return dict(counts.most_common())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    update_ab.add_update_args(p, algos=["td3", "boxd-td3"], calls=10, reps=5)
    args = p.parse_args(argv)
    rows = []
    for algo in args.algos:
        built = {name: update_ab.update_program(algo, args, patches) for name, patches in VARIANTS.items()}
        states = {name: jax.tree.leaves(call()[0]) for name, (call, _) in built.items()}
        gap = max(float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64))))
                  for a, b in zip(states["per_leaf"], states["flat"]))
        median, times = update_ab.time_in_turn({name: call for name, (call, _) in built.items()}, args)
        kernels = {name: kernel_counts(compiled) for name, (_, compiled) in built.items()}
        rows.append({"algo": algo, "seeds": args.seeds, "batch_size": args.batch_size,
                     "per_leaf_ms": median["per_leaf"], "flat_ms": median["flat"],
                     "kernels": kernels, "kernels_total": {n: sum(k.values()) for n, k in kernels.items()},
                     "max_state_difference": gap, "rounds_ms": times})
    update_ab.report(
        "flat_optimizer", args, rows,
        ["algo", "seeds", "update ms, per leaf", "update ms, flat", "kernels, per leaf", "kernels, flat", "max difference"],
        [[r["algo"], str(r["seeds"]), f"{r['per_leaf_ms']:.2f}", f"{r['flat_ms']:.2f}", str(r["kernels_total"]["per_leaf"]),
          str(r["kernels_total"]["flat"]), f"{r['max_state_difference']:.2e}"] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
