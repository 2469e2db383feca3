"""Runs trainer jobs in a fresh process, for tests that need simulated devices.

`XLA_FLAGS=--xla_force_host_platform_device_count=N` only acts before JAX starts its CPU backend, and
a pytest worker has started it long before, with one device; so tests/test_sharding.py launches

    XLA_FLAGS=--xla_force_host_platform_device_count=N JAX_PLATFORMS=cpu python tests/sharding_worker.py JOBS.json

where JOBS.json is a list of {"config": {TrainConfig overrides of trainer_fakes.small_config},
"stop_at_step": int or null, "state": path or null, "hlo": path or null, "real_env": bool}. Each job is
a `trainer.run` on the PointEnv probe (jobs that differ only in output paths share one compiled
program), or with "real_env" on the task's own env; with
"state", the final state of the real seeds is written there as an .npz of its leaves in tree order;
with "hlo", the compiled training chunk's HLO text.
"""
from __future__ import annotations

import json
import os
import sys

import jax
import numpy as np

# The same persistent compile cache as the test session (conftest.py).
jax.config.update("jax_compilation_cache_dir", os.environ.get(
    "JAX_COMPILATION_CACHE_DIR", os.path.expanduser("~/.cache/boxd-mjx/jax")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # this checkout's package
import trainer_fakes as fakes  # noqa: E402  (tests/ is this script's directory)
from boxd_mjx.training import trainer  # noqa: E402


def save_leaves(path: str, tree) -> None:
    np.savez(path, *jax.tree_util.tree_leaves(tree))


def main(jobs_path: str) -> None:
    with open(jobs_path) as f:
        jobs = json.load(f)
    for job in jobs:
        overrides = dict(job["config"])
        out = overrides.pop("out")
        config = fakes.small_config(out, **overrides)
        # "real_env": the task's own env (e.g. a host-physics one), not the PointEnv probe
        build = trainer.make_train if job.get("real_env") else fakes.shared_program
        result = trainer.run(config, build=build, stop_at_step=job.get("stop_at_step"),
                             log=lambda line: print(line, flush=True))
        if job.get("state"):
            save_leaves(job["state"], result.host_state())
        if job.get("hlo"):
            with open(job["hlo"], "w") as f:
                f.write(result.program.compiled()[0].as_text())
    print(f"devices: {len(jax.devices())}")


if __name__ == "__main__":
    main(sys.argv[1])
