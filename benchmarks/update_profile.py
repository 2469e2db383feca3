#!/usr/bin/env python3
"""The learner update alone, vmapped over seeds, per XLA option set: time, op counts and a profile.

    python benchmarks/update_profile.py --seeds 1 10 --fuse off on --options default trainer
    python benchmarks/update_profile.py --seeds 10 --options default --profile

For each case: `jax.jit(jax.vmap(learner.update), donate_argnums=0)` on random minibatches of the
task's sizes (paper sizes unless told), compiled once, two warm-up calls, then the median of
`--reps` calls with the clock read after `block_until_ready`; the compiled module's top-level op
counts (fusions, dots, copies: on a GPU each top-level op is about one kernel) and, with
`--profile`, the per-op times of one traced call grouped by op kind (on the CPU: XLA's thunks).

Option sets: `default` (XLA's own) and `trainer` (what the trainer compiles with on this platform:
`boxd_mjx.training.program.platform_compiler_options`; on the CPU, no YNNPACK fusions).
Prints a table and writes JSON (device, versions, date) to benchmarks/results/.
"""
from __future__ import annotations

import argparse
import collections
import datetime
import glob
import gzip
import json
import os
import re
import statistics
import sys
import tempfile
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

OPTION_SETS = ("default", "trainer")
SIZES = {"cheetah-run": (17, 6), "humanoid-run": (67, 21)}  # (obs, action): dm_control's


def options_for(name: str, platform: str) -> dict:
    from boxd_mjx.training import program

    if name == "trainer":
        return dict(program.platform_compiler_options(platform))
    return {}


def top_level_ops(hlo_text: str) -> dict:
    entry = hlo_text[hlo_text.rfind("ENTRY"):]
    counts = collections.Counter(re.findall(r"= \S+ ([a-z][\w-]*)\(", entry))
    return {op: counts[op] for op in ("fusion", "dot", "copy", "custom-call", "while", "conditional") if counts[op]}


def profile(compiled, args, calls: int = 3) -> dict:
    """ms per call by op kind (the op name without its numeric suffix), from a jax.profiler trace; the
    runtime's own events are left out. Nested ops (a while loop's body) count in their loop too. On a
    GPU only the device's events count (its kernels and copies), with their number per call, so that a
    launch-bound update shows as many short kernels. `traced_ms_per_call` sums every kind."""
    import jax

    with tempfile.TemporaryDirectory() as directory:
        jax.profiler.start_trace(directory)
        for _ in range(calls):
            args = (compiled(*args)[0],) + args[1:]
            jax.block_until_ready(args[0])
        jax.profiler.stop_trace()
        path = sorted(glob.glob(os.path.join(directory, "**", "*.trace.json.gz"), recursive=True))[-1]
        events = json.load(gzip.open(path))["traceEvents"]
    device_pids = {e["pid"] for e in events if e.get("ph") == "M" and e.get("name") == "process_name"
                   and "/device:" in str(e.get("args", {}).get("name", "")) and "CPU" not in str(e["args"]["name"])}
    kinds: collections.Counter = collections.Counter()
    kernels = 0
    for event in events:
        name = event.get("name", "")
        if event.get("ph") != "X" or "dur" not in event:
            continue
        if device_pids:
            if event.get("pid") not in device_pids:
                continue
            kernels += 1
        elif "::" in name or name.startswith(("$", "ThunkExecutor", "PjitFunction", "ParseArguments", "end:")):
            continue
        kinds[re.sub(r"[.\d]+$", "", name)] += event["dur"] / 1e3 / calls
    out = {"ms_by_op_kind": {kind: round(ms, 3) for kind, ms in kinds.most_common(12)},
           "traced_ms_per_call": round(sum(kinds.values()), 3)}
    if device_pids:
        out["device_events_per_call"] = kernels / calls
    return out


