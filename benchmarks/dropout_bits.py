"""The dropout masks' generator: the BOXD update with threefry's bits against the counter hash.

    python -m benchmarks.dropout_bits --algos boxd-td3 boxd-sac --seeds 10

Both programs are the registry learner's real update of all seeds (vmapped, jitted), on one random
batch per seed; they differ only in where `networks.critic_values` takes its mask bits from:
`jax.random.bits` (threefry, as the trainer drew them before) or `networks.dropout_bits` (the
trainer's). The two are timed in turn, A B A B ..., in one process, so a shared machine's drift
falls on both; the median of `--reps` rounds of `--calls` calls is reported. JSON goes to
benchmarks/results/<date>_<device>_dropout_bits.json (or --out).
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import sys
import time

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from benchmarks.bench import device_tag, versions  # noqa: E402
from boxd_mjx.agents import networks, registry  # noqa: E402
from boxd_mjx.agents.types import Batch  # noqa: E402

GENERATORS = {
    "threefry": lambda key, shape: jax.random.bits(key, tuple(shape), jnp.uint32),
    "hash": networks.dropout_bits,
}


def update_program(algo: str, generator, seeds: int, batch_size: int, obs_size: int, action_size: int,
                   patches: dict | None = None, with_compiled: bool = False):
    """A call running one compiled update of every seed, with `generator` drawing the masks and
    `patches` (name -> function) in place of those functions of `networks` while it is traced.
    `with_compiled`: (call, compiled program) instead."""
    learner = registry.make_learner(algo)
    init = jax.vmap(lambda key: learner.init(key, obs_size, action_size, learner.config))
    state = init(jax.random.split(jax.random.PRNGKey(0), seeds))
    rng = np.random.default_rng(0)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    batch = Batch(obs=f32(rng.normal(size=(seeds, batch_size, obs_size))),
                  action=f32(rng.uniform(-1, 1, (seeds, batch_size, action_size))),
                  reward=f32(rng.uniform(size=(seeds, batch_size))),
                  next_obs=f32(rng.normal(size=(seeds, batch_size, obs_size))),
                  terminated=jnp.zeros((seeds, batch_size), jnp.float32))
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    patches = {"dropout_bits": generator, **(patches or {})}
    originals = {name: getattr(networks, name) for name in patches}
    for name, fn in patches.items():  # read by the learner's code while the update is traced, here
        setattr(networks, name, fn)
    try:
        compiled = jax.jit(jax.vmap(learner.update)).lower(state, batch, keys).compile()
    finally:
        for name, fn in originals.items():
            setattr(networks, name, fn)
    call = lambda: jax.block_until_ready(compiled(state, batch, keys))
    return (call, compiled) if with_compiled else call


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algos", nargs="+", default=["boxd-td3"])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--obs-size", type=int, default=17, help="cheetah-run's 17 observations")
    p.add_argument("--action-size", type=int, default=6)
    p.add_argument("--calls", type=int, default=20)
    p.add_argument("--reps", type=int, default=7)
    p.add_argument("--out")
    args = p.parse_args(argv)
    rows = []
    for algo in args.algos:
        calls = {name: update_program(algo, gen, args.seeds, args.batch_size, args.obs_size, args.action_size)
                 for name, gen in GENERATORS.items()}
        times = {name: [] for name in calls}
        for _ in range(args.reps + 1):  # the first round warms up
            for name, call in calls.items():
                tick = time.perf_counter()
                for _ in range(args.calls):
                    call()
                times[name].append((time.perf_counter() - tick) / args.calls * 1e3)
        median = {name: statistics.median(t[1:]) for name, t in times.items()}
        rows.append({"algo": algo, "seeds": args.seeds, "batch_size": args.batch_size,
                     "threefry_ms": median["threefry"], "hash_ms": median["hash"],
                     "speedup": median["threefry"] / median["hash"], "rounds_ms": times})
    device = device_tag()
    print(f"{jax.devices()[0].device_kind or device}, jax {jax.__version__}, {os.cpu_count()} host CPUs")
    print("| algo | seeds | batch | update ms, threefry | update ms, hash | threefry / hash |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['algo']} | {r['seeds']} | {r['batch_size']} | {r['threefry_ms']:.1f} | {r['hash_ms']:.1f} "
              f"| {r['speedup']:.2f} |")
    date = datetime.date.today().isoformat()
    out = args.out or os.path.join(_ROOT, "benchmarks", "results", f"{date}_{device}_dropout_bits.json")
    with open(out, "w") as f:
        json.dump({"date": date, "device": device, "device_kind": jax.devices()[0].device_kind,
                   "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()), "versions": versions(),
                   "args": vars(args), "rows": rows}, f, indent=1)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
