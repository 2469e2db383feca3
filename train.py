#!/usr/bin/env python3
"""Train an algorithm on a DeepMind Control task for many seeds at once, in one compiled program.

    python train.py                                  # boxd-td3 on cheetah-run, seeds 0-9
    python train.py --task hopper-hop --algo boxd-sac --seeds 0-9 --steps 3000000   # the paper
    python train.py --resume runs/cheetah-run_boxd-td3_20261214-101500              # continue a run
    python train.py --seeds 0-39 --devices 4         # seeds split over 4 GPUs (default: all of them)
    python train.py --config run.json --seeds 0-4    # settings from a file (JSON or YAML), flags override
    python train.py --help                           # every setting, the tasks and the algorithms

All the work is in `boxd_mjx.trainer.run`; this file only turns the command line into a
`boxd_mjx.config.TrainConfig` (with tyro) and reports where the outputs went.
Exit codes: 0 done, 2 a bad setting or an unusable run directory, 3 non-finite (every seed frozen,
or --nonfinite stop), 130 / 143 stopped by SIGINT / SIGTERM with a checkpoint.
"""
from __future__ import annotations

import json
import os
import sys
from typing import Optional, Sequence

PAPER_COMMAND = "python train.py --task TASK --algo ALGO --seeds 0-9 --steps 3000000"


def _description() -> str:
    import envs
    from boxd_mjx import build, learners
    from boxd_mjx.config import TrainConfig

    ported = envs.available_tasks()
    tasks = ", ".join(t if t in ported else f"{t} (not ported yet)" for t in envs.ALL_TASKS)
    defaults = {}  # a learner setting left out takes the algorithm's own default
    for algo in learners.ALL_LEARNERS:
        for field, setting in build.LEARNER_SETTINGS.items():
            value = learners.default_settings(algo).get(setting)
            if value is not None and build.applies(field, algo) and field not in ("boxd_n", "boxd_k"):
                defaults.setdefault(field, {}).setdefault(value, []).append(algo)
    # A value shared by every algorithm that has the setting is listed bare.
    listed = "; ".join(f"--{field.replace('_', '-')} " + ", ".join(
        str(value) if len(values) == 1 else f"{value} ({' '.join(by)})" for value, by in values.items())
        for field, values in defaults.items())
    batch = {algo: build.trainer_default(algo, "batch_size") for algo in learners.ALL_LEARNERS}
    listed += "; --batch-size " + ", ".join(
        f"{size}" + ("" if size == build.TRAINER_SETTINGS["batch_size"] else
                     f" ({' '.join(a for a, s in batch.items() if s == size)})") for size in sorted(set(batch.values()),
                                                                                     reverse=True))
    return (
        f"{TrainConfig.__doc__}\n\n"
        f"Tasks: {tasks}.\n"
        f"Algorithms: {', '.join(learners.ALL_LEARNERS)}.\n"
        f"Learner settings left unset (None) take the algorithm's own default: {listed}.\n"
        f"The paper's protocol: {PAPER_COMMAND} (10,000 random steps, eval every 10,000 steps, "
        "20 episodes, IQM over seeds). Outputs go to --out/<task>_<algo>_<time>/: config.json, "
        "eval.csv, train.csv, summary.json, curve.png, tb/, checkpoints/, policy/. "
        "--config FILE.json|yaml takes settings from a file (any run's config.json is one); flags override it."
    )


