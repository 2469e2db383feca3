"""The bitwise results fixture: four short CPU runs whose final state and eval.csv must never change.

`python tests/results_fixture.py [--fast]` (re)records tests/fixtures/results.json;
`test_results_fixture.py` replays the runs and compares. Each run is the real `train.py` path
(`trainer.run`, the real cartpole-balance env on its CPU backend), 2 seeds, 160 steps. The recording
was made before the trainer's redesign, with the step gated by select (the `--gating` value kept when
the flag was removed); the conditional gating gave the same eval.csv but other final parameters.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile

import jax
import numpy as np

import xla_codegen

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "results.json")

# Short runs crossing warm-up, two evaluations and a checkpoint; small networks and batches.
COMMON = dict(task="cartpole-balance", seeds="0-1", steps=160, warmup=60, eval_every=80, checkpoint_every=160,
              buffer_size=500, batch_size=16, hidden_sizes=(16, 16), eval_episodes=2, episode_length=50,
              eval_horizon=50, progress=False)
CASES = {
    "boxd-td3-fused": dict(algo="boxd-td3", boxd_fuse="on"),
    "boxd-td3-unfused": dict(algo="boxd-td3", boxd_fuse="off"),
    "sac": dict(algo="sac"),
    "redq": dict(algo="redq", redq_critics=4),
}


def leaf_hashes(tree) -> dict[str, str]:
    """keypath -> BLAKE2b of the leaf's dtype, shape and bytes."""
    from boxd_mjx.training.checkpoint import array_hash

    flat, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    return {jax.tree_util.keystr(path): array_hash(np.asarray(x)) for path, x in flat}


# The fast suite replays the runs compiled without LLVM optimisation (seconds, not a minute, per
# program); the slow suite replays them as train.py compiles them. Each has its own recording.
FAST_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def run_case(name: str, out: str, fast: bool) -> dict:
    """One case trained in `out`: hashes of every learner and buffer leaf, the step, and eval.csv."""
    import functools

    from boxd_mjx.training import program, trainer
    from boxd_mjx.training.config import TrainConfig

    config = TrainConfig(**COMMON, **CASES[name], out=out, name=name)
    options = {**(FAST_COMPILER_OPTIONS if fast else {}), **xla_codegen.as_train_py()}  # compiled as recorded
    build = functools.partial(program.make_train, compiler_options=options) if options else None
    result = trainer.run(config, log=lambda _: None, build=build)
    state = result.host_state()
    with open(os.path.join(result.run_dir, "eval.csv")) as f:
        eval_csv = f.read()
    return {"learner": leaf_hashes(state.seeds.learner), "buffer": leaf_hashes(state.seeds.buffer),
            "step": int(state.step), "eval_csv": eval_csv}


def main(argv: list[str]) -> None:
    fast = "--fast" in argv
    section = "fast" if fast else "train_py"
    with tempfile.TemporaryDirectory() as out:
        results = {name: run_case(name, out, fast) for name in CASES}
    recording = {}
    if os.path.exists(FIXTURE):
        with open(FIXTURE) as f:
            recording = json.load(f)
    if "--compare" in argv:
        recorded = recording[section]
        for name in CASES:
            same = {part: results[name][part] == recorded[name][part] for part in ("learner", "buffer", "eval_csv")}
            print(name, same)
        return
    recording.update({"platform": jax.default_backend(), "jax": jax.__version__,
                      "common": {**COMMON, "hidden_sizes": list(COMMON["hidden_sizes"])}, section: results})
    with open(FIXTURE, "w") as f:
        json.dump(recording, f, indent=1, sort_keys=True)
    print(f"wrote {FIXTURE}")


if __name__ == "__main__":
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main(sys.argv[1:])
