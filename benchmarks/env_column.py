"""Where the trainer's env column goes: leave-one-out timings and a profile of the host-backend step.

    python benchmarks/env_column.py --task cheetah-run --batches 10 100 --out benchmarks/results/x.json

The trainer bench's `env_ms` (act + batched env step) is far above the sum of its known parts (a
callback round trip, the host physics). This script times each layer on its own, for one task and
the trainer's batch of seeds, each as a jitted `fori_loop` of `--iters` iterations (median of
`--reps` calls after a warm-up):

  noop_callback  a `pure_callback` with the host step's packed input and output sizes, whose host
                 side returns a preallocated array: the round trip alone
  physics        `physics.step` of the host backend, vmapped: pack + callback + MuJoCo C + unpack
  raw_step       the raw env's step: physics + observation + reward (what `benchmarks.envs_bench` times)
  wrapped_step   the trainer's env: time limit + auto-reset (its `lax.cond` never taken) around it
  act            the learner's policy action for every seed, alone
  act_env        act + wrapped_step: the trainer bench's env_ms

and, outside JAX, the host function itself (`host_fn`: what runs inside the callback) per
`--threads` count and as each path chooses on all CPUs ("auto"): the Python loop over one MjData
per env, and `mujoco.batch`'s C++ threads (the default where MuJoCo >= 4.0 has it). With
`--profile`, a `jax.profiler` trace of `act_env` is summarised as the events that take the most
time, per profiler plane (GPU streams, host threads); with `--profile-trainer`, so is the trainer's
whole iteration (its own chunk program). Prints a table and writes JSON.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import os
import statistics
import sys
import tempfile
import time
from typing import Any, Callable, Sequence

os.environ.setdefault("MUJOCO_GL", "disabled")

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from benchmarks import bench as trainer_bench  # noqa: E402
from boxd_mjx.training.config import TrainConfig  # noqa: E402


def _loop(body: Callable, iters: int) -> Callable:
    """jit(carry -> fori_loop(iters, body)(carry))."""
    return jax.jit(lambda carry: jax.lax.fori_loop(0, iters, lambda _, c: body(c), carry))


def _time(fn, carry, iters: int, reps: int) -> float:
    """Median ms per iteration of `reps` calls after a warm-up call."""
    carry = jax.block_until_ready(fn(carry))
    times = []
    for _ in range(reps):
        tick = time.perf_counter()
        carry = jax.block_until_ready(fn(carry))
        times.append((time.perf_counter() - tick) / iters)
    return 1e3 * statistics.median(times)


def _programs(task: str, algo: str, batch: int, precision: str) -> tuple[dict, Any, Any]:
    """(name -> (loop body, initial carry), the batched env, the learner) for one batch of seeds."""
    from boxd_mjx.training import build

    config = TrainConfig(task=task, algo=algo, seeds=f"0-{batch - 1}", backend="mujoco",
                         matmul_precision=precision, progress=False)
    parts = build.build(config)
    env, raw, learner = parts.env, parts.eval_env, parts.learner
    physics = raw._physics
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    state = jax.jit(env.reset)(keys)
    learners = jax.jit(jax.vmap(lambda k: learner.init(k, raw.observation_size, raw.action_size,
                                                       learner.config)))(keys)
    n_in, n_out = physics._in_layout.size, physics._out_layout.size
    zeros_out = np.zeros((batch, n_out), np.float32)

    def noop_host(packed):
        del packed
        return zeros_out

    def noop(c):
        x, acc = c
        y = jax.pure_callback(noop_host, jax.ShapeDtypeStruct((batch, n_out), jnp.float32), x)
        return x + y[..., :1].sum() * 0.0, acc + y[..., 0]

    def physics_only(data):
        return jax.vmap(lambda d: physics.step(d, raw.n_substeps))(data)

    def raw_step(c):
        s, key = c
        key, sub = jax.random.split(key)
        action = jax.random.uniform(sub, (batch, raw.action_size), minval=-1.0, maxval=1.0)
        return jax.vmap(raw.step)(s, action), key

    def wrapped(c):
        s, key = c
        key, sub = jax.random.split(key)
        action = jax.random.uniform(sub, (batch, raw.action_size), minval=-1.0, maxval=1.0)
        return env.step(s.replace(done=jnp.zeros_like(s.done)), action), key

    def act(c):
        obs, key = c
        key, sub = jax.random.split(key)
        a = jax.vmap(lambda l, o, k: learner.act(l, o, k, False, explore=jnp.bool_(False)))(
            learners, obs, jax.random.split(sub, batch))
        return obs + 0.0 * a.sum(), key

    def act_env(c):
        s, key = c
        key, sub = jax.random.split(key)
        a = jax.vmap(lambda l, o, k: learner.act(l, o, k, False, explore=jnp.bool_(False)))(
            learners, s.obs, jax.random.split(sub, batch))
        return env.step(s.replace(done=jnp.zeros_like(s.done)), a), key

    key = jax.random.PRNGKey(1)
    # the wrapped state less the wrappers' info entries is the raw env's
    raw_state = state.replace(info={k: v for k, v in state.info.items()
                                    if k not in ("steps", "truncation", "reset_key", "final_obs")})
    progs = {
        "noop_callback": (noop, (jnp.zeros((batch, n_in), jnp.float32), jnp.zeros((batch,), jnp.float32))),
        "physics": (physics_only, state.pipeline_state),
        "raw_step": (raw_step, (raw_state, key)),
        "wrapped_step": (wrapped, (state, key)),
        "act": (act, (state.obs, key)),
        "act_env": (act_env, (state, key)),
    }
    return progs, raw, physics


def _host_fn_times(raw, physics, batch: int, threads: Sequence[int], reps: int) -> list[dict]:
    """ms per call of the host function (what runs inside the callback), on states 20 random steps
    after a reset (contacts as in training): the Python loop over one MjData per env split into
    each `threads` count of chunks, then as its pool chooses ("auto"); and the `mujoco.batch` path
    (C++ threads, the default where MuJoCo has it) with each count of threads, then its default."""
    from envs import host

    state = jax.jit(jax.vmap(raw.reset))(jax.random.split(jax.random.PRNGKey(0), batch))
    step = jax.jit(jax.vmap(raw.step))
    for t in range(20):
        state = step(state, jax.random.uniform(jax.random.PRNGKey(t), (batch, raw.action_size), minval=-1, maxval=1))
    packed = np.asarray(jax.jit(jax.vmap(physics._pack))(state.pipeline_state))
    saved = physics._pool
    rows = []
    paths = [("loop", t) for t in [*threads, "auto"]]
    if host.mj_batch is not None:
        paths += [("batch", t) for t in [*threads, "auto"]]
    for path, t in paths:
        auto = t == "auto"
        t = host.default_threads() if auto else t
        physics._pool = (host._HostPool(saved.models, t, adaptive=auto) if path == "loop"
                         else host._BatchPool(saved.models, t, fixed=not auto))
        run = lambda: physics._host(packed, mode="step", nstep=raw.n_substeps, actuation=True)
        for _ in range(3):  # warm-up (and the adaptive pool's measurement)
            run()
        times = []
        for _ in range(reps):
            tick = time.perf_counter()
            run()
            times.append(time.perf_counter() - tick)
        workers = (physics._pool.chunks(batch, ("step", raw.n_substeps, True)) if path == "loop"
                   else physics._pool.nthread(batch))
        rows.append({"batch": batch, "path": path, "threads": t, "auto": auto, "workers": workers,
                     "host_fn_ms": 1e3 * statistics.median(times)})
    physics._pool = saved
    return rows


def _profile(fn, carry, iters: int, top: int) -> dict:
    """The `top` events by total duration per profiler plane, from a trace of one call of fn."""
    from jax._src.profiler import ProfileData

    carry = jax.block_until_ready(fn(carry))
    with tempfile.TemporaryDirectory() as d:
        jax.profiler.start_trace(d)
        jax.block_until_ready(fn(carry))
        jax.profiler.stop_trace()
        paths = [os.path.join(r, f) for r, _, fs in os.walk(d) for f in fs if f.endswith(".xplane.pb")]
        data = ProfileData.from_file(paths[0])
    planes = {}
    for plane in data.planes:
        totals: dict[str, list] = collections.defaultdict(lambda: [0.0, 0])
        for line in plane.lines:
            for event in line.events:
                entry = totals[f"{line.name} | {event.name}"[:160]]
                entry[0] += event.duration_ns
                entry[1] += 1
        if not totals:
            continue
        ranked = sorted(totals.items(), key=lambda kv: -kv[1][0])[:top]
        planes[plane.name] = [{"event": k, "us_per_iter": v[0] / 1e3 / iters, "count_per_iter": v[1] / iters}
                              for k, v in ranked]
    return planes


def _profile_trainer(task: str, algo: str, batch: int, precision: str, top: int, iters: int = 20) -> dict:
    """`_profile` of the trainer's own chunk (benchmarks.bench's full iteration, learning from step 0)."""
    from boxd_mjx.training import program as program_lib

    config = TrainConfig(task=task, algo=algo, seeds=f"0-{batch - 1}", steps=10**7, warmup=0, buffer_size=100_000,
                         backend="mujoco", matmul_precision=precision, progress=False)
    program = program_lib.make_train(config)
    chunk, _ = program.compiled()
    state = program.initial_state()
    n = program.steps_array(iters)
    return _profile(lambda s: chunk(s, n)[0], state, iters, top)


def main(argv: Sequence[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="cheetah-run")
    parser.add_argument("--algo", default="boxd-td3")
    parser.add_argument("--batches", type=int, nargs="+", default=[10])
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2, 4, 16])
    parser.add_argument("--precision", default="highest")
    parser.add_argument("--profile", action="store_true", help="trace act_env at the first batch size")
    parser.add_argument("--profile-trainer", action="store_true",
                        help="also trace the trainer's whole iteration (its chunk program) at the first batch size")
    parser.add_argument("--top", type=int, default=25)
    parser.add_argument("--out", default=None, help="JSON path (default benchmarks/results/<date>_<device>_env_column_<task>.json)")
    args = parser.parse_args(argv)

    result: dict[str, Any] = {
        "meta": {"device": trainer_bench.device_tag(), "versions": trainer_bench.versions(),
                 "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "task": args.task, "algo": args.algo, "iters": args.iters, "reps": args.reps,
                 "precision": args.precision, "host_threads_default": __import__("envs.host").host.default_threads()},
        "rows": [], "host_fn": [], "profile": {},
    }
    out = args.out or os.path.join(trainer_bench.RESULTS_DIR, f"{datetime.date.today()}_{trainer_bench.device_tag()}"
                                                               f"_env_column_{args.task}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)

    def write():
        with open(out, "w") as f:
            json.dump(result, f, indent=2)

    for batch in args.batches:
        progs, raw, physics = _programs(args.task, args.algo, batch, args.precision)
        with jax.default_matmul_precision(args.precision):
            row = {"batch": batch}
            for name, (body, carry) in progs.items():
                row[name + "_ms"] = _time(_loop(body, args.iters), carry, args.iters, args.reps)
                print(f"batch {batch:>4}  {name:<14} {row[name + '_ms']:8.3f} ms", flush=True)
            result["rows"].append(row)
            write()
            if args.profile and batch == args.batches[0]:
                body, carry = progs["act_env"]
                result["profile"] = _profile(_loop(body, 20), carry, 20, args.top)
                write()
        if args.profile_trainer and batch == args.batches[0]:
            result["profile_trainer"] = _profile_trainer(args.task, args.algo, batch, args.precision, args.top)
            write()
        result["host_fn"] += _host_fn_times(raw, physics, batch, args.threads, max(5, args.reps * 5))
        write()

    print(f"\n{args.task}, {args.algo}, {result['meta']['device']} (ms per iteration)")
    cols = ["noop_callback", "physics", "raw_step", "wrapped_step", "act", "act_env"]
    print(f"{'batch':>5} " + " ".join(f"{c:>13}" for c in cols))
    for r in result["rows"]:
        print(f"{r['batch']:>5} " + " ".join(f"{r[c + '_ms']:>13.3f}" for c in cols))
    print(f"\n{'batch':>5} {'path':>5} {'threads':>7} {'used':>5} {'host_fn ms':>10}")
    for r in result["host_fn"]:
        print(f"{r['batch']:>5} {r['path']:>5} {r['threads']:>7}{'a' if r['auto'] else ' '} {r['workers']:>4} "
              f"{r['host_fn_ms']:>10.3f}")
    for plane, events in [*result["profile"].items(),
                          *[("trainer " + k, v) for k, v in result.get("profile_trainer", {}).items()]]:
        print(f"\n-- profile: {plane}")
        for e in events[:args.top]:
            print(f"   {e['us_per_iter']:9.1f} us/iter  x{e['count_per_iter']:<6.1f} {e['event'][:110]}")
    write()
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
