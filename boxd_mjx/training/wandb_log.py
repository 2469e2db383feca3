"""Weights & Biases logging of a run (`--wandb`): the scalars `metrics.RunLogger` fans out, as TensorBoard gets them.

    pip install wandb                  # or: pip install "boxd-mjx[wandb]"
    WANDB_MODE=offline boxd-train --wandb ...    # no network: files under RUN_DIR/wandb/, `wandb sync` later

Every process of a run is one W&B run, in the group named after the run directory: a resume starts a
new W&B run from its checkpoint's step (named "RUN (from step S)"), so no W&B run ever logs a step
twice, where TensorBoard purges the steps after the checkpoint instead. The project is WANDB_PROJECT
(default "boxd-mjx"), the entity WANDB_ENTITY; the W&B run's config is the run's settled config.
Each W&B run is its own object (`reinit="create_new"`), so several runs can log from one process.
"""
from __future__ import annotations

import importlib.util
import netrc
import os
import urllib.parse
from typing import Any, Mapping, Optional

DEFAULT_PROJECT = "boxd-mjx"
LOCAL_MODES = ("offline", "disabled", "dryrun")  # WANDB_MODE values that need no account


def problem() -> Optional[str]:
    """Why --wandb cannot work here (the package missing, or no credentials for an online run), or
    None. Checked when the config is settled, before anything compiles."""
    if importlib.util.find_spec("wandb") is None:
        return 'needs the wandb package: pip install wandb (or pip install "boxd-mjx[wandb]")'
    if os.environ.get("WANDB_MODE", "online") in LOCAL_MODES or os.environ.get("WANDB_API_KEY"):
        return None
    host = urllib.parse.urlparse(os.environ.get("WANDB_BASE_URL", "https://api.wandb.ai")).hostname
    try:
        if netrc.netrc(os.environ.get("NETRC")).authenticators(host):  # where `wandb login` keeps the key
            return None
    except (OSError, netrc.NetrcParseError):
        pass
    return (f"no W&B credentials for {host} (WANDB_API_KEY, or run `wandb login`); set WANDB_MODE=offline to log "
            "to RUN_DIR/wandb without a network and `wandb sync` it later")


class WandbLog:
    """One W&B run, opened at the first `write` (after a resume has said where it starts)."""

    def __init__(self, run_dir: str, config: Mapping[str, Any]):
        self.run_dir = os.path.abspath(run_dir)
        self.config = dict(config)
        self.start_step: Optional[int] = None
        self.run = None

    def purge_after(self, step: int) -> None:
        """A resume from `step`: this process's W&B run starts there."""
        self.start_step = int(step)

    def _open(self):
        if self.run is None:
            import wandb

            group = os.path.basename(self.run_dir)
            name = group if not self.start_step else f"{group} (from step {self.start_step:,})"
            self.run = wandb.init(
                project=os.environ.get("WANDB_PROJECT", DEFAULT_PROJECT), name=name, group=group,
                job_type="train", dir=self.run_dir, config=self.config, reinit="create_new",
                # the console stays ours (no stdout capture, no banner inside the progress bar)
                settings=wandb.Settings(console="off", quiet=True, disable_git=True, x_disable_stats=True))
        return self.run

    def write(self, step: int, scalars: Mapping[str, float]) -> None:
        self._open().log({tag: float(value) for tag, value in scalars.items()}, step=int(step))

    def close(self) -> None:
        if self.run is not None:
            self.run.finish()
            self.run = None
