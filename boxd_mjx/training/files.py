"""Reading back and writing the files of a run directory: one checked path each way.

Every file a run (or a tool) reads back goes through `read_json`, `read_csv` or `read_config`.
A file that is cut off, garbage, or holds a value of the wrong kind is refused with `RunFileError`,
whose message names the file, the line and what to do; nothing is read silently wrong.

Every write goes through `write_bytes` / `write_json` (a fresh temporary name renamed into place),
`append_text` (one write of whole rows, taken back if it fails) or `make_dir`. A write that fails
(a full disk, a read-only mount) raises `WriteError`, an OSError that names the file and the cause,
and leaves the file as it was. None of them writes through a symbolic link (`rundir.refuse_symlink`).
"""
from __future__ import annotations

import csv
import errno
import hashlib
import io
import json
import os
import tempfile
from typing import Any, Callable, Mapping, Optional, Sequence

import numpy as np

from boxd_mjx.training import rundir


class RunFileError(ValueError):
    """A file read back is damaged: the message names the file, the line and what to do."""


class WriteError(OSError):
    """A file could not be written: the message names the file and the cause (e.g. a full disk)."""

    def __init__(self, path: str, error: OSError, detail: str = ""):
        full = error.errno in (errno.ENOSPC, errno.EDQUOT)
        cause = "the disk is full" if full else error.strerror or str(error)
        cause += f" ({detail})" if detail else ""
        super().__init__(error.errno, cause)
        self.path, self.cause = path, cause
        self.message = f"could not write {path}: {cause}"  # callers may add what is kept and what to do

    def __str__(self) -> str:
        return self.message


# --- reading ---------------------------------------------------------------------------------

def _line_of(text: str, needle: str) -> Optional[int]:
    """The 1-based line of `text` where `needle` first appears, or None."""
    at = text.find(needle)
    return None if at < 0 else text.count("\n", 0, at) + 1


def read_text(path: str, remedy: str) -> str:
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except UnicodeDecodeError as error:
        raise RunFileError(f"{path}: not a text file (byte {error.start} is not UTF-8); {remedy}") from None
    except OSError as error:
        raise RunFileError(f"{path}: cannot be read ({error.strerror}); {remedy}") from None


def read_json(path: str, remedy: str, kind: type = dict) -> Any:
    """The JSON value in `path`, which must be a `kind` (a mapping by default); RunFileError naming
    the line and column where it stops being JSON (a file cut off, garbage)."""
    text = read_text(path, remedy)
    if not text.strip():
        raise RunFileError(f"{path}: empty; {remedy}")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise RunFileError(f"{path} line {error.lineno} column {error.colno}: not valid JSON ({error.msg}); "
                           f"{remedy}") from None
    if not isinstance(data, kind):
        raise RunFileError(f"{path}: holds a JSON {type(data).__name__}, not a {kind.__name__}; {remedy}")
    return data


def read_config(path: str, remedy: str):
    """The `TrainConfig` in a config.json (or a --config JSON file): JSON, known fields, each of
    its type. RunFileError naming the line of a bad value."""
    from boxd_mjx.training.config import ConfigError, TrainConfig

    data = read_json(path, remedy)
    try:
        return TrainConfig.from_dict(data)
    except ConfigError as error:
        field = getattr(error, "field", None)
        line = _line_of(read_text(path, remedy), f'"{field}"') if field else None
        raise RunFileError(f"{path}{f' line {line}' if line else ''}: {error}; {remedy}") from None


def _number(text: str) -> float:
    """A CSV cell as the trainer writes numbers: an int or float literal, nan or inf."""
    if text.strip() != text:
        raise ValueError(text)
    return float(text)  # '-3', '1e-05', 'nan', 'inf'; '' and garbage raise ValueError


