"""Orbax checkpoints of the whole training carry, for exact resume.

A checkpoint holds everything the next chunk reads: every seed's learner state, env state, replay
buffer and PRNG key, the shared step counter, and a JSON record of the run config. Restoring it and
running the remaining chunks is the same computation as never having stopped, so on the CPU a
resumed run ends bitwise equal to an uninterrupted one.

Arrays are written as host (numpy) arrays and restored as numpy arrays, so a checkpoint knows
nothing of devices or shardings: the trainer saves the real seeds only (`TrainProgram.host_state`)
and places a restored state with the current run's shardings (`TrainProgram.place_state`), so a run
written on 4 GPUs resumes on 1 and vice versa.

Orbax writes each step to a temporary directory and renames it into place when complete, so a run
killed mid-save leaves either the previous checkpoint or the new one, never half of one; leftover
temporary directories are removed when the manager opens. Saves are synchronous: the trainer donates
the carry to the next chunk, so the arrays must be on disk before that chunk starts. A save that
fails (a full disk) removes its temporary directory and raises `files.WriteError`; the checkpoints
before it are untouched (orbax prunes only after a save completes).

Each checkpoint's metadata records a hash of every array and one of the metadata itself (its
identity, shapes and `extra`), both checked on restore: a changed byte is named, not restored.
"""
from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
import shutil
import time
from typing import Any, Callable, Iterator, Mapping

import jax
import numpy as np
import orbax.checkpoint as ocp

from boxd_mjx.training import files, rundir
from boxd_mjx.training.files import array_hash

# 2: host arrays, real seeds only, and SeedState.seed (1: device arrays, no seed integers).
FORMAT_VERSION = 2
CHECKPOINT_DIR = "checkpoints"
# Leaves renamed since format 2 was written, older path -> now (the arrays are stored by position).
RENAMED_LEAVES = {".total_steps": ".schedule_horizon"}
# Leaves added since format 2 was written (path prefixes): a checkpoint without them restores them as
# zeros. The chunk's running sums: an older checkpoint's resumed chunk sums from the resume's step.
ADDED_LEAVES = (".seeds.chunk",)


class CheckpointError(RuntimeError):
    """A checkpoint is missing, incomplete, or was written by a different config."""


class CheckpointCorrupt(CheckpointError):
    """A checkpoint's files are unreadable, or an array differs from the hash recorded at save."""


def config_mismatches(saved: Mapping[str, Any], current: Mapping[str, Any]) -> list[str]:
    """`field: saved -> current` for every field that differs (fields only one side has count)."""
    lines = []
    for name in sorted(set(saved) | set(current)):
        old, new = saved.get(name, "<absent>"), current.get(name, "<absent>")
        if old != new:
            lines.append(f"{name}: {old!r} (checkpoint) vs {new!r} (now)")
    return lines


