"""The results fixture: four short CPU runs whose final state and eval.csv must not change.

`python tests/results_fixture.py [--fast]` (re)records them: tests/fixtures/results.npz holds every
leaf of each run's final learner state and replay buffer, tests/fixtures/results.json the step,
eval.csv, the leaves' hashes and the machine that recorded them (`recordings.machine`);
`--compare` compares a fresh run with the recording instead. `test_results_fixture.py` replays the
runs and compares them to the tolerances of tests/recordings.py. Each run is the real `train.py`
path (`trainer.run`, the real cartpole-balance env on its CPU backend), 2 seeds, 160 steps.

Why not bitwise: the recorded bits are the recording CPU's. XLA:CPU runs each batched matmul of the
networks (a dot with the vmapped seeds as batch dimension; the trainer compiles without YNNPACK
fusions) through Eigen's tensor contraction, and Eigen's GEMM kernel is replaced by oneDNN's
`dnnl_sgemm` (TensorFlow's custom contraction kernel, on unless
TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL=false). oneDNN chooses its JIT kernel from the CPU's ISA at
run time. Its AVX-512 kernel sums each output along K in one FMA chain; its AVX2 kernel sums
otherwise (for K = 32: two interleaved chains). The dots with few rows or columns come out
differently: those of the critics' 6 inputs (observation and action; e.g. 16x32 @ 32x6 and
32x16 @ 16x6, for random operands about one ulp of the output's scale, hundreds of ulps where a
sum cancels) and 2x5 @ 5x16 when acting. 16x16 @ 16x16 and XLA's own elementwise code (tanh, exp,
log) round alike. After the runs' 100 updates the learners' leaves differ by up to 3.3e-7 of their
scale, and eval.csv not at all.

Between an AVX-512 and an AVX2 machine, oneDNN's ISA alone decides it: ONEDNN_MAX_CPU_ISA=AVX2
gives the AVX-512 one the AVX2 one's bits (the recordings here were made so). XLA's
`--xla_cpu_max_isa=AVX2` changes nothing, since it caps only the code XLA generates through LLVM,
and nor does the thread count (`taskset -c 0`). Other settings move the bits as another CPU could:
XLA's own code without FMA (`--xla_cpu_max_isa=SSE4_2`), narrower vectors
(`--xla_cpu_prefer_vector_width=128`), Eigen's own kernel (as in a build without oneDNN), one thread
for Eigen (`--xla_cpu_multi_thread_eigen=false`). The largest of their differences, 4.8e-6 of a
leaf's scale, is what tests/recordings.py's tolerance rests on.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile

import recordings
import xla_codegen

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "results.json")
ARRAYS = os.path.join(os.path.dirname(__file__), "fixtures", "results.npz")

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

# The fast suite replays the runs compiled without LLVM optimisation (seconds, not a minute, per
# program); the slow suite replays them as train.py compiles them. Each has its own recording.
FAST_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}


def section(fast: bool) -> str:
    return "fast" if fast else "train_py"


def run_case(name: str, out: str, fast: bool, **overrides) -> dict:
    """One case trained in `out` (`overrides`: TrainConfig fields changed from the case's): every
    learner and buffer leaf ("learner..." / "buffer..." keypaths), the step, and eval.csv."""
    import functools

    from boxd_mjx.training import program, trainer
    from boxd_mjx.training.config import TrainConfig

    config = TrainConfig(**{**COMMON, **CASES[name], **overrides}, out=out, name=name)
    options = {**(FAST_COMPILER_OPTIONS if fast else {}), **xla_codegen.as_train_py()}  # compiled as recorded
    build = functools.partial(program.make_train, compiler_options=options) if options else None
    result = trainer.run(config, log=lambda _: None, build=build)
    state = result.host_state()
    with open(os.path.join(result.run_dir, "eval.csv")) as f:
        eval_csv = f.read()
    return {"arrays": {**recordings.flatten(state.seeds.learner, "learner"),
                       **recordings.flatten(state.seeds.buffer, "buffer")},
            "step": int(state.step), "eval_csv": eval_csv}


def load() -> dict:
    with open(FIXTURE) as f:
        return json.load(f)


def recorded_arrays(fast: bool, name: str) -> dict:
    return recordings.load_arrays(ARRAYS, f"{section(fast)}/{name}/")


def differences(got: dict, fast: bool, name: str, recording: dict | None = None):
    """(problems, leaf comparison) of a `run_case` result against the recording of `name`."""
    want = (recording or load())[section(fast)]["cases"][name]
    comparison = recordings.compare_leaves(got["arrays"], recorded_arrays(fast, name))
    problems = ([] if got["step"] == want["step"] else [f"step {got['step']}, recorded {want['step']}"])
    problems += recordings.compare_eval_csv(got["eval_csv"], want["eval_csv"]) + comparison.problems
    return problems, comparison


def main(argv: list[str]) -> None:
    fast = "--fast" in argv
    recording = load() if os.path.exists(FIXTURE) else {}
    with tempfile.TemporaryDirectory() as out:
        results = {name: run_case(name, out, fast) for name in CASES}
    if "--compare" in argv:
        for name, got in results.items():
            problems, comparison = differences(got, fast, name, recording)
            print(f"{name}: {len(problems)} differences beyond the tolerance; {comparison.bitwise} of "
                  f"{comparison.leaves} leaves bitwise equal; largest relative difference {comparison.largest:.1e}")
            for problem in problems[:8]:
                print(f"  {problem}")
        return
    import jax

    arrays = {}
    if os.path.exists(ARRAYS):  # the other section's arrays are kept
        arrays = {k: v for k, v in recordings.load_arrays(ARRAYS).items() if not k.startswith(f"{section(fast)}/")}
    for name, got in results.items():
        arrays.update({f"{section(fast)}/{name}/{leaf}": x for leaf, x in got["arrays"].items()})
    recording.update({"platform": jax.default_backend(), "common": {**COMMON, "hidden_sizes": list(COMMON["hidden_sizes"])},
                      section(fast): {"recorded_on": recordings.machine(), "cases": {
                          name: {"step": got["step"], "eval_csv": got["eval_csv"], "hashes": recordings.hashes(got["arrays"])}
                          for name, got in results.items()}}})
    recordings.save_arrays(ARRAYS, arrays)
    with open(FIXTURE, "w") as f:
        json.dump(recording, f, indent=1, sort_keys=True)
    print(f"wrote {FIXTURE} and {ARRAYS}")


if __name__ == "__main__":
    os.environ.setdefault("MUJOCO_GL", "disabled")  # as in conftest: nothing renders
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    main(sys.argv[1:])
