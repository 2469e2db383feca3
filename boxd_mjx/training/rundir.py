"""The run directory's safety rules: one process at a time, and no writes through symlinks.

- `RunLock(run_dir)` holds an exclusive `fcntl.flock` on `run_dir/.lock` from a run's start to its
  exit, with the holder's PID and host written in the file. A second process asking for it is
  refused at once (`RunLockedError`, naming that PID). The OS drops a flock when its process dies,
  so a lock left by a killed run is simply taken over, and the log says whose it was.
- `refuse_symlink(path)` raises `UnsafePathError` for a path that is a symbolic link: every file
  and directory a run writes or deletes is checked, so a link planted in a run directory cannot
  redirect a write or a deletion outside it. `refuse_links(run_dir)` checks the whole directory
  (its entries and those of its subdirectories: policy/, tb/, checkpoints/) when a run takes it,
  before anything is trained.
"""
from __future__ import annotations

import fcntl
import os
import socket
from typing import Optional

LOCK_FILE = ".lock"


class RunLockedError(RuntimeError):
    """Another live process holds the run directory."""


class UnsafePathError(RuntimeError):
    """A path the run would write or delete is a symbolic link."""


class RunDirError(RuntimeError):
    """The run directory cannot be used: its lock cannot be created (a read-only mount, ...)."""


def refuse_symlink(path: str) -> str:
    if os.path.islink(path):
        raise UnsafePathError(f"{path} is a symbolic link; a run never writes or deletes through one "
                              f"(it points to {os.readlink(path)!r})")
    return path


def refuse_links(run_dir: str) -> None:
    """UnsafePathError if any entry of `run_dir`, or of a directory in it, is a symbolic link. W&B's
    own folder is looked into no further: W&B makes links there itself (its latest run, its logs),
    and the run writes there only through W&B."""
    for name in sorted(os.listdir(run_dir)):
        path = refuse_symlink(os.path.join(run_dir, name))
        if os.path.isdir(path) and name != "wandb":
            for inner in sorted(os.listdir(path)):
                refuse_symlink(os.path.join(path, inner))


def _holder(text: str) -> dict:
    fields = dict(part.split("=", 1) for part in text.split() if "=" in part)
    return {"pid": fields.get("pid", "?"), "host": fields.get("host", "?")}


def _alive(pid: str) -> bool:
    try:
        os.kill(int(pid), 0)
    except (ValueError, ProcessLookupError):
        return False
    except PermissionError:
        return True
    return True


class RunLock:
    """An exclusive lock on a run directory, held until `release` (or the process's exit)."""

    def __init__(self, run_dir: str):
        self.path = refuse_symlink(os.path.join(run_dir, LOCK_FILE))
        self.previous: Optional[dict] = None  # the holder recorded in a lock taken over
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW, 0o644)
        except OSError as error:
            raise RunDirError(
                f"{run_dir} cannot be used: its lock {self.path} cannot be opened for writing "
                f"({error.strerror}). A run writes into its directory; copy it somewhere writable "
                "and resume the copy") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(os.pread(fd, 256, 0).decode(errors="replace"))
            os.close(fd)
            raise RunLockedError(
                f"{run_dir} is in use by process {holder['pid']} on {holder['host']}; wait for it to end "
                "(or stop it) before resuming or reusing this run directory"
            ) from None
        text = os.pread(fd, 256, 0).decode(errors="replace")
        if text.strip():
            self.previous = _holder(text)
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"pid={os.getpid()} host={socket.gethostname()}\n".encode(), 0)
        except OSError as error:  # a full disk: the holder cannot be recorded
            os.close(fd)
            raise RunDirError(f"{run_dir} cannot be used: writing its lock {self.path} failed ({error.strerror})") from None
        self._fd = fd

    def describe_previous(self) -> Optional[str]:
        """A line for the log when this lock was left by an earlier process, else None."""
        if self.previous is None:
            return None
        pid, host = self.previous["pid"], self.previous["host"]
        state = "no longer running" if host == socket.gethostname() and not _alive(pid) else "its lock was released"
        return f"took over the run directory's lock from process {pid} on {host} ({state})"

    def release(self) -> None:
        if self._fd is not None:
            os.ftruncate(self._fd, 0)
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None


def holder_of(run_dir: str) -> Optional[dict]:
    """The live holder of `run_dir`'s lock ({'pid', 'host'}), or None if nobody holds it."""
    path = os.path.join(run_dir, LOCK_FILE)
    if not os.path.isfile(path) or os.path.islink(path):
        return None
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except OSError as error:
        raise RunDirError(f"{run_dir}: its lock {path} cannot be read ({error.strerror})") from None
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = _holder(os.pread(fd, 256, 0).decode(errors="replace"))
        os.close(fd)
        return holder
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
    return None
