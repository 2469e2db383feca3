"""A host callback's round trip inside a compiled loop: `jax.pure_callback` against `buffer_callback`.

    python -m benchmarks.callback_ab --batch 10 --width 64 --steps 2000

The host physics step is one callback per step (`envs/host.py`). This times a `lax.scan` of
`--steps` steps whose body sends a [batch, width] float32 array to a host function (a small numpy
matmul, as cheap as 10 cheetahs' packing) and feeds the result back, three ways:
- `none`: the same body with the matmul on the device, no callback (the loop's own cost);
- `pure`: `jax.pure_callback` (the result is copied into a new device buffer);
- `buffer`: `jax.experimental.buffer_callback`, the result written into XLA's buffer. On the CPU
  the buffers are host memory; on a GPU the callback copies them on XLA's stream with the CUDA
  runtime (`cudaMemcpyAsync`).
Both callbacks are made by the host physics' own `envs.host.host_call`.
Rows are timed in turn, `--reps` rounds; the table gives each one's median µs per step and its
callback's cost over `none`. JSON: benchmarks/results/<date>_<device>_callback_ab.json (or --out).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks import update_ab  # noqa: E402
from envs import host  # noqa: E402


def loop(kind: str, args, w: np.ndarray):
    spec = jax.ShapeDtypeStruct((args.batch, args.width), jnp.float32)
    if kind == "none":
        wd = jnp.asarray(w)
        call = lambda x: x @ wd  # noqa: E731
    else:
        if kind == "buffer" and (host.buffer_callback is None or (jax.devices()[0].platform != "cpu"
                                                               and host.gpu_copies("buffer") is None)):
            raise OSError("no buffer_callback here: this JAX lacks it, or no CUDA runtime library was found")
        call = host.host_call(lambda x: (np.asarray(x) @ w).astype(np.float32), spec, kind)

    def body(x, _):
        return 0.5 * x + 1e-3 * call(x), None

    run = jax.jit(lambda x: jax.lax.scan(body, x, None, length=args.steps)[0])
    x = jnp.ones((args.batch, args.width), jnp.float32)
    first = np.asarray(run(x))
    return (lambda: jax.block_until_ready(run(x))), first


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--batch", type=int, default=10)
    p.add_argument("--width", type=int, default=64, help="floats per row each way")
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    w = np.random.default_rng(0).uniform(-1, 1, (args.width, args.width)).astype(np.float32) / args.width
    calls, results = {}, {}
    for kind in ("none", "pure", "buffer"):
        calls[kind], results[kind] = loop(kind, args, w)
    np.testing.assert_allclose(results["pure"], results["buffer"], rtol=0, atol=0)
    np.testing.assert_allclose(results["none"], results["pure"], rtol=1e-4)
    times = {k: [] for k in calls}
    for _ in range(args.reps):
        for kind, call in calls.items():
            t = time.perf_counter()
            call()
            times[kind].append((time.perf_counter() - t) / args.steps * 1e6)
    median = {k: statistics.median(v) for k, v in times.items()}
    rows = [{"callback": k, "batch": args.batch, "width": args.width, "us_per_step": median[k],
             "over_none_us": median[k] - median["none"], "rounds_us": times[k]} for k in calls]
    update_ab.report("callback_ab", args, rows, ["callback", "batch x width", "µs per step", "over no callback, µs"],
                     [[r["callback"], f"{r['batch']} x {r['width']}", f"{r['us_per_step']:.1f}",
                       f"{r['over_none_us']:.1f}"] for r in rows])
    return 0


if __name__ == "__main__":
    sys.exit(main())
