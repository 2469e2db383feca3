"""How the host loop paces a run: chunks between evaluations, pieces within them, stop signals.

A chunk runs from one evaluation to the next (`chunk_plan`); it is dispatched in pieces of about
`PIECE_SECONDS` each (`piece_length`, from the rates `Pace` measures), which refresh the progress bar
and bound how long a stop signal waits. The same compiled program runs every piece, so neither
plan changes results. `StopSignals` turns SIGINT / SIGTERM into a request the loop acts on;
`beside_bars` keeps log lines out of the progress bar's line.
"""
from __future__ import annotations

import os
import signal
import sys
import threading
from typing import Callable, Optional

from tqdm import tqdm


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped the run: after writing a checkpoint of `step`, or, with `message`,
    at another moment (before training started, or at once); `at_once` for a second signal, which
    may leave work running on XLA's own threads."""

    def __init__(self, signum: int, step: Optional[int], run_dir: str, message: Optional[str] = None,
                 at_once: bool = False, packed: bool = False):
        name = signal.Signals(signum).name
        # A packed program's runs share their parent directory: the experiment's command resumes them.
        hint = ("run the same command again to continue its runs" if packed
                else f"continue with: boxd-train --resume {run_dir}")
        super().__init__(message or (f"stopped by {name} before training started" if step is None else
                                     f"interrupted by {name} at step {step:,}: a checkpoint of that step is in "
                                     f"{'every run of ' if packed else ''}{run_dir}; {hint}"))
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


def beside_bars(log: Callable[[str], None]) -> Callable[[str], None]:
    """`log`, writing each line above the progress bars (cleared, then redrawn) instead of into one's line."""

    def write(message: str) -> None:
        with tqdm.external_write_mode():
            log(message)

    return write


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
MIN_TIMED_SECONDS = PIECE_SECONDS / 2  # at least half a piece: it times the steps more than their dispatch


def piece_length(pace: "Pace", start: int, end: int, max_steps: int) -> int:
    """Steps of the next piece from `start`: about PIECE_SECONDS at the measured rate of its phase,
    at most `max_steps`, never past `end`, and never across the end of warm-up, so every piece
    times one phase. (A piece straddling it charged the timing noise of its warm-up part to its
    few updating steps: an ETA several times too long until later pieces diluted it.) Results do
    not depend on it."""
    warmup = start < pace.warmup
    rate = pace.stand_in_rate("warmup" if warmup else "update")
    steps = FIRST_PIECE_STEPS if rate is None else int(PIECE_SECONDS / max(rate, 1e-9))
    return max(1, min(steps, max_steps, (min(end, pace.warmup) if warmup else end) - start))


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
    own; a piece that straddles the end of warm-up is split with the warm-up rate already measured
    (`piece_length` never makes one). A piece shorter than MIN_TIMED_SECONDS times mostly its
    dispatch and the machine's other load, so a phase's rate comes from its longer pieces once it
    has one, and no ETA is given before one is timed, or a chunk's end (`settled`). Until a phase
    is measured, the other's rate stands in: the update runs during warm-up too (its result is
    selected away)."""

    def __init__(self, warmup: int, total: int, eval_every: int):
        self.warmup, self.total, self.eval_every = warmup, total, eval_every
        # phase -> [seconds, steps] of all its timed pieces, and of those at least MIN_TIMED_SECONDS long
        self.timed = {phase: {"all": [0.0, 0], "long": [0.0, 0]} for phase in ("warmup", "update")}
        self.chunk_timed = False  # whether a timed piece ended a chunk (the chunk's time is then whole)
        self.eval_s: Optional[float] = None  # the last evaluation's duration

    def _split(self, start: int, length: int) -> tuple[int, int]:
        warm = int(min(max(self.warmup - start, 0), length))
        return warm, length - warm

    def _rate(self, phase: str, kind: str) -> Optional[float]:
        seconds, steps = self.timed[phase][kind]
        return seconds / steps if steps else None

    def rate(self, phase: str) -> Optional[float]:
        """Seconds per step of `phase` ('warmup' or 'update'): of its long pieces where it has any,
        else of all; None before it was measured."""
        long = self._rate(phase, "long")
        return long if long is not None else self._rate(phase, "all")

    def stand_in_rate(self, phase: str) -> Optional[float]:
        """`phase`'s rate, or the best one standing in for it: its long pieces', the other phase's
        long pieces', then its short pieces', then the other's."""
        other = "update" if phase == "warmup" else "warmup"
        for name, kind in ((phase, "long"), (other, "long"), (phase, "all"), (other, "all")):
            if self._rate(name, kind) is not None:
                return self._rate(name, kind)
        return None

    @property
    def settled(self) -> bool:
        """Whether the rates are worth showing: a piece long enough to time was timed, or a chunk's end."""
        return self.chunk_timed or any(kinds["long"][1] for kinds in self.timed.values())

    def add(self, start: int, length: int, seconds: float) -> None:
        end = start + length
        self.chunk_timed = self.chunk_timed or end % self.eval_every == 0 or end == self.total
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
        kinds = ("all", "long") if seconds >= MIN_TIMED_SECONDS else ("all",)
        for phase, t in phase_s.items():
            for kind in kinds:
                self.timed[phase][kind][0] += t
                self.timed[phase][kind][1] += warm if phase == "warmup" else update

    def eta(self, step: int, evals_done_at_step: bool = True) -> Optional[float]:
        """Seconds left from `step`: the remaining warm-up and updating steps at their own measured
        rates, plus one evaluation per remaining chunk end. None before any rate is measured."""
        warm, update = self._split(step, self.total - step)
        seconds = 0.0
        for phase, n in (("warmup", warm), ("update", update)):
            if n:
                rate = self.stand_in_rate(phase)
                if rate is None:
                    return None
                seconds += n * rate
        return seconds + self.evals_left(step, evals_done_at_step) * (self.eval_s or 0.0)

    def evals_left(self, step: int, evals_done_at_step: bool = True) -> int:
        """Evaluations still to run from `step`: one per chunk end after it, and `step`'s own where
        it is a chunk end whose evaluation has not run yet."""
        at_chunk_end = step > 0 and (step % self.eval_every == 0 or step == self.total)
        return len(chunk_plan(step, self.total, self.eval_every)) + (at_chunk_end and not evals_done_at_step)

    def eta_text(self, step: int, evals_done_at_step: bool = True, fmt=None) -> Optional[str]:
        """The ETA as text (`fmt`: seconds -> text, default `format_duration`), None while unknown or
        not `settled`; before any evaluation is timed, the evaluations left are named beside it
        rather than guessed."""
        seconds = self.eta(step, evals_done_at_step)
        if seconds is None or not self.settled:
            return None
        text = (fmt or format_duration)(seconds)
        evals = self.evals_left(step, evals_done_at_step)
        return text if self.eval_s is not None or not evals else f"{text} + {evals} eval{'s' * (evals > 1)}"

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
