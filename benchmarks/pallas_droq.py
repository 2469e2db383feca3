#!/usr/bin/env python3
"""The DroQ critics' target pass as two Pallas kernels, against XLA's compilation of the trainer's code.

    python benchmarks/pallas_droq.py --seeds 10                # on a GPU: Triton kernels
    python benchmarks/pallas_droq.py --seeds 1 --interpret     # anywhere: checks the kernels' values

BOXD's target is the forward pass of every learner's target critics under `target_samples` dropout masks
(`networks.critic_values`): per seed, 2 learners x 2 members x 2 masks of Linear -> Dropout -> LayerNorm
-> ReLU, twice, then a Linear to one value. XLA runs each layer as a gemm fusion and then separate
kernels for the mask, LayerNorm's row statistics and its normalisation. Here each layer is one kernel
that keeps its block of rows on chip from the matmul to the ReLU: the masks' bits are hashed in the
kernel from each element's index (the same `dropout_bits` values, never written to memory), and the
second kernel ends with the output layer's dot product, so the pass is 2 kernels.

Both are timed the same way (one jitted call, median of `--reps` after warm-up) and, on a GPU, traced:
the device's kernels per call and their summed time (`update_profile.profile`). The values are checked
against the trainer's code before timing. Prints a table and writes JSON (device, versions, date).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

SIZES = {"cheetah-run": (17, 6), "humanoid-run": (67, 21)}  # (obs, action): dm_control's
LEARNERS, MEMBERS, SAMPLES = 2, 2, 2  # BOXD's two learners, DroQ's two critics, the target's two masks
LAYER_NORM_EPSILON = 1e-6  # flax's default, which the critics use


def _dot_precision(name: str, interpret: bool):
    from jax import lax

    if interpret:  # the interpreter's dots run on the host, which knows no TF32
        return lax.Precision.HIGHEST
    # Triton's input precision for each matmul precision: IEEE float32, 3xTF32 and TF32.
    return {"highest": lax.Precision.HIGHEST, "high": lax.DotAlgorithmPreset.TF32_TF32_F32_X3,
            "default": lax.DotAlgorithmPreset.TF32_TF32_F32}[name]


def _epilogue(acc, bias, scale, shift, words_ref, rate, threshold, first_index, width, total_width, offset):
    """Dense bias, dropout (bits hashed from each element's index in `dropout_bits`' layout), LayerNorm
    (flax's: the fast variance), ReLU, on a [rows, width] block whose first row has index `first_index`."""
    import jax.numpy as jnp
    from jax import lax

    from boxd_mjx.agents.networks import _mix32  # the trainer's hash: its integer ops lower in Triton too

    x = acc + bias[None, :]
    rows = jnp.arange(acc.shape[0], dtype=jnp.int32)[:, None]
    units = jnp.arange(width, dtype=jnp.int32)[None, :]
    index = ((first_index + rows) * total_width + offset + units).astype(jnp.uint32)
    bits = _mix32(_mix32(index ^ words_ref[0]) + words_ref[1])
    x = jnp.where(bits >= threshold, x / (1.0 - rate), 0.0)
    mean = jnp.mean(x, axis=1, keepdims=True)
    var = jnp.maximum(jnp.mean(x * x, axis=1, keepdims=True) - mean * mean, 0.0)
    y = (x - mean) * (lax.rsqrt(var + LAYER_NORM_EPSILON) * scale[None, :]) + shift[None, :]
    return jnp.maximum(y, 0.0)


def pallas_values(params, obs, action, rate, words, precision: str = "highest", block_rows: int = 64,
                  block_k: int = 64, interpret: bool = False, num_warps: int = 4, num_stages: int = 2):
    """Q of every learner-seed's members under SAMPLES masks: [L, MEMBERS, SAMPLES, B], as
    `networks.critic_values` (per learner-seed `words`: the two words `dropout_bits` draws from its key)."""
    import jax
    import jax.numpy as jnp
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plt

    p = params["params"]
    num, members, d_in, width = p["Dense_0"]["kernel"].shape
    width2 = p["Dense_1"]["kernel"].shape[-1]
    rows = obs.shape[1]
    total_width = width + width2
    d_pad = max(16, pl.next_power_of_2(d_in))
    x = jnp.concatenate([obs, action], axis=-1)
    x = jnp.pad(x, ((0, 0), (0, 0), (0, d_pad - d_in)))
    w1 = jnp.pad(p["Dense_0"]["kernel"], ((0, 0), (0, 0), (0, d_pad - d_in), (0, 0)))
    rate = jnp.broadcast_to(jnp.asarray(rate, jnp.float32), (num,))
    threshold = jnp.floor(rate * 2.0**32).astype(jnp.uint32)  # networks.dropout's, outside the kernel
    dot = _dot_precision(precision, interpret)
    params_tc = None if interpret else plt.CompilerParams(num_warps=num_warps, num_stages=num_stages)
    grid = (num, members, SAMPLES, rows // block_rows)

    def first_layer(x_ref, w_ref, b_ref, g_ref, s_ref, words_ref, rate_ref, threshold_ref, out_ref):
        e, sample, i = pl.program_id(1), pl.program_id(2), pl.program_id(3)
        acc = plt.dot(x_ref[...], w_ref[...], precision=dot)
        first = (e * SAMPLES + sample) * rows + i * block_rows
        out_ref[...] = _epilogue(acc, b_ref[...], g_ref[...], s_ref[...], words_ref, rate_ref[0], threshold_ref[0], first,
                                 width, total_width, 0)

    def second_layer(h_ref, w_ref, b_ref, g_ref, s_ref, w3_ref, b3_ref, words_ref, rate_ref, threshold_ref, out_ref):
        e, sample, i = pl.program_id(1), pl.program_id(2), pl.program_id(3)
        acc = jnp.zeros((block_rows, width2), jnp.float32)
        for k in range(width // block_k):  # K in chunks keeps the weight block within shared memory
            chunk = pl.ds(k * block_k, block_k)
            acc += plt.dot(h_ref[:, chunk], w_ref[chunk, :], precision=dot)
        first = (e * SAMPLES + sample) * rows + i * block_rows
        h = _epilogue(acc, b_ref[...], g_ref[...], s_ref[...], words_ref, rate_ref[0], threshold_ref[0], first,
                      width2, total_width, width)
        out_ref[...] = jnp.sum(h * w3_ref[...][None, :], axis=1) + b3_ref[0]

    vec = lambda n: pl.BlockSpec((None, None, n), lambda l, e, s, i: (l, e, 0))
    per_seed = lambda n: pl.BlockSpec((None, n), lambda l, e, s, i: (l, 0))
    scalar = pl.BlockSpec((1,), lambda l, e, s, i: (l,))
    h1 = pl.pallas_call(
        first_layer,
        out_shape=jax.ShapeDtypeStruct((num, members, SAMPLES, rows, width), jnp.float32),
        grid=grid,
        in_specs=[pl.BlockSpec((None, block_rows, d_pad), lambda l, e, s, i: (l, i, 0)),
                  pl.BlockSpec((None, None, d_pad, width), lambda l, e, s, i: (l, e, 0, 0)),
                  vec(width), vec(width), vec(width), per_seed(2), scalar, scalar],
        out_specs=pl.BlockSpec((None, None, None, block_rows, width), lambda l, e, s, i: (l, e, s, i, 0)),
        interpret=interpret, compiler_params=params_tc, name="droq_first_layer",
    )(x, w1, p["Dense_0"]["bias"], p["LayerNorm_0"]["scale"], p["LayerNorm_0"]["bias"], words, rate, threshold)
    return pl.pallas_call(
        second_layer,
        out_shape=jax.ShapeDtypeStruct((num, members, SAMPLES, rows), jnp.float32),
        grid=grid,
        in_specs=[pl.BlockSpec((None, None, None, block_rows, width), lambda l, e, s, i: (l, e, s, i, 0)),
                  pl.BlockSpec((None, None, width, width2), lambda l, e, s, i: (l, e, 0, 0)),
                  vec(width2), vec(width2), vec(width2),
                  pl.BlockSpec((None, None, width2), lambda l, e, s, i: (l, e, 0)),
                  pl.BlockSpec((None, None, 1), lambda l, e, s, i: (l, e, 0)),
                  per_seed(2), scalar, scalar],
        out_specs=pl.BlockSpec((None, None, None, block_rows), lambda l, e, s, i: (l, e, s, i)),
        interpret=interpret, compiler_params=params_tc, name="droq_second_layer",
    )(h1, p["Dense_1"]["kernel"], p["Dense_1"]["bias"], p["LayerNorm_1"]["scale"], p["LayerNorm_1"]["bias"],
      p["Dense_2"]["kernel"][..., 0], p["Dense_2"]["bias"], words, rate, threshold)


def xla_values(critic, params, obs, action, rate, keys):
    """The trainer's code: `networks.critic_values` per learner-seed, vmapped: [L, MEMBERS, SAMPLES, B]."""
    import jax

    from boxd_mjx.agents import networks

    return jax.vmap(lambda p, o, a, k: networks.critic_values(critic, p, o, a, rate, k, SAMPLES))(
        params, obs, action, keys)


def make_inputs(task: str, seeds: int, batch: int, hidden: int):
    import jax
    import numpy as np

    from boxd_mjx.agents import networks

    obs_size, action_size = SIZES[task]
    critic = networks.Critic(hidden_sizes=(hidden, hidden), droq=True)
    num = seeds * LEARNERS
    keys = jax.random.split(jax.random.PRNGKey(0), num)
    params = jax.vmap(lambda k: networks.init_critic_ensemble(critic, k, MEMBERS, obs_size, action_size))(keys)
    # LayerNorm's scale and bias start at 1 and 0; perturb them so that the check covers their use.
    rng = np.random.default_rng(0)
    params = jax.tree_util.tree_map(lambda x: x + 0.1 * rng.normal(size=x.shape).astype(np.float32), params)
    obs = rng.normal(size=(num, batch, obs_size)).astype(np.float32)
    action = rng.uniform(-1, 1, (num, batch, action_size)).astype(np.float32)
    dropout_keys = jax.random.split(jax.random.PRNGKey(1), num)
    # dropout_bits' two words of each key: the kernels hash the same bits as the trainer's masks.
    words = jax.vmap(lambda k: jax.random.bits(k, (2,), "uint32"))(dropout_keys)
    return critic, params, obs, action, dropout_keys, words


def time_call(compiled, args, reps: int) -> list[float]:
    import jax

    for _ in range(3):
        jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(reps):
        tick = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(1e3 * (time.perf_counter() - tick))
    return times


def run(task: str, seeds: int, batch: int, hidden: int, precision: str, rate: float, reps: int,
        interpret: bool, block_rows: int, num_warps: int, with_profile: bool) -> dict:
    import jax
    import numpy as np

    from benchmarks.update_profile import profile, top_level_ops

    critic, params, obs, action, keys, words = make_inputs(task, seeds, batch, hidden)
    rate = np.float32(rate)
    with jax.default_matmul_precision(precision):
        # The first output is the first argument, so that the profile's calls feed each other.
        xla = jax.jit(lambda o, p, a, k: (o, xla_values(critic, p, o, a, rate, k)))
        ours = jax.jit(lambda o, p, a, w: (o, pallas_values(p, o, a, rate, w, precision, block_rows,
                                                             interpret=interpret, num_warps=num_warps)))
        compiled = {"xla": xla.lower(obs, params, action, keys).compile(),
                    "pallas": ours.lower(obs, params, action, words).compile()}
    args = {"xla": (obs, params, action, keys), "pallas": (obs, params, action, words)}
    reference = np.asarray(compiled["xla"](*args["xla"])[1])
    values = np.asarray(compiled["pallas"](*args["pallas"])[1])
    error = float(np.max(np.abs(values - reference)))
    scale = float(np.max(np.abs(reference)))
    row = {"task": task, "seeds": seeds, "rows_per_pass": seeds * LEARNERS * MEMBERS * SAMPLES, "batch_size": batch,
           "hidden": hidden, "precision": precision, "dropout_rate": float(rate), "block_rows": block_rows,
           "num_warps": num_warps, "interpret": interpret, "max_abs_error": error, "max_abs_value": scale}
    flops = 2 * seeds * LEARNERS * MEMBERS * batch * ((sum(SIZES[task])) * hidden + SAMPLES * (hidden * hidden + hidden))
    row["gflop"] = flops / 1e9
    for name in ("xla", "pallas"):
        times = time_call(compiled[name], args[name], reps)
        row[name] = {"ms": statistics.median(times), "ms_all": times,
                     "top_level_ops": top_level_ops(compiled[name].as_text())}
        if with_profile:
            row[name]["profile"] = profile(compiled[name], args[name])
    row["speedup"] = row["xla"]["ms"] / row["pallas"]["ms"]
    return row


def format_table(rows: list[dict]) -> str:
    lines = ["| seeds | precision | block rows, warps | XLA ms | XLA kernels ms | Pallas ms | Pallas kernels ms | speed-up | max error |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        kernel = lambda name: r[name].get("profile", {}).get("traced_ms_per_call", float("nan"))
        lines.append(f"| {r['seeds']} | {r['precision']} | {r['block_rows']}, {r['num_warps']} | {r['xla']['ms']:.3f} | {kernel('xla'):.3f} | "
                     f"{r['pallas']['ms']:.3f} | {kernel('pallas'):.3f} | {r['speedup']:.2f}x | {r['max_abs_error']:.2e} |")
    return "\n".join(lines)


def main(argv=None) -> dict:
    import typing

    from boxd_mjx.training.config import MatmulPrecision

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="cheetah-run", choices=sorted(SIZES))
    parser.add_argument("--seeds", type=int, nargs="+", default=[10])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--precision", nargs="+", default=["highest"], choices=typing.get_args(MatmulPrecision))
    parser.add_argument("--dropout-rate", type=float, default=0.01, help="DroQ's rate (the paper's 0.001 drops "
                        "almost nothing in a small check; the kernels' time does not depend on it)")
    parser.add_argument("--block-rows", type=int, nargs="+", default=[64], help="rows of a kernel's block")
    parser.add_argument("--num-warps", type=int, nargs="+", default=[4], help="Triton warps per block")
    parser.add_argument("--reps", type=int, default=50)
    parser.add_argument("--interpret", action="store_true", help="run the kernels in Pallas' interpreter "
                        "(any backend; for checking values, not for timing)")
    parser.add_argument("--profile", action="store_true", help="trace one call of each: device kernels and their time")
    parser.add_argument("--tolerance", type=float, default=1e-4, help="the largest error against the trainer's "
                        "values, relative to their largest magnitude, before timing is refused")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    for name, value in [("--batch", args.batch)] + [("--block-rows", b) for b in args.block_rows] + [
            ("--num-warps", w) for w in args.num_warps]:
        if value <= 0 or value & (value - 1):
            parser.error(f"{name} must be a power of two (a Triton block's sizes are), got {value}")
    if any(args.batch % b or b < 16 for b in args.block_rows):
        parser.error(f"--block-rows must be at least 16 and divide --batch ({args.batch}), got {args.block_rows}")
    if args.hidden % 64 or args.hidden & (args.hidden - 1):
        parser.error(f"--hidden must be a power of two of at least 64, got {args.hidden}")
    if not 0.0 <= args.dropout_rate < 1.0:
        parser.error(f"--dropout-rate must be in [0, 1), got {args.dropout_rate}")

    import jax

    if not args.interpret and jax.devices()[0].platform != "gpu":
        parser.error("the kernels compile through Triton, for a GPU; on this platform pass --interpret")
    rows = []
    cases = [(s, p, b, w) for s in args.seeds for p in args.precision for b in args.block_rows for w in args.num_warps]
    for seeds, precision, block_rows, num_warps in cases:
        row = run(args.task, seeds, args.batch, args.hidden, precision, args.dropout_rate, args.reps,
                  args.interpret, block_rows, num_warps, args.profile)
        rows.append(row)
        relative = row["max_abs_error"] / max(row["max_abs_value"], 1e-30)
        bound = args.tolerance if precision == "highest" else 1e-2
        if relative > bound:
            raise SystemExit(f"the kernels' values differ from the trainer's: max error {row['max_abs_error']:.3e} "
                             f"against values up to {row['max_abs_value']:.3e} ({seeds} seeds, {precision})")
        print(format_table(rows[-1:]).splitlines()[-1], flush=True)
    from benchmarks.bench import write_result

    print(format_table(rows))
    result = write_result(rows, "pallas_droq", args.out, argv)
    return result


if __name__ == "__main__":
    main()