def run_case(task: str, algo: str, seeds: int, fuse: bool, option_set: str, reps: int, batch: int,
             hidden: int, with_profile: bool, partitionable: bool = False, opt_level: int | None = None) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from boxd_mjx.agents import registry
    from boxd_mjx.agents.types import Batch

    obs_size, action_size = SIZES[task]
    settings = {"hidden_sizes": (hidden, hidden)}
    if fuse:
        settings["boxd_fuse"] = True
    learner = registry.make_learner(algo, **settings)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    level = {} if opt_level is None else {"xla_backend_optimization_level": opt_level}
    options = {**options_for(option_set, jax.devices()[0].platform), **level}
    with jax.default_matmul_precision("highest"), jax.threefry_partitionable(partitionable):
        init = jax.jit(jax.vmap(learner.init, in_axes=(0, None, None, None)), static_argnums=(1, 2),
                       compiler_options=level or None)
        state = init(keys, obs_size, action_size, learner.config)
        rng = np.random.default_rng(0)
        f32 = lambda x: jnp.asarray(x, jnp.float32)
        minibatch = Batch(
            obs=f32(rng.normal(size=(seeds, batch, obs_size))),
            action=f32(rng.uniform(-1, 1, (seeds, batch, action_size))),
            reward=f32(rng.normal(size=(seeds, batch))),
            next_obs=f32(rng.normal(size=(seeds, batch, obs_size))),
            terminated=jnp.zeros((seeds, batch), jnp.float32),
        )
        update = jax.jit(jax.vmap(learner.update), donate_argnums=0, compiler_options=options or None)
        tick = time.perf_counter()
        compiled = update.lower(state, minibatch, keys).compile()
        compile_s = time.perf_counter() - tick
    ops = top_level_ops(compiled.as_text())
    for _ in range(2):
        state = compiled(state, minibatch, keys)[0]
        jax.block_until_ready(state)
    times = []
    for _ in range(reps):
        tick = time.perf_counter()
        state = compiled(state, minibatch, keys)[0]
        jax.block_until_ready(state)
        times.append(time.perf_counter() - tick)
    row = {"task": task, "algo": algo, "seeds": seeds, "fuse": fuse, "options": option_set,
           "compiler_options": options, "threefry_partitionable": partitionable, "batch_size": batch, "hidden": hidden, "reps": reps,
           "update_ms": 1e3 * statistics.median(times), "update_ms_all": [1e3 * t for t in times],
           "compile_s": compile_s, "top_level_ops": ops}
    if with_profile:
        row["profile"] = profile(compiled, (state, minibatch, keys))
    return row


def format_table(rows: list[dict]) -> str:
    head = f"{'task':<13} {'algo':<9} {'seeds':>5} {'fuse':>4} {'options':<14} {'update ms':>9}  top-level ops"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(f"{r['task']:<13} {r['algo']:<9} {r['seeds']:>5} {'on' if r['fuse'] else 'off':>4} "
                     f"{r['options']:<14} {r['update_ms']:>9.2f}  {r['top_level_ops']}")
        if "profile" in r:
            lines.append(f"{'':<13} profile, per call: {r['profile']}")
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cheetah-run", choices=sorted(SIZES))
    p.add_argument("--algo", default="boxd-td3")
    p.add_argument("--seeds", nargs="+", type=int, default=[10])
    p.add_argument("--fuse", nargs="+", choices=("off", "on"), default=["off"])
    p.add_argument("--options", nargs="+", choices=OPTION_SETS, default=["default", "trainer"])
    p.add_argument("--threefry-partitionable", choices=("off", "on"), default="off",
                   help="JAX's threefry layout: off is the trainer's (boxd_mjx.training.program.numerics), on jax's default")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", type=int, default=256)
    p.add_argument("--profile", action="store_true", help="also trace one call per case and group op times")
    p.add_argument("--opt-level", type=int, default=None,
                   help="XLA backend optimisation level (0 compiles faster; times then understate optimised code)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import jax

    from benchmarks.bench import device_tag, versions

    date = datetime.date.today().isoformat()
    out = args.out or os.path.join(_ROOT, "benchmarks", "results", f"{date}_{device_tag()}_update_profile.json")
    rows = []
    for seeds in args.seeds:
        for fuse in args.fuse:
            for option_set in args.options:
                rows.append(run_case(args.task, args.algo, seeds, fuse == "on", option_set, args.reps,
                                     args.batch_size, args.hidden, args.profile,
                                     args.threefry_partitionable == "on", args.opt_level))
                print(format_table(rows[-1:]).splitlines()[-1 - ("profile" in rows[-1])], flush=True)
                result = {"date": date, "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind, "cpu_count": os.cpu_count(),
                          "versions": versions(), "argv": list(sys.argv[1:] if argv is None else argv), "rows": rows}
                os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
                with open(out, "w") as f:  # rewritten after every case
                    json.dump(result, f, indent=2)
    print()
    print(format_table(rows))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
