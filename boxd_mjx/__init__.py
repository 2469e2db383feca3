"""BOXD on MJX: many seeds of an off-policy learner trained in one compiled JAX program.

    from boxd_mjx import TrainConfig, run
    result = run(TrainConfig(task="cartpole-balance", algo="boxd-td3", seeds="0-9"))
    print(result.run_dir, result.summary["final"]["iqm"])

Three subpackages, each standing on the one before: `agents` (the learners, their networks and the
registry that builds them by name), `training` (from a TrainConfig to a finished run directory:
settling the config, the compiled program, the host loop, checkpoints, logs) and `tools` (the
commands: train, experiment, rescore, render, plot). docs/architecture.md walks through them.
The names below are imported on first use, so `import boxd_mjx` stays cheap.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "TrainConfig": "boxd_mjx.training.config",
    "ConfigError": "boxd_mjx.training.config",
    "parse_seeds": "boxd_mjx.training.config",
    "settle": "boxd_mjx.training.build",
    "Parts": "boxd_mjx.training.build",
    "make_train": "boxd_mjx.training.program",
    "TrainProgram": "boxd_mjx.training.program",
    "TrainState": "boxd_mjx.training.state",
    "SeedState": "boxd_mjx.training.state",
    "run": "boxd_mjx.training.trainer",
    "NonFiniteError": "boxd_mjx.training.trainer",
    "CheckpointError": "boxd_mjx.training.checkpoint",
    "make_learner": "boxd_mjx.agents.registry",
    "ReplayBuffer": "boxd_mjx.training.buffer",
    "iqm": "boxd_mjx.training.scoring",
    "iqm_std": "boxd_mjx.training.scoring",
    "read_scalars": "boxd_mjx.training.tensorboard",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'boxd_mjx' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
