"""Resuming a run: its config.json read once and upgraded, the request checked against it, settled.

A resume continues a run exactly, so every setting that defines the computation (`TrainConfig.identity`)
is the run's own. A request may change only how the run is driven (`config.NON_IDENTITY_FIELDS`:
where outputs go, progress, checkpoint cadence, the devices); one that changes anything else is
refused, naming each setting. The device count is the machine's business, never the run's: a run
written on 4 GPUs resumes on all the devices present unless the request names `devices`.

Which settings a request gives: a command line gives the flags it names (`given`); a `TrainConfig`
handed to `trainer.run` gives every setting it does not leave unset (`auto`, or None: the run's).
The checkpoint is verified against the same identity before anything compiles (`checkpoint`).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Collection, Optional

from boxd_mjx.training import build, files
from boxd_mjx.training.checkpoint import CHECKPOINT_DIR, CheckpointError, config_mismatches
from boxd_mjx.training.config import AUTO_FIELDS, ConfigError, TrainConfig
from boxd_mjx.training.metrics import CONFIG_FILE, SUMMARY_FILE


# What to do about a damaged config.json: the summary (rewritten at every evaluation) holds the settings too.
CONFIG_REMEDY = ("restore it: the \"config\" entry of the run's summary.json holds the same settings (give it "
                 "\"resume\": null)")


def read_run_config(run_dir: str, platform: Optional[str] = None) -> TrainConfig:
    """The settled config of the run in `run_dir`, from its config.json (upgraded, as this version
    writes it; settling changes nothing unless an older version wrote it). CheckpointError if there
    is no such run, RunFileError (naming the line) if its config.json is damaged."""
    path = os.path.join(run_dir, CONFIG_FILE)
    if not os.path.isdir(run_dir):
        raise CheckpointError(f"--resume {run_dir!r}: no such run directory")
    if not os.path.exists(path):
        raise CheckpointError(f"--resume {run_dir!r}: no {CONFIG_FILE} there, not a run directory")
    saved = files.read_config(path, CONFIG_REMEDY)
    return build.settle(saved.replace(resume=None, devices=None), platform)


def given_settings(config: TrainConfig) -> frozenset[str]:
    """The settings a `TrainConfig` request gives: all but those it leaves unset (`auto`, None)."""
    return frozenset(field.name for field in dataclasses.fields(config)
                     if getattr(config, field.name) is not None
                     and not (field.name in AUTO_FIELDS and getattr(config, field.name) == "auto"))


def settle(config: TrainConfig, given: Optional[Collection[str]] = None,
           platform: Optional[str] = None) -> TrainConfig:
    """The settled config that continues the run in `config.resume`: the run's config.json with the
    settings the request gives over it (`given`: the names a command line sets; None: those of
    `given_settings(config)`). ConfigError if one of them changes the computation."""
    run_dir = config.resume
    saved = read_run_config(run_dir, platform)
    given = given_settings(config) if given is None else frozenset(given) | {"resume"}
    changes: dict[str, Any] = {name: getattr(config, name) for name in given}
    settled = build.settle(saved.replace(**{**changes, "resume": run_dir,
                                            "devices": changes.get("devices")}), platform)
    mismatches = config_mismatches(saved.identity(), settled.identity())
    if mismatches:
        raise ConfigError(f"--resume {run_dir!r}: the config differs from the run's {CONFIG_FILE} "
                          "(drop these flags to resume as it was):\n  " + "\n  ".join(mismatches))
    return settled


def finished_summary(config: TrainConfig) -> Optional[dict]:
    """The summary of the run in `config.resume` if it has finished (its summary.json says so at its
    last step, and that step's checkpoint exists), so a resume has nothing to train; else None. It
    reads two files: nothing is built or compiled. A damaged summary.json is refused (files.RunFileError)."""
    path = os.path.join(config.resume, SUMMARY_FILE)
    if not os.path.exists(path):
        return None
    summary = files.read_json(path, "delete it (resuming the run writes it again), then resume again")
    final = os.path.join(config.resume, CHECKPOINT_DIR, str(config.steps))
    if (isinstance(summary, dict) and summary.get("status") == "finished" and summary.get("step") == config.steps
            and os.path.isdir(final)):
        return summary
    return None
