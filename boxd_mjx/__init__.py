"""BOXD on MJX: many seeds of an off-policy learner trained in one compiled JAX program.

    from boxd_mjx import TrainConfig, run
    result = run(TrainConfig(task="cartpole-balance", algo="boxd-td3", seeds="0-9"))
    print(result.run_dir, result.summary["final"]["iqm"])

Modules: `types` (the learner contract), `networks`, `td3`/`sac`/`redq`, `boxd`, `schedule`,
`learners` (the registry), `buffer` (on-device replay), `trainer` (the program and the host loop),
`evaluation` (protocol, IQM), `metrics` (the run directory's files), `checkpoint`, `rundir`
(lock, no symlinks), `config`, `policy` (exported actors), `evaluate` (dm_control scores), `render`,
`experiment` (task x algo runner), `plot` (the paper's figures), `bench` (throughput), `toy` (the
paper's Section 3 toy experiment).
The names below are imported on first use, so `import boxd_mjx.types` stays cheap.
"""
from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_EXPORTS = {
    "TrainConfig": "boxd_mjx.config",
    "ConfigError": "boxd_mjx.config",
    "validate": "boxd_mjx.config",
    "parse_seeds": "boxd_mjx.config",
    "make_train": "boxd_mjx.trainer",
    "run": "boxd_mjx.trainer",
    "TrainState": "boxd_mjx.trainer",
    "SeedState": "boxd_mjx.trainer",
    "TrainProgram": "boxd_mjx.trainer",
    "NonFiniteError": "boxd_mjx.trainer",
    "CheckpointError": "boxd_mjx.checkpoint",
    "ReplayBuffer": "boxd_mjx.buffer",
    "iqm": "boxd_mjx.evaluation",
    "iqm_std": "boxd_mjx.evaluation",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'boxd_mjx' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