def _flag_value(argv: Sequence[str], flag: str) -> Optional[str]:
    """The value of `flag` in argv, if any (read before tyro, to take a config's values as defaults)."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def _without_flag(argv: Sequence[str], flag: str) -> list[str]:
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == flag:
            skip = True
        elif not arg.startswith(flag + "="):
            out.append(arg)
    return out


def load_config_file(path: str):
    """A TrainConfig from a JSON or YAML file of TrainConfig fields (any run's config.json is one).
    Fields it leaves out keep their defaults; `resume` is dropped (a config file starts a new run)."""
    from boxd_mjx.config import ConfigError, TrainConfig

    try:
        with open(path) as f:
            text = f.read()
    except OSError as error:
        raise ConfigError(f"--config {path!r}: cannot read it ({error.strerror})") from None
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as error:  # the parsers' own error types differ
        raise ConfigError(f"--config {path!r}: not valid {'YAML' if path.endswith(('.yaml', '.yml')) else 'JSON'} "
                          f"({error})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path!r}: must hold a mapping of settings, e.g. {{\"task\": \"hopper-hop\"}}")
    data.pop("resume", None)
    return TrainConfig.from_dict(data)


def parse_args(argv: Optional[Sequence[str]] = None):
    """TrainConfig from the command line. With --resume RUN_DIR, the run's config.json supplies the
    defaults (except --devices), so only flags that differ from it are reported as a mismatch."""
    import tyro

    from boxd_mjx.config import TrainConfig

    argv = list(sys.argv[1:] if argv is None else argv)
    default = TrainConfig()
    config_file = _flag_value(argv, "--config")
    if config_file is not None:  # the file's values become the defaults; flags still override them
        default = load_config_file(config_file)
        argv = _without_flag(argv, "--config")
    resume = _flag_value(argv, "--resume")
    if resume is not None:
        config_path = os.path.join(resume, "config.json")
        if os.path.exists(config_path):
            with open(config_path) as f:
                # The device count is the new machine's business: a run written on 4 GPUs resumes on all
                # the GPUs present unless --devices says otherwise.
                default = TrainConfig.from_dict(json.load(f)).replace(resume=resume, devices=None)
    description = _description() if any(a in ("-h", "--help") for a in argv) else TrainConfig.__doc__
    return tyro.cli(TrainConfig, args=argv, default=default, description=description)


COMPILE_CACHE_DIR = os.path.expanduser("~/.cache/boxd-mjx/jax")


def enable_compile_cache(directory: str = COMPILE_CACHE_DIR) -> None:
    """JAX's persistent compilation cache in `directory` (programs that call back to host physics
    are compiled every time: JAX does not cache them)."""
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # a cache the user chose wins
        jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def every_seed_frozen(summary: dict) -> bool:
    """True when every seed of a finished run went non-finite: nothing learned, so exit 3."""
    failed = summary.get("failed_seeds") or {}
    return bool(failed) and {str(s) for s in summary["seeds"]} <= set(failed)


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Training renders nothing: without this, dm_control tries GLFW and warns that no display exists.
    os.environ.setdefault("MUJOCO_GL", "disabled")
    from boxd_mjx import checkpoint, config, rundir, trainer

    argv = list(sys.argv[1:] if argv is None else argv)
    removed = config.removed_flag(argv)
    if removed:
        print(f"error: {removed}", file=sys.stderr)
        return 2
    try:
        cfg = parse_args(argv)
    except config.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if cfg.compile_cache:
        enable_compile_cache()
    try:
        result = trainer.run(cfg)
    except (config.ConfigError, checkpoint.CheckpointError, rundir.RunLockedError, rundir.UnsafePathError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except MemoryError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except trainer.NonFiniteError as error:
        print(f"error: {error}", file=sys.stderr)
        return 3
    except trainer.Interrupted as stopped:
        print(f"\n{stopped}", file=sys.stderr)
        return stopped.exit_code
    except KeyboardInterrupt:
        print("\ninterrupted at once: resume from the last checkpoint with --resume RUN_DIR (printed above)",
              file=sys.stderr)
        return 130
    if every_seed_frozen(result.summary):
        print(f"error: every seed went non-finite and was frozen ({result.summary['failed_seeds']}); the run's "
              f"outputs are in {os.path.abspath(result.run_dir)}", file=sys.stderr)
        return 3
    final = result.summary["final"]
    iqm = "n/a" if final["iqm"] is None else f"{final['iqm']:.1f} +- {final['iqm_std']:.1f}"
    print(f"final eval IQM over {len(result.summary['seeds'])} seeds at step {final['step']:,}: {iqm}")
    print(f"outputs: {os.path.abspath(result.run_dir)}")
    for name in ("config.json", "eval.csv", "train.csv", "summary.json", "curve.png", "policy/", "checkpoints/",
                 *(["tb/"] if cfg.tensorboard else [])):
        print(f"  {name}")
    print(f"resume with: python train.py --resume {result.run_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
