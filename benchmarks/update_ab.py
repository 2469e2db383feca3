"""Variants of the learner update, timed in turn in one process: the shared part of the A/B
benchmarks (`benchmarks.dropout_bits`, `benchmarks.flat_optimizer`, `benchmarks.reductions_ab`,
`benchmarks.delay_ab`).

A variant is a set of `networks` attributes swapped in while the registry learner's real update of
all seeds (vmapped, jitted) is traced, on one random batch per seed, and compiler options added to
the trainer's own for the platform. The variants are timed in turn, A B A B ..., so a shared
machine's drift falls on all of them; the median of `--reps` rounds of `--calls` calls is reported.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.bench import device_tag, in_turn, versions
from boxd_mjx.agents import networks, registry
from boxd_mjx.agents.types import Batch
from boxd_mjx.training import program

_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def add_update_args(p: argparse.ArgumentParser, algos: list[str], calls: int, reps: int) -> None:
    p.add_argument("--algos", nargs="+", default=algos)
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--obs-size", type=int, default=17, help="cheetah-run's 17 observations")
    p.add_argument("--action-size", type=int, default=6)
    p.add_argument("--calls", type=int, default=calls)
    p.add_argument("--reps", type=int, default=reps)
    p.add_argument("--out")


def update_inputs(algo: str, args):
    """(learner, state, batch, keys): the registry learner and every seed's state, one random batch
    per seed and the update keys."""
    seeds, batch_size, obs_size, action_size = args.seeds, args.batch_size, args.obs_size, args.action_size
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
    return learner, state, batch, jax.random.split(jax.random.PRNGKey(1), seeds)


def compiler_options(options: dict | None = None) -> dict:
    """The trainer's compiler options for this platform, plus `options`."""
    return {**dict(program.platform_compiler_options(jax.devices()[0].platform)), **(options or {})}


def update_program(algo: str, args, patches: dict, options: dict | None = None):
    """(call, compiled): one compiled update of every seed, with `patches` (name -> object) in
    place of those attributes of `networks` while it is traced, compiled with the trainer's options
    for the platform plus `options`."""
    learner, state, batch, keys = update_inputs(algo, args)
    originals = {name: getattr(networks, name) for name in patches}
    for name, fn in patches.items():  # read by the learner's code while the update is traced, here
        setattr(networks, name, fn)
    try:
        compiled = jax.jit(jax.vmap(learner.update), compiler_options=compiler_options(options) or None
                           ).lower(state, batch, keys).compile()
    finally:
        for name, fn in originals.items():
            setattr(networks, name, fn)
    return (lambda: jax.block_until_ready(compiled(state, batch, keys))), compiled


def time_in_turn(calls: dict, args) -> tuple[dict, dict]:
    """(median ms per call, every timed round's ms) per variant name, the variants timed in turn
    (`bench.in_turn`: `--calls` calls a round, after one warm-up round)."""
    def repeated(call):
        return lambda: [call() for _ in range(args.calls)]

    seconds = in_turn({name: repeated(call) for name, call in calls.items()}, args.reps, warmup=1)
    times = {name: [s / args.calls * 1e3 for s in rounds] for name, rounds in seconds.items()}
    return {name: statistics.median(t) for name, t in times.items()}, times


def print_table(header: list[str], cells: list[list[str]]) -> None:
    """A markdown table: the header, its rule, a line per row of cells."""
    for line in (header, ["---"] * len(header), *cells):
        print("| " + " | ".join(line) + " |")


def print_header() -> str:
    device = device_tag()
    print(f"{jax.devices()[0].device_kind or device}, jax {jax.__version__}, {os.cpu_count()} host CPUs")
    return device


def report(name: str, args, rows: list, header: list[str], cells: list[list[str]]) -> str:
    """The device line, the rows' markdown table, and the rows as JSON (`write_rows`)."""
    device = print_header()
    print_table(header, cells)
    return write_rows(name, device, args, rows)


def round_ratio(numerators: list[float], denominators: list[float]) -> float:
    """The middle of the rounds' ratios (the upper middle for an even count): two variants timed in
    turn share each round's drift, so their ratio round by round is steadier than their medians'."""
    ratios = sorted(a / b for a, b in zip(numerators, denominators))
    return ratios[len(ratios) // 2]


def write_rows(name: str, device: str, args, rows: list) -> str:
    """rows as JSON: args.out, else benchmarks/results/<date>_<device>_<name>.json."""
    date = datetime.date.today().isoformat()
    out = args.out or os.path.join(_ROOT, "benchmarks", "results", f"{date}_{device}_{name}.json")
    with open(out, "w") as f:
        json.dump({"date": date, "device": device, "device_kind": jax.devices()[0].device_kind,
                   "cpu_count": os.cpu_count(), "load_average": list(os.getloadavg()), "versions": versions(),
                   "args": vars(args), "rows": rows}, f, indent=1)
    print(f"wrote {out}")
    return out
