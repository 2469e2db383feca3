"""How the host loop paces a run: chunks between evaluations, pieces within them, stop signals.

A chunk runs from one evaluation to the next (`chunk_plan`); it is dispatched in pieces of about
`PIECE_SECONDS` each (`piece_length`, from the rates `Pace` measures), which refresh the progress bar
and bound how long a stop signal waits. The same compiled program runs every piece, so neither
plan changes results. `StopSignals` turns SIGINT / SIGTERM into a request the loop acts on;
`beside_bars` keeps log lines out of the progress bar's line.
"""
from __future__ import annotations

import signal
import sys
import threading
from typing import Callable, Optional

from tqdm import tqdm


class Interrupted(Exception):
    """SIGINT or SIGTERM stopped the run after writing a checkpoint of `step`."""

    def __init__(self, signum: int, step: int, run_dir: str, packed: bool = False):
        # A packed program's runs share their parent directory: the experiment's command resumes them.
        hint = ("run the same command again to continue its runs" if packed
                else f"continue with: boxd-train --resume {run_dir}")
        super().__init__(f"interrupted by {signal.Signals(signum).name} at step {step:,}: a checkpoint of that step "
                         f"is in {'every run of ' if packed else ''}{run_dir}; {hint}")
        self.signum, self.step, self.run_dir = signum, step, run_dir

    @property
    def exit_code(self) -> int:
        return 128 + self.signum  # 130 for SIGINT, 143 for SIGTERM


class StopSignals:
    """SIGINT and SIGTERM ask the host loop to stop at the end of the running piece (it then writes a
    checkpoint of that step). A second signal stops at once, as Python's default does. Handlers are
    installed only in the main thread (elsewhere signals cannot be caught) and restored after."""

    def __init__(self):
        self.signum: Optional[int] = None
        self._previous = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum else ""

    def _handle(self, signum, frame) -> None:
        if self.signum is not None:  # the second one: stop now
            self.restore()
            raise KeyboardInterrupt
        self.signum = signum
        with tqdm.external_write_mode(file=sys.stderr, nolock=True):  # on its own line, not in the bar's
            print(f"{signal.Signals(signum).name}: stopping after the running piece and writing a checkpoint "
                  "(again to stop at once)", file=sys.stderr, flush=True)

    def restore(self) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}


def beside_bars(log: Callable[[str], None]) -> Callable[[str], None]:
    """`log`, writing each line above the progress bars (cleared, then redrawn) instead of into one's line."""

    def write(message: str) -> None:
        with tqdm.external_write_mode():
            log(message)

    return write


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