class Checkpointer:
    """Saves and restores the training carry under `run_dir/checkpoints/<step>/`.

    `identity` is the JSON-able record of everything that defines the computation (the config
    minus output paths); restore refuses a checkpoint whose identity differs. `upgrade` rewrites a
    stored identity as the current code writes it before the comparison (the config's own
    `upgrade`: older versions spelled some values otherwise).
    """

    def __init__(self, run_dir: str, identity: Mapping[str, Any], keep: int = 3, create: bool = True,
                 upgrade: Callable[[dict], dict] = dict):
        self.directory = os.path.abspath(os.path.join(run_dir, CHECKPOINT_DIR))
        # Orbax prunes and cleans up inside this directory: no link may lead it elsewhere.
        rundir.refuse_symlink(self.directory)
        if os.path.isdir(self.directory):
            for name in os.listdir(self.directory):
                rundir.refuse_symlink(os.path.join(self.directory, name))
        self.identity = dict(identity)
        self._upgrade = upgrade
        options = ocp.CheckpointManagerOptions(
            max_to_keep=keep,
            create=create,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=True,
        )
        self._manager = ocp.CheckpointManager(self.directory, options=options)

    # -- queries ---------------------------------------------------------------------------
    def steps(self) -> list[int]:
        """Completed checkpoints, oldest first (temporary, unfinished ones are never listed)."""
        self._manager.reload()  # read from disk: another process (or a resume) may have written more
        return sorted(self._manager.all_steps())

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    # -- save / restore --------------------------------------------------------------------
    def save(self, step: int, state: Any, extra: Mapping[str, Any] | None = None) -> None:
        """Writes `state` (a pytree of host or fully addressable device arrays) at `step` as host
        arrays, atomically; prunes to the last `keep`. WriteError if it cannot be written (nothing
        of it is left behind, and the earlier checkpoints are untouched)."""
        state = jax.tree_util.tree_map(np.asarray, state)
        stored = _storable(state)
        meta = {
            "format_version": FORMAT_VERSION,
            "step": int(step),
            "identity": self.identity,
            "leaves": leaf_signature(state),
            "hashes": {name: array_hash(x) for name, x in stored.items()},  # checked before a resume uses it
            "extra": dict(extra or {}),
        }
        meta["meta_hash"] = files.record_hash(meta)  # an edit of the record itself (identity, extra) is caught too
        try:
            with _orbax_quietly():
                self._manager.save(int(step), args=ocp.args.Composite(
                    state=ocp.args.StandardSave(stored), meta=ocp.args.JsonSave(meta)), force=True)
                self._manager.wait_until_finished()
        except Exception as error:  # orbax wraps the OS error in its own types
            self._discard_unfinished()
            raise files.WriteError(f"{self.directory}/{step}", _os_error(error)) from None

    def _discard_unfinished(self) -> None:
        """Removes the temporary directories of a save that failed (they may fill the disk)."""
        for name in os.listdir(self.directory):
            path = os.path.join(self.directory, name)
            if not name.isdigit() and os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path, ignore_errors=True)
        self._manager.reload()

    def read_meta(self, step: int) -> dict:
        """The metadata record of the checkpoint at `step`; CheckpointCorrupt if it is unreadable or
        differs from the hash recorded with it."""
        try:
            with _orbax_quietly():
                restored = self._manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))
        except Exception as error:  # orbax raises several types for missing/corrupt files
            raise CheckpointCorrupt(
                f"checkpoint {self.directory}/{step} is incomplete or unreadable ({type(error).__name__}: {error})"
            ) from error
        meta = restored["meta"]
        if not isinstance(meta, dict):
            raise CheckpointCorrupt(f"checkpoint {self.directory}/{step}: its metadata is not a record")
        recorded = meta.get("meta_hash")
        if recorded is not None and files.record_hash({k: v for k, v in meta.items() if k != "meta_hash"}) != recorded:
            raise CheckpointCorrupt(f"checkpoint {self.directory}/{step}: its metadata (identity, shapes, hashes or "
                                    "extra) does not match the hash recorded when it was saved (the file changed on disk)")
        return dict(meta)

    def check(self, abstract_state: Any, step: int | None = None) -> tuple[int, dict]:
        """Validates the checkpoint at `step` (default: the latest) against this run without reading
        its arrays: it exists and is complete, and it was written by the same config for a state
        shaped like `abstract_state`. Returns (step, meta); raises CheckpointError saying what is wrong.
        """
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no completed checkpoint in {self.directory}: nothing to resume")
        step = steps[-1] if step is None else int(step)
        if step not in steps:
            raise CheckpointError(f"no checkpoint for step {step} in {self.directory}; there are {steps}")
        meta = self.read_meta(step)
        if meta.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} has format {meta.get('format_version')}, "
                f"this code reads format {FORMAT_VERSION}"
            )
        mismatches = config_mismatches(self._upgrade(meta.get("identity", {})), self.identity)
        if mismatches:
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} was written by a different config:\n  "
                + "\n  ".join(mismatches)
            )
        saved_leaves = _saved_leaves(meta)
        want_leaves = leaf_signature(abstract_state)
        if saved_leaves != [leaf for leaf in want_leaves if leaf in saved_leaves or not _added(leaf[0])]:
            differ = [f"{w[0]}: {s[1:]} (checkpoint) vs {w[1:]} (now)"
                      for s, w in zip(saved_leaves, want_leaves) if s != w][:5]
            raise CheckpointError(
                f"checkpoint {self.directory}/{step} holds a differently shaped training state "
                f"({len(saved_leaves)} arrays saved, {len(want_leaves)} now): " + "; ".join(differ)
            )
        return step, meta

    def restore(self, abstract_state: Any, step: int | None = None) -> tuple[Any, int, dict]:
        """The state at `step` (default: the latest) as host numpy arrays, shaped like `abstract_state`
        (a pytree of `jax.ShapeDtypeStruct`s, e.g. from `jax.eval_shape`).

        Returns (state, step, extra). Raises CheckpointError with a specific message when there is
        no checkpoint, when it is incomplete, or when it was written by a different config."""
        step, meta = self.check(abstract_state, step)
        saved = _saved_leaves(meta)
        targets = {f"{i:05d}": np.empty(shape, dtype) for i, (_, shape, dtype) in enumerate(saved)
                   if int(np.prod(shape)) > 0}
        try:
            with _orbax_quietly():
                restored = self._manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(targets)))
        except Exception as error:
            raise CheckpointCorrupt(
                f"checkpoint {self.directory}/{step} is incomplete or unreadable "
                f"({type(error).__name__}: {error})"
            ) from error
        hashes = meta.get("hashes")
        if hashes is not None:  # checkpoints written before hashes were recorded restore unverified
            for name, x in restored["state"].items():
                if array_hash(x) != hashes.get(name):
                    path = next((p for i, (p, *_rest) in enumerate(meta["leaves"]) if f"{i:05d}" == name), name)
                    raise CheckpointCorrupt(f"checkpoint {self.directory}/{step}: array {path} does not match "
                                            "the hash recorded when it was saved (the file changed on disk)")
        return _unstorable(restored["state"], saved, abstract_state), step, dict(meta.get("extra", {}))

    def restore_verified(self, abstract_state: Any, strict: bool = False,
                         log: Callable[[str], None] = print) -> tuple[Any, int, dict]:
        """`restore` of the newest checkpoint whose arrays read back and match their hashes. A corrupt
        one is reported (which checkpoint, which array) and the next older one is tried, unless
        `strict`, which refuses instead. A config or shape mismatch is never skipped over."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no completed checkpoint in {self.directory}: nothing to resume")
        errors = []
        for step in reversed(steps):
            try:
                result = self.restore(abstract_state, step)
            except CheckpointCorrupt as error:
                errors.append(str(error))
                if strict:
                    raise CheckpointCorrupt(f"{error}; refusing to resume (--resume-strict; without it the "
                                            "newest older checkpoint that verifies is taken)") from None
                older = [s for s in steps if s < step]
                log(f"WARNING: {error}; " + (f"trying the checkpoint of step {older[-1]:,}" if older else
                                             "no older checkpoint is left"))
                continue
            if step != steps[-1]:
                log(f"resuming from the checkpoint of step {step:,}, the newest that verifies")
                self.set_aside([s for s in steps if s > step], log)
            return result
        raise CheckpointCorrupt(
            f"none of the {len(steps)} checkpoints in {self.directory} verifies, so nothing can resume:\n  "
            + "\n  ".join(errors) + f"\nTo train this run again from step 0, move {self.directory} aside and "
            "resume it again (a run without checkpoints starts over)")

    def set_aside(self, steps: list[int], log: Callable[[str], None], folder: str = "corrupt_checkpoints") -> None:
        """Moves checkpoints out of checkpoints/ (into `folder` beside it: corrupt ones, or those a
        resume continues before), so the resumed run can write those steps again; nothing is deleted."""
        aside = os.path.join(os.path.dirname(self.directory), folder)
        os.makedirs(rundir.refuse_symlink(aside), exist_ok=True)
        what = "corrupt checkpoint" if folder == "corrupt_checkpoints" else "checkpoint"
        for step in steps:
            target = os.path.join(aside, f"{step}-{time.strftime('%Y%m%d-%H%M%S')}")
            os.rename(os.path.join(self.directory, str(step)), target)
            log(f"moved the {what} of step {step:,} to {target}")
        self._manager.reload()

    def close(self) -> None:
        self._manager.close()


@contextlib.contextmanager
def _orbax_quietly() -> Iterator[None]:
    """An orbax save or restore whose failure is reported once, by its caller.

    Orbax runs its reads and writes on a fresh event loop and closes it as soon as one fails, while
    tensorstore still completes the others: each then calls back into the closed loop ("RuntimeError:
    Event loop is closed", one traceback per array). Here the loop is closed only after every task it
    started has ended. Orbax's worker threads also log each failure with a traceback; those records
    are held and dropped if the operation fails (its error is raised), re-emitted if it succeeds."""
    held: list[logging.LogRecord] = []
    absl_logger = logging.getLogger("absl")

    def hold(record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            held.append(record)
            return False
        return True

    previous = asyncio.get_event_loop_policy()
    asyncio.set_event_loop_policy(_DrainingPolicy())
    absl_logger.addFilter(hold)
    try:
        yield
    except BaseException:
        held.clear()
        raise
    finally:
        absl_logger.removeFilter(hold)
        asyncio.set_event_loop_policy(previous)
        for record in held:
            absl_logger.handle(record)


class _DrainingPolicy(asyncio.DefaultEventLoopPolicy):
    """Event loops whose `close` first lets the tasks still pending on them end."""

    def new_event_loop(self) -> asyncio.AbstractEventLoop:
        loop = super().new_event_loop()
        close = loop.close

        def drain_then_close() -> None:
            pending = [task for task in asyncio.all_tasks(loop) if not task.done()]
            if pending and not loop.is_running() and not loop.is_closed():
                loop.run_until_complete(asyncio.wait(pending, timeout=DRAIN_SECONDS))
            close()

        loop.close = drain_then_close
        return loop


DRAIN_SECONDS = 120.0  # at most this long for reads or writes still in flight when an operation failed


def _os_error(error: BaseException) -> OSError:
    """The OSError behind an orbax failure (its cause chain), or one made of its message."""
    seen = error
    while seen is not None:
        if isinstance(seen, OSError):
            return seen
        seen = seen.__cause__ or seen.__context__
    text = str(error)
    if "RESOURCE_EXHAUSTED" in text or "No space left" in text:
        return OSError(errno.ENOSPC, "no space")
    return OSError(errno.EIO, f"{type(error).__name__}: {text.splitlines()[0][:300] if text else ''}")


def completed_steps(run_dir: str) -> list[int]:
    """The steps of the completed checkpoints in `run_dir` (read from the directory names, without
    opening orbax), oldest first."""
    directory = os.path.join(run_dir, CHECKPOINT_DIR)
    if not os.path.isdir(directory):
        return []
    return sorted(int(name) for name in os.listdir(directory) if name.isdigit())


def leaf_signature(tree: Any) -> list[list]:
    """[path, shape, dtype] of every array leaf: what a restore must match."""
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [[jax.tree_util.keystr(path), list(x.shape), str(x.dtype)] for path, x in flat]


def _storable(tree: Any) -> dict[str, Any]:
    """The non-empty leaves by flat index (orbax refuses zero-size arrays, e.g. MJX's empty fields)."""
    leaves = jax.tree_util.tree_leaves(tree)
    return {f"{i:05d}": x for i, x in enumerate(leaves) if _size(x) > 0}


def _saved_leaves(meta: Mapping[str, Any]) -> list[list]:
    """The checkpoint's [path, shape, dtype] per leaf, in its order, under today's names."""
    return [[RENAMED_LEAVES.get(path, path), *rest] for path, *rest in meta.get("leaves") or []]


def _added(path: str) -> bool:
    return any(path == prefix or path.startswith(prefix + ".") or path.startswith(prefix + "[")
               for prefix in ADDED_LEAVES)


def _unstorable(stored: Mapping[str, Any], saved: list[list], abstract_state: Any) -> Any:
    """Rebuilds the pytree of `abstract_state` from `_storable` output (leaves by their index in
    `saved`, matched by path); empty leaves and those added since (`ADDED_LEAVES`) as zeros."""
    index = {path: i for i, (path, *_rest) in enumerate(saved)}
    flat, treedef = jax.tree_util.tree_flatten_with_path(abstract_state)
    rebuilt = []
    for path, x in flat:
        i = index.get(jax.tree_util.keystr(path))
        name = None if i is None else f"{i:05d}"
        rebuilt.append(np.asarray(stored[name]) if name in stored else np.zeros(x.shape, x.dtype))
    return jax.tree_util.tree_unflatten(treedef, rebuilt)


def _size(x: Any) -> int:
    size = 1
    for d in x.shape:
        size *= d
    return size