def read_csv(path: str, required: Sequence[str], remedy: str,
             parse: Callable[[str], Any] = _number) -> tuple[list[str], list[dict[str, Any]]]:
    """(columns, rows) of a CSV the trainer wrote, every cell parsed with `parse` (a number by
    default); `required` columns must be in its header. A missing file is ([], []). RunFileError
    names the line of a row that is cut off or garbage."""
    if not os.path.exists(path):
        return [], []
    text = read_text(path, remedy)
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        columns = next(reader)
    except StopIteration:
        return [], []
    missing = [c for c in required if c not in columns]
    if missing:
        raise RunFileError(f"{path} line 1: the header {columns} lacks the columns {missing}; {remedy}")
    if text and not text.endswith("\n"):
        last = text.count("\n") + 1
        raise RunFileError(f"{path} line {last}: cut off (no end of line): {text.rsplit(chr(10), 1)[-1]!r}; {remedy}")
    rows = []
    for cells in reader:
        line = reader.line_num
        if len(cells) != len(columns):
            raise RunFileError(f"{path} line {line}: {len(cells)} cells where the header has {len(columns)} "
                               f"({','.join(cells)[:80]!r}); {remedy}")
        try:
            rows.append({c: parse(v) for c, v in zip(columns, cells)})
        except ValueError:
            bad = next(f"{c}={v!r}" for c, v in zip(columns, cells) if not _parses(parse, v))
            raise RunFileError(f"{path} line {line}: {bad} is not a number; {remedy}") from None
    return columns, rows


def _parses(parse: Callable[[str], Any], value: str) -> bool:
    try:
        parse(value)
        return True
    except ValueError:
        return False


def array_hash(x: Any) -> str:
    """A content hash of an array's bytes (BLAKE2b, 16 bytes, hex), with its dtype and shape."""
    x = np.ascontiguousarray(x)
    digest = hashlib.blake2b(f"{x.dtype.str}{x.shape}".encode(), digest_size=16)
    digest.update(memoryview(x).cast("B"))
    return digest.hexdigest()


def record_hash(record: Mapping[str, Any]) -> str:
    """A content hash of a JSON-able record (its canonical JSON), e.g. a file's metadata."""
    text = json.dumps(record, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.blake2b(text.encode(), digest_size=16).hexdigest()


# --- writing ---------------------------------------------------------------------------------

def write_bytes(path: str, data: bytes) -> None:
    """Writes `data` atomically: to a fresh temporary file beside `path`, then renamed over it.
    A `path` that is a symbolic link is refused, so nothing is written outside the run directory.
    WriteError if it fails; `path` is then as it was."""
    rundir.refuse_symlink(path)
    tmp = None
    try:
        handle, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=".tmp",
                                       dir=os.path.dirname(path) or ".")
        os.fchmod(handle, 0o644)  # mkstemp's 0600 would hide the run's files from other users
        with os.fdopen(handle, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except OSError as error:
        _discard(tmp)
        raise WriteError(path, error) from None
    except BaseException:
        _discard(tmp)
        raise


def _discard(tmp: Optional[str]) -> None:
    if tmp is not None and os.path.lexists(tmp):
        os.unlink(tmp)


def write_json(path: str, data: Any) -> None:
    """Writes JSON atomically."""
    text = json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n"
    write_bytes(path, text.encode())


def _json_default(value):
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def append_text(path: str, text: str) -> None:
    """Appends `text` (whole rows) in one write. If it fails, the file is cut back to its length
    before, so a full disk never leaves half a row; WriteError."""
    rundir.refuse_symlink(path)
    data = text.encode()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW, 0o644)
    except OSError as error:
        raise WriteError(path, error) from None
    size = os.fstat(fd).st_size
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
    except OSError as error:
        os.ftruncate(fd, size)
        raise WriteError(path, error) from None
    finally:
        os.close(fd)


def make_dir(path: str, link_ok: bool = False) -> str:
    """Creates the directory `path` (and its parents) unless it exists; refuses one that is a
    symbolic link (a run directory's policy/, tb/) unless `link_ok` (a directory the user names).
    WriteError if it cannot be made."""
    if not link_ok:
        rundir.refuse_symlink(path)
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as error:
        raise WriteError(path, error) from None
    return path
