"""How the host loop paces a run: chunks between evaluations, pieces within them, stop signals.

A chunk runs from one evaluation to the next (`chunk_plan`); it is dispatched in pieces of about
`PIECE_SECONDS` each (`piece_length`, from the rates `Pace` measures), which refresh the progress bar
and bound how long a stop signal waits. The same compiled program runs every piece, so neither
plan changes results. `StopSignals` turns SIGINT / SIGTERM into a request the loop acts on.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable, Optional


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped the run: after writing a checkpoint of `step`, or, with `message`,
    at another moment (before training started, or at once); `at_once` for a second signal, which
    may leave work running on XLA's own threads."""

    def __init__(self, signum: int, step: Optional[int], run_dir: str, message: Optional[str] = None,
                 at_once: bool = False):
        name = signal.Signals(signum).name
        super().__init__(message or (f"stopped by {name} before training started" if step is None else
                                     f"interrupted by {name} at step {step:,}: a checkpoint of that step is in "
                                     f"{run_dir}; continue with: boxd-train --resume {run_dir}"))
        self.signum, self.step, self.run_dir, self.at_once = signum, step, run_dir, at_once

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # 130 for SIGINT, 143 for SIGTERM


class StopNow(KeyboardInterrupt):
    """A second SIGINT or SIGTERM: stop at once, wherever the run is."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """SIGINT and SIGTERM ask the run to stop at its next safe point: at the end of the running piece
    of training (the loop then writes a checkpoint of that step), or, before training starts, once
    compiling ends. A second signal stops at once. Handlers are installed only in the main thread
    (elsewhere signals cannot be caught) and restored after; a `StopSignals` installed over another
    (a command's own, then its run's) takes over the stop it recorded and its `exit_at_once`.

    The first signal only records itself. XLA checks for signals while it compiles, and an exception
    from the handler comes out of the compile while XLA goes on compiling on its own threads; a
    process torn down under them aborts (glibc's "corrupted size vs. prev_size", or "pure virtual
    method called"). An exception from a handler can also be swallowed, when the signal lands in a
    garbage-collector callback (JAX has one). So the second signal raises `StopNow` only for a caller
    in Python (a notebook); with `exit_at_once` (the command line) it writes `on_stop_now(signum)`,
    a line saying what is kept, and ends the process with os._exit, skipping Python's teardown."""

    def __init__(self, waiting_for: str = "the running piece", exit_at_once: bool = False):
        self.signum: Optional[int] = None
        self.waiting_for = waiting_for  # what a stop waits for, as the handler says it
        self.exit_at_once = exit_at_once
        self.on_stop_now: Callable[[int], str] = stopped_at_once  # what a stop at once says it kept
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
                outer = getattr(self._previous[signum], "__self__", None)
                if isinstance(outer, StopSignals):
                    self.exit_at_once = self.exit_at_once or outer.exit_at_once
                    self.signum = self.signum or outer.signum  # a stop it recorded still stands

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def _handle(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
            _write(f"\n{signal.Signals(signum).name}: stopping after {self.waiting_for} (again to stop at once)\n")
            return
        self.restore()  # the second one: stop now
        if not self.exit_at_once:
            raise StopNow(signum)
        try:
            message = self.on_stop_now(signum)
        except Exception as error:  # noqa: BLE001 - the process ends either way
            message = f"{stopped_at_once(signum)} ({type(error).__name__}: {error})"
        try:
            sys.stdout.flush()
        except Exception:  # noqa: BLE001 - the signal landed inside a write to stdout (not reentrant)
            pass
        _write(f"\n{message}\n")
        os._exit(128 + signum)

    def restore(self) -> None:
        """The handlers from before; a `StopSignals` among them takes over a stop recorded here, so
        that one more signal (while the command prints this stop) stops at once."""
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
            outer = getattr(handler, "__self__", None)
            if isinstance(outer, StopSignals) and outer.signum is None:
                outer.signum = self.signum
        self._previous = {}


def stopped_at_once(signum: int) -> str:
    return f"stopped by {signal.Signals(signum).name} at once"


def stopped_at_once_before_the_run(signum: int) -> str:
    return f"{stopped_at_once(signum)}, before the run started: nothing was written"


def _write(message: str) -> None:
    """To stderr with os.write, not print: a signal may land inside a print to stderr, whose buffer
    is not reentrant."""
    try:
        os.write(sys.stderr.fileno(), message.encode())
    except (OSError, ValueError, AttributeError):  # no stderr to write to (closed, or replaced by a test)
        pass


# Seconds of training per piece: the progress bar's refresh, and how soon a stop signal is acted on.
PIECE_SECONDS = 2.0
FIRST_PIECE_STEPS = 10  # before any rate is measured


def piece_length(pace: "Pace", start: int, end: int, max_steps: int) -> int:
    """Steps of the next piece from `start`: about PIECE_SECONDS at the measured rate of its phase,
    at most `max_steps` and never past `end`. Results do not depend on it."""
    rate = pace.rate("warmup" if start < pace.warmup else "update")
    steps = FIRST_PIECE_STEPS if rate is None else int(PIECE_SECONDS / max(rate, 1e-9))
    return max(1, min(steps, max_steps, end - start))


def chunk_plan(start: int, total: int, every: int) -> list[int]:
    """Chunk lengths from `start` to `total`, each ending on a multiple of `every` or at `total`.

    Resuming from any checkpoint (always at a chunk end) replays the very same chunk boundaries."""
    lengths, step = [], start
    while step < total:
        end = min((step // every + 1) * every, total)
        lengths.append(end - step)
        step = end
    return lengths


class Pace:
    """Seconds per step of warm-up and of updating, measured apart, and the ETA they give.

    The two phases can cost differently (warm-up acts uniformly at random), so each is timed on its
    own; a piece that straddles the end of warm-up is split with the warm-up rate already measured.
    Until a phase is measured, the other's rate stands in: the update runs during warm-up too (its
    result is selected away), so the first piece already gives an ETA."""

    def __init__(self, warmup: int, total: int, eval_every: int):
        self.warmup, self.total, self.eval_every = warmup, total, eval_every
        self.seconds = {"warmup": 0.0, "update": 0.0}
        self.steps = {"warmup": 0, "update": 0}
        self.eval_s: Optional[float] = None  # the last evaluation's duration

    def _split(self, start: int, length: int) -> tuple[int, int]:
        warm = int(min(max(self.warmup - start, 0), length))
        return warm, length - warm

    def rate(self, phase: str) -> Optional[float]:
        """Seconds per step of `phase` ('warmup' or 'update'), None before it was measured."""
        return self.seconds[phase] / self.steps[phase] if self.steps[phase] else None

    def add(self, start: int, length: int, seconds: float) -> None:
        warm, update = self._split(start, length)
        if not update:
            phase_s = {"warmup": seconds}
        elif not warm:
            phase_s = {"update": seconds}
        elif self.rate("warmup") is not None:
            warm_s = min(warm * self.rate("warmup"), seconds)
            phase_s = {"warmup": warm_s, "update": seconds - warm_s}
        else:
            return  # a straddling first piece: no rate to split it with, so it teaches nothing
        for phase, t in phase_s.items():
            self.seconds[phase] += t
            self.steps[phase] += warm if phase == "warmup" else update

    def eta(self, step: int, evals_done_at_step: bool = True) -> Optional[float]:
        """Seconds left from `step`: the remaining warm-up and updating steps at their own measured
        rates, plus one evaluation per remaining chunk end. None before any rate is measured."""
        warm, update = self._split(step, self.total - step)
        seconds = 0.0
        for phase, other, n in (("warmup", "update", warm), ("update", "warmup", update)):
            if n:
                rate = self.rate(phase) if self.rate(phase) is not None else self.rate(other)
                if rate is None:
                    return None
                seconds += n * rate
        evals = len(chunk_plan(step, self.total, self.eval_every)) + (0 if evals_done_at_step else 1)
        return seconds + evals * (self.eval_s or 0.0)

    def seed_steps_per_s(self, num_seeds: int) -> dict[str, Optional[float]]:
        """{'warmup': ..., 'update': ...} seed-steps/s, None where unmeasured."""
        rates = {phase: self.rate(phase) for phase in ("warmup", "update")}
        return {phase: num_seeds / rate if rate else None for phase, rate in rates.items()}


def format_duration(seconds: float) -> str:
    """'5 h 20 min', '12 min', '40 s': a duration as a person would say it."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    minutes = round(seconds / 60)
    if minutes < 60:
        return f"{minutes} min"
    hours, minutes = divmod(minutes, 60)
    return f"{hours} h {minutes} min" if minutes else f"{hours} h"
