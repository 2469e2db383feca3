"""The update's reductions on the CPU: the trainer's against two cheaper-looking forms.

    python -m benchmarks.reductions_ab --algos td3 boxd-td3 --seeds 10

On a 2-core CPU, BOXD's DroQ critics spend a large share of the update outside matmuls, much of it in
LayerNorm's row sums, which XLA:CPU splits into a reduce-window and a reduce
(`benchmarks/update_profile.py --profile`). The variants (`benchmarks.update_ab`: timed in turn in
one process) differ only in that:

- `trainer`: flax's LayerNorm, XLA's passes as the trainer compiles them;
- `dot-sums`: LayerNorm's two row sums (of x and x^2, flax's fast variance) taken by a matmul with a
  column of 1/h, so that they run as dots;
- `no-tree-reduction`: XLA's `tree_reduction_rewriter` pass off, so every reduction is one pass.

Neither variant is what the trainer runs; the table gives each one's per-round time over the
trainer's (the median of the rounds' ratios), and the JSON how many reduce-windows each program has.
JSON goes to benchmarks/results/<date>_<device>_reductions_ab.json (or --out).
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
import types

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from benchmarks import update_ab  # noqa: E402


class LayerNorm(nn.Module):
    """flax's LayerNorm (fast variance, eps 1e-6, scale and bias) with its row sums as matmuls; named as
    flax's, so that its parameters are the ones a critic was initialised with."""

    epsilon: float = 1e-6

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = x.shape[-1]
        row_mean = functools.partial(jnp.dot, b=jnp.full((h, 1), 1.0 / h, x.dtype), precision=jax.lax.Precision.HIGHEST)
        mean = row_mean(x)
        var = jnp.maximum(row_mean(x * x) - mean * mean, 0.0)
        scale = self.param("scale", nn.initializers.ones, (h,))
        bias = self.param("bias", nn.initializers.zeros, (h,))
        return (x - mean) * jax.lax.rsqrt(var + self.epsilon) * scale + bias


def _linen_with(layer_norm) -> types.SimpleNamespace:
    """flax.linen's namespace with `LayerNorm` replaced: what `networks` reads as `nn` while tracing."""
    names = {name: getattr(nn, name) for name in dir(nn) if not name.startswith("_")}
    return types.SimpleNamespace(**{**names, "LayerNorm": layer_norm})


VARIANTS = {
    "trainer": ({}, {}),
    "dot-sums": ({"nn": _linen_with(LayerNorm)}, {}),
    "no-tree-reduction": ({}, {"xla_disable_hlo_passes": "tree_reduction_rewriter"}),
}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    update_ab.add_update_args(p, algos=["td3", "boxd-td3"], calls=5, reps=10)
    args = p.parse_args(argv)
    rows = []
    for algo in args.algos:
        programs = {name: update_ab.update_program(algo, args, patches, options)
                    for name, (patches, options) in VARIANTS.items()}
        median, times = update_ab.time_in_turn({name: call for name, (call, _) in programs.items()}, args)
        rows.append({"algo": algo, "seeds": args.seeds, "batch_size": args.batch_size, "median_ms": median,
                     "ratio_to_trainer": {name: update_ab.round_ratio(times[name], times["trainer"])
                                          for name in VARIANTS},
                     "reduce_windows": {name: compiled.as_text().count(" reduce-window(")
                                        for name, (_, compiled) in programs.items()},
                     "rounds_ms": times})
    others = list(VARIANTS)[1:]
    update_ab.report(
        "reductions_ab", args, rows,
        ["algo", "seeds", *(f"{name} ms" for name in VARIANTS), *(f"{name} / trainer" for name in others)],
        [[r["algo"], str(r["seeds"]), *(f"{r['median_ms'][name]:.1f}" for name in VARIANTS),
          *(f"{r['ratio_to_trainer'][name]:.3f}" for name in others)] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
