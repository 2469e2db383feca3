"""The paper's own pipeline, measured on this machine: dm_control on the CPU, one seed per process.

This is the jaxrl way of training: each process loads dm_control (`suite.load`), steps it from
Python, keeps a host (numpy) replay buffer, and per env step calls a jitted `act` and a jitted
`update` of the same learner our trainer uses (`boxd_mjx.agents.registry.make_learner`, boxd-td3 by
default, batch 256, 2x256) on a minibatch sampled with numpy and copied to the accelerator. TD3's
delayed actor step is skipped on off-steps, as TD3's own code does (`--delay select` computes it
every step and drops it, as the trainer does on a GPU).

    python benchmarks/paper_pipeline.py --tasks cheetah-run humanoid-run --procs 1 10 \
        --warmup 50 --steps 300

For each (task, procs) case, `procs` processes run at once (one seed each); each reports its
steps/s over the `--steps` timed steps after `--warmup` untimed ones (compilation happens there).
`seed_steps_per_s` is the sum over processes (all run concurrently), the paper-pipeline number to
compare with `benchmarks.bench`'s seed-steps/s at the same seed count. JSON goes to
benchmarks/results/<date>_<device>_paper_pipeline.json (or --out).
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import multiprocessing as mp
import os
import platform
import sys
import time

_HERE = os.path.dirname(os.path.abspath(__file__))
_ROOT = os.path.dirname(_HERE)


def _worker(task: str, algo: str, seed: int, warmup: int, steps: int, batch_size: int,
            barrier, queue, xla_options: str = "default", delay: str = "branch") -> None:
    # Several processes share one accelerator: no preallocation of 75 % of its memory each.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    os.environ.setdefault("MUJOCO_GL", "disabled")
    sys.path.insert(0, _ROOT)
    try:
        import jax
        import jax.numpy as jnp
        import numpy as np
        from dm_control import suite

        from boxd_mjx.agents import registry
        from boxd_mjx.training import program
        from boxd_mjx.agents.types import Batch

        domain, name = task.split("-", 1)
        env = suite.load(domain, name, task_kwargs={"random": seed})
        spec = env.action_spec()
        flat = lambda ob: np.concatenate([np.ravel(np.asarray(v, np.float32)) for v in ob.values()])
        time_step = env.reset()
        obs = flat(time_step.observation)
        obs_size, action_size = obs.shape[0], spec.shape[0]

        if xla_options == "ours":  # the trainer's threefry layout (program.numerics), from the first draw on
            jax.config.update("jax_threefry_partitionable", False)
        learner = registry.make_learner(algo, hidden_sizes=(256, 256))
        key = jax.random.PRNGKey(seed)
        key, init_key = jax.random.split(key)
        state = learner.init(init_key, obs_size, action_size, learner.config)
        # "default": jit as the paper's code does; "ours": with the trainer's platform options and its
        # threefry layout (program.numerics).
        options = dict(program.platform_compiler_options(jax.devices()[0].platform)) if xla_options == "ours" else {}
        act = jax.jit(lambda s, o, k: learner.act(s, o, k, False, explore=False), compiler_options=options or None)
        # No donation: a fresh learner state shares buffers between leaves (targets = params).
        update = jax.jit(lambda s, b, k: learner.update(s, b, k)[0], compiler_options=options or None)

        capacity = warmup + steps + 1
        buf_obs = np.zeros((capacity, obs_size), np.float32)
        buf_next = np.zeros((capacity, obs_size), np.float32)
        buf_act = np.zeros((capacity, action_size), np.float32)
        buf_rew = np.zeros((capacity,), np.float32)
        buf_term = np.zeros((capacity,), np.float32)
        rng = np.random.default_rng(seed)
        size = 0

        def one_step(obs, state, key, size):
            key, act_key, upd_key = jax.random.split(key, 3)
            action = np.asarray(act(state, jnp.asarray(obs), act_key))
            time_step = env.step(np.clip(action, spec.minimum, spec.maximum))
            next_obs = flat(time_step.observation)
            buf_obs[size], buf_act[size], buf_rew[size], buf_next[size] = obs, action, time_step.reward, next_obs
            buf_term[size] = 0.0  # DMC never terminates; time limits bootstrap
            size += 1
            idx = rng.integers(0, size, batch_size)
            # "branch": the update index goes in, so that TD3's delayed actor step is skipped on
            # off-steps, as TD3's own code does; "select": computed every step and dropped.
            batch = Batch(obs=buf_obs[idx], action=buf_act[idx], reward=buf_rew[idx],
                          next_obs=buf_next[idx], terminated=buf_term[idx],
                          update_index=np.int32(size - 1) if delay == "branch" else None)
            state = update(state, jax.tree.map(jnp.asarray, batch), upd_key)
            if time_step.last():
                next_obs = flat(env.reset().observation)
            return next_obs, state, key, size

        for _ in range(warmup):
            obs, state, key, size = one_step(obs, state, key, size)
        jax.block_until_ready(state)
        barrier.wait()  # all processes start their timed steps together
        tick = time.perf_counter()
        for _ in range(steps):
            obs, state, key, size = one_step(obs, state, key, size)
        jax.block_until_ready(state)
        elapsed = time.perf_counter() - tick
        queue.put({"seed": seed, "steps": steps, "seconds": elapsed, "steps_per_s": steps / elapsed,
                   "device": str(jax.devices()[0])})
    except BaseException as e:  # noqa: BLE001 - report, and never leave the barrier hanging
        try:
            barrier.abort()
        except Exception:  # noqa: BLE001
            pass
        queue.put({"seed": seed, "error": f"{type(e).__name__}: {e}"})


def run_case(task: str, algo: str, procs: int, warmup: int, steps: int, batch_size: int,
             xla_options: str = "default", delay: str = "branch") -> dict:
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    workers = [ctx.Process(target=_worker,
                           args=(task, algo, seed, warmup, steps, batch_size, barrier, queue, xla_options, delay))
               for seed in range(procs)]
    tick = time.perf_counter()
    for w in workers:
        w.start()
    results = [queue.get() for _ in workers]
    for w in workers:
        w.join()
    wall = time.perf_counter() - tick
    ok = [r for r in results if "error" not in r]
    row = {"task": task, "algo": algo, "procs": procs, "warmup": warmup, "steps": steps,
           "batch_size": batch_size, "xla_options": xla_options, "delay": delay, "wall_s_total": wall,
           "per_process": results}
    if len(ok) == procs:
        per = [r["steps_per_s"] for r in ok]
        row.update(
            steps_per_s_per_process_median=sorted(per)[len(per) // 2],
            seed_steps_per_s=sum(per),
            ms_per_step_median=1e3 / sorted(per)[len(per) // 2],
            device=ok[0]["device"],
        )
    else:
        row["error"] = "; ".join(r["error"] for r in results if "error" in r)
    return row


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", nargs="+", default=["cheetah-run", "humanoid-run"])
    p.add_argument("--algo", default="boxd-td3")
    p.add_argument("--procs", nargs="+", type=int, default=[1, 10])
    p.add_argument("--warmup", type=int, default=50)
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--xla-options", nargs="+", choices=("default", "ours"), default=["default"],
                   help="jit as the paper's code does, or with boxd-mjx's platform compiler options; one row each")
    p.add_argument("--delay", choices=("branch", "select"), default="branch",
                   help="TD3's delayed actor step: skipped on off-steps (branch, as TD3's own code does) or "
                        "computed and dropped (select)")
    p.add_argument("--device-tag", default=None, help="file name tag (default: from the first worker's device)")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    date = datetime.date.today().isoformat()
    rows: list[dict] = []

    def write() -> dict:
        import importlib

        device = next((r.get("device") for r in rows if r.get("device")), "unknown")
        tag = args.device_tag or "".join(c if c.isalnum() else "-" for c in device).strip("-").lower()
        vers = {"python": platform.python_version()}
        for name in ("jax", "jaxlib", "mujoco", "dm_control", "numpy"):
            try:
                vers[name] = str(getattr(importlib.import_module(name), "__version__", "?"))
            except Exception:  # noqa: BLE001
                pass
        result = {"date": date, "device": device, "cpu_count": os.cpu_count(), "versions": vers,
                  "argv": list(sys.argv[1:] if argv is None else argv), "rows": rows,
                  "note": "one seed per process, dm_control stepped from Python, jitted act+update per step"}
        out = args.out or os.path.join(_ROOT, "benchmarks", "results", f"{date}_{tag}_paper_pipeline.json")
        os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
        with open(out, "w") as f:  # rewritten after every case: a killed run keeps what it measured
            json.dump(result, f, indent=2)
        result["path"] = out
        return result

    for task, xla_options in itertools.product(args.tasks, args.xla_options):
        for procs in args.procs:
            row = run_case(task, args.algo, procs, args.warmup, args.steps, args.batch_size, xla_options, args.delay)
            rows.append(row)
            if "error" in row:
                print(f"{task:<14} procs {procs:>3}  ERROR {row['error'][:200]}", flush=True)
            else:
                print(f"{task:<14} procs {procs:>3} xla {xla_options:<7}  {row['ms_per_step_median']:7.2f} ms/step/process  "
                      f"{row['seed_steps_per_s']:9.0f} seed-steps/s  ({row['device']})", flush=True)
            result = write()
    print(f"wrote {result['path']}")
    return result


if __name__ == "__main__":
    main()
