"""The host loop: `run(config)` trains a config end to end in a run directory.

    config  -> resume.settle      a resume: the run's config.json with the request's changes, checked
            -> build.build        settled (checked, defaults filled), env / learner / schedule / layout made
            -> program.make_train the compiled chunk, init and evaluation
            -> HostLoop           per chunk of eval_every steps: train it in pieces, report non-finite
                                  seeds, evaluate, export the policy, log, checkpoint

A run directory holds config.json (the settled config), eval.csv, train.csv, summary.json,
curve.png, policy/ and checkpoints/ (`metrics`); a goal task's (the PointMazes') also record each
seed's success rate. A resume (`--resume DIR`) takes the run's config for every setting the request
does not give and refuses a conflicting one (`resume`), verifies the newest checkpoint before
compiling (falling back to an older one unless `resume_strict`) and replays the same chunk
boundaries, so it ends bitwise equal to an uninterrupted run. SIGINT or SIGTERM stops after the
running piece with a checkpoint of that exact step (`pacing.Interrupted`).
"""
from __future__ import annotations

import collections
import dataclasses
import datetime
import os
import platform as platform_lib
import signal
import sys
import time
from typing import Any, Callable, Collection, Optional, Sequence

import jax
import numpy as np
from tqdm import tqdm

from boxd_mjx.training import build as build_lib
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training import checkpoint as checkpoint_lib
from boxd_mjx.training import config as config_lib
from boxd_mjx.training import files
from boxd_mjx.training import metrics as metrics_lib
from boxd_mjx.training import pack as pack_lib
from boxd_mjx.training import policy as policy_lib
from boxd_mjx.training import resume as resume_lib
from boxd_mjx.training import rundir as rundir_lib
from boxd_mjx.training import scoring
from boxd_mjx.training import sharding as sharding_lib
from boxd_mjx.training.config import TrainConfig
from boxd_mjx.training.pacing import (Interrupted, Pace, StopNow, StopSignals, beside_bars, chunk_plan,
                                      format_duration, piece_length, stopped_at_once_before_the_run)
from boxd_mjx.training.program import TrainProgram, make_train
from boxd_mjx.training.state import NONFINITE_REASONS, ChunkStats, TrainState

__all__ = ["Interrupted", "NonFiniteError", "RunResult", "chunk_plan", "make_train", "run", "run_pack"]


class NonFiniteError(RuntimeError):
    """With nonfinite="stop": a seed went non-finite; the run ended with its last good checkpoint kept."""


@dataclasses.dataclass
class RunResult:
    run_dir: str
    summary: dict
    state: Optional[TrainState]  # the final training state on the devices, padding included (None if not kept)
    program: Optional[TrainProgram] = None

    def host_state(self) -> TrainState:
        """The final state as host arrays of the real seeds only (as a checkpoint holds it)."""
        return self.program.host_state(self.state)


def run(config: TrainConfig, *, given: Optional[Collection[str]] = None, stop_at_step: Optional[int] = None,
        program: Optional[TrainProgram] = None, build: Optional[Callable[[TrainConfig], TrainProgram]] = None,
        log: Callable[[str], None] = print, keep_state: bool = True) -> RunResult:
    """Trains `config` end to end in a run directory (see the module docstring).

    With `config.resume`, the rest of that run: `given` names the settings the request sets (a
    command line's flags; default: every one `config` does not leave unset), the run's config.json
    the others (`resume.settle`). `stop_at_step` ends the loop after the chunk reaching that step, as
    if the process were killed there right after its checkpoint (tests use it). `program` injects a
    prebuilt program, `build` a function making one from the settled config."""
    requested, resuming = config, config.resume is not None
    stop = StopSignals(waiting_for="set-up, before training starts")  # from the start: no signal lands inside a compile
    stop.on_stop_now = stopped_at_once_before_the_run
    try:
        if resuming:
            config = resume_lib.settle(config, given)
            finished = resume_lib.finished_summary(config)
            if finished is not None:  # nothing to train: said before anything is built or compiled
                iqm = (finished.get("final") or {}).get("iqm")
                log(f"{config.resume} finished at step {config.steps:,}"
                    + (f" (final eval IQM {iqm:.1f})" if iqm is not None else "") + ": nothing left to train")
                return RunResult(run_dir=config.resume, summary=finished, state=None)
        parts = None
        if program is None and build is None:
            parts = build_lib.build(config)  # every check before anything is made or compiled
            config = parts.config
        else:
            config = build_lib.settle(config)
        if stop.requested:
            raise Interrupted(stop.signum, None, "", f"stopped by {stop.name} before the run started: nothing was written")
        run_dir = config.resume if resuming else prepare_run_dir(config)
        lock = rundir_lib.RunLock(run_dir)  # one process per run directory, from here to the exit
        stop.on_stop_now = lambda signum: str(_stopped(StopNow(signum), run_dir, _clear(run_dir, resuming)))
        try:
            if lock.describe_previous():
                log(lock.describe_previous())
            rundir_lib.refuse_links(run_dir)  # before anything is written or trained
            _log_settled(requested, config, resuming=resuming, log=log)
            if program is None:
                program = build(config) if build is not None else make_train(parts)
            return _train(program, config, run_dir, resuming, stop=stop, stop_at_step=stop_at_step, log=log,
                          keep_state=keep_state)
        except BaseException as error:
            removed = _clear(run_dir, resuming)
            if isinstance(error, KeyboardInterrupt) or (isinstance(error, Interrupted) and error.step is None):
                raise _stopped(error, run_dir, removed) from None
            if isinstance(error, files.WriteError) and removed:
                error.message += f"; nothing was kept, so {run_dir} was removed"
            raise
        finally:
            lock.release()
    except StopNow as error:  # the second signal, before the run directory was made
        raise Interrupted(error.signum, None, "", stopped_at_once_before_the_run(error.signum), at_once=True) from None
    finally:
        stop.restore()


def _clear(run_dir: str, resuming: bool) -> bool:
    """Removes a fresh run's directory that holds nothing yet (a stop or failure before its first
    evaluation); whether it did."""
    if resuming or not _nothing_to_keep(run_dir):
        return False
    try:
        _remove_run_dir(run_dir)
    except OSError:  # a file appeared as it was removed (a stop at once, in a write): --resume starts it over
        return False
    return True


def _nothing_to_keep(run_dir: str) -> bool:
    """No evaluation logged and no checkpoint written: a fresh run's directory holds nothing yet."""
    return not os.path.exists(os.path.join(run_dir, metrics_lib.EVAL_FILE)) and not checkpoint_lib.completed_steps(run_dir)


def _stopped(error: BaseException, run_dir: str, removed: bool) -> Interrupted:
    """The `Interrupted` of a stop that wrote no checkpoint of its own: before training started (the
    first signal came while compiling), or at once (a second signal), saying what was kept."""
    at_once = isinstance(error, KeyboardInterrupt)
    signum = getattr(error, "signum", signal.SIGINT)
    name = signal.Signals(signum).name
    when = "at once" if at_once else "before training started"
    steps = [] if removed else checkpoint_lib.completed_steps(run_dir)
    if removed:
        text = (f"stopped by {name} {when}, before the first checkpoint: nothing to keep, so {run_dir} was removed; "
                "run the same command again to start over")
    elif steps:
        text = (f"stopped by {name} {when}: the last checkpoint, of step {steps[-1]:,}, is in {run_dir}; "
                f"continue with: boxd-train --resume {run_dir}")
    else:
        text = (f"stopped by {name} {when}, before the first checkpoint: boxd-train --resume {run_dir} "
                "starts it over from step 0")
    return Interrupted(signum, steps[-1] if steps else None, run_dir, text, at_once=at_once)


def run_pack(configs: Sequence[TrainConfig], *, stop_at_step: Optional[int] = None, log: Callable[[str], None] = print,
             compiler_options: Optional[dict] = None, raw_env: Any = None) -> list[RunResult]:
    """Trains several runs as rows of one compiled program (`pack`), each in its own run directory,
    as `run` would train it alone: a config names a new directory (out, name) or resumes one (resume,
    with the run's config.json as `run` takes it). The runs must share a program (`pack.plan`); a
    resume continues them from the newest step they all have. `raw_env` as for `pack.build_pack`."""
    stop = StopSignals(waiting_for="set-up, before training starts")  # as `run`: no signal lands inside a compile
    stop.on_stop_now = stopped_at_once_before_the_run
    dirs, resuming, locks = [], [], []
    clear_all = lambda: [_clear(d, r) for d, r in zip(dirs, resuming)]  # the directories this call made
    try:
        settled = [resume_lib.settle(c) if c.resume is not None else build_lib.settle(c) for c in configs]
        program = pack_lib.make_packed_train(pack_lib.build_pack(settled, raw_env=raw_env), compiler_options)
        if stop.requested:
            raise Interrupted(stop.signum, None, "", f"stopped by {stop.name} before the runs started: nothing was written")
        stop.on_stop_now = lambda signum: str(_stopped_pack(StopNow(signum), dirs, clear_all()))
        for config in settled:
            resuming.append(config.resume is not None)
            dirs.append(config.resume if resuming[-1] else prepare_run_dir(config))
            locks.append(rundir_lib.RunLock(dirs[-1]))  # one process per run directory, from here to the exit
            if locks[-1].describe_previous():
                log(locks[-1].describe_previous())
            rundir_lib.refuse_links(dirs[-1])
        loop = HostLoop.open(program, [RunSpec(c, d, r) for c, d, r in zip(settled, dirs, resuming)], log)
        loop.stop, stop.waiting_for = stop, "the running piece"
        if stop.requested:  # a signal while compiling: nothing trained, nothing to checkpoint
            loop.close()
            raise Interrupted(stop.signum, None, "")
        try:
            loop.run(stop_at_step)
            summaries = loop.write_summaries()
        except files.WriteError as error:
            raise loop.fail(error) from None
    except StopNow as error:
        raise _stopped_pack(error, dirs, clear_all()) from None
    except BaseException as error:
        removed = clear_all()
        if isinstance(error, KeyboardInterrupt) or (isinstance(error, Interrupted) and error.step is None):
            raise _stopped_pack(error, dirs, removed) from None
        raise
    finally:
        for lock in locks:
            lock.release()
        stop.restore()
    return [RunResult(run_dir=d, summary=s, state=None, program=program) for d, s in zip(dirs, summaries)]


def _stopped_pack(error: BaseException, dirs: Sequence[str], removed: Sequence[bool]) -> Interrupted:
    """`_stopped` for the runs of one packed program: what each kept, and how to go on."""
    if len(dirs) == 1:
        return _stopped(error, dirs[0], removed[0])
    signum = getattr(error, "signum", signal.SIGINT)
    when = "at once" if isinstance(error, KeyboardInterrupt) else "before training started"
    kept = [d for d, r in zip(dirs, removed) if not r]
    text = f"stopped by {signal.Signals(signum).name} {when}" + (
        f": {len(kept)} of the {len(dirs)} runs' directories kept; run the same command again to continue them"
        if kept else ", before the first checkpoint: nothing written was kept; run the same command again to start over")
    return Interrupted(signum, None, "", text, at_once=isinstance(error, KeyboardInterrupt))


def _log_settled(requested: TrainConfig, config: TrainConfig, resuming: bool, log: Callable[[str], None]) -> None:
    autos = [f"--{name.replace('_', '-')} {getattr(config, name)}" for name in config_lib.AUTO_FIELDS
             if getattr(requested, name) == "auto"]
    if autos:
        where = "of this run" if resuming else f"for {len(config.seed_list)} seeds on {jax.default_backend()}"
        log(f"auto settings {where}: " + ", ".join(autos))
    if config.algo.startswith("boxd-") and not resuming and None in (requested.boxd_n, requested.boxd_k):
        log(f"BOXD n = {config.boxd_n}, k = {config.boxd_k} (--preset {config.preset}, given flags kept)")
        if requested.boxd_fuse == "auto" and jax.default_backend() != "cpu" and not build_lib.fusable(config):
            log(f"BOXD unfused: n = {config.boxd_n} differs from the base's {build_lib.base_critics(config)} "
                "critics, so the two learners cannot be stacked")


def _train(program: TrainProgram, config: TrainConfig, run_dir: str, resuming: bool, *, stop: StopSignals,
           stop_at_step: Optional[int], log: Callable[[str], None], keep_state: bool) -> RunResult:
    """The body of `run`, inside the run directory's lock: open the loop, run it, summarise."""
    loop = HostLoop.open(program, [RunSpec(config, run_dir, resuming)], log)
    loop.stop, stop.waiting_for = stop, "the running piece"
    if stop.requested:  # a signal while compiling: nothing trained, nothing to checkpoint
        loop.close()
        raise Interrupted(stop.signum, None, run_dir)
    try:
        loop.run(stop_at_step)
        (summary,) = loop.write_summaries()
    except files.WriteError as error:
        raise loop.fail(error) from None
    return RunResult(run_dir=run_dir, summary=summary, state=loop.state if keep_state else None, program=program)


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """A run the host loop serves: its settled config, its directory, and whether it resumes there."""

    config: TrainConfig
    run_dir: str
    resuming: bool


@dataclasses.dataclass
class ChunkClock:
    """The wall clock of one chunk: when it started, when its last piece was collected, the
    seconds spent on mid-chunk checkpoints (not training), and in dispatching since the last collection."""

    start: float
    last: float
    paused: float = 0.0
    dispatching: float = 0.0

    @property
    def busy(self) -> float:
        return self.last - self.start - self.paused


@dataclasses.dataclass
class RunRecord:
    """One run's own part of a host loop: its directory and what it writes there (eval.csv,
    train.csv, policy/, checkpoints/, summary.json), its seeds and where it stands."""

    member: int  # the run's index in its program (`TrainProgram`: 0; a packed program: its run order)
    config: TrainConfig
    run_dir: str
    seeds: list[int]
    logger: metrics_lib.RunLogger
    checkpointer: checkpoint_lib.Checkpointer
    train_s: float = 0.0  # seconds spent training, over every process of the run
    failed: dict = dataclasses.field(default_factory=dict)  # seed -> {"step", "reason"} of its first non-finite value
    last_iqm: float = float("nan")
    last_iqm_std: float = float("nan")
    status: str = "running"

    @property
    def name(self) -> str:
        return os.path.basename(os.path.normpath(self.run_dir))


@dataclasses.dataclass
class HostLoop:
    """The host side of one compiled program and the runs it trains: one run (`TrainProgram`) or
    several packed as rows of one program (`pack.PackedProgram`), each run with its own `RunRecord`.

    Per chunk of `eval_every` steps: `train_chunk` (dispatch pieces, collect their stats),
    `report_nonfinite`, `evaluate_and_log`, `checkpoint`, `report`. `open` restores or initialises
    the state and compiles the program; `run` is the loop over chunks. The runs share the program's
    settings (steps, warm-up, evaluation, checkpoint cadence), so they move in lockstep."""

    program: Any  # TrainProgram or pack.PackedProgram: both serve `members` runs
    runs: list[RunRecord]
    log: Callable[[str], None]
    run_chunk: Callable  # the compiled chunk: (state, steps) -> (state, stats); donates its state
    evaluate: Callable  # the compiled evaluation: state -> EpisodeScores (a tuple of them for a pack)
    state: Any  # on the devices; donated to every piece, so only the latest is valid
    start_step: int  # where this process started (0, or the step a resume restored)
    compile_s: float
    step: int = 0
    last_checkpoint: int = 0  # the step of the last checkpoint at a chunk's end
    last_save: float = dataclasses.field(default_factory=time.perf_counter)  # when the last checkpoint was written
    seed_steps_per_s: float = float("nan")  # of the last chunk, every run's seeds together
    estimated: bool = False  # the whole run's estimate is logged once, after the first timed piece
    pace: Pace = None
    stop: Optional[StopSignals] = None
    bar: Optional[tqdm] = None

    def __post_init__(self):
        self.pace = Pace(self.config.warmup, self.config.steps, self.config.eval_every)
        self.step = self.last_checkpoint = self.start_step

    @property
    def config(self) -> TrainConfig:
        """The program's settings: every run's, but for its seeds, task, learner and directory."""
        return self.runs[0].config

    @property
    def num_seeds(self) -> int:
        return sum(len(run.seeds) for run in self.runs)

    @classmethod
    def open(cls, program: Any, specs: list[RunSpec], log: Callable[[str], None]) -> "HostLoop":
        """The loop of a program's runs: their logs opened, a resume's checkpoints verified (before
        compiling), the program compiled and the state placed on the devices (restored, or initialised)."""
        resuming = {spec.resuming for spec in specs}
        if len(resuming) != 1:
            raise checkpoint_lib.CheckpointError("runs packed into one program must all resume or all start")
        resuming = resuming.pop()
        _log_opening(program, specs, resuming, log)
        runs = [_open_run(program, member, spec) for member, spec in enumerate(specs)]
        if resuming and not any(run.checkpointer.steps() for run in runs):  # stopped or killed before a first one
            for run in runs:
                log(f"no checkpoint in {run.checkpointer.directory} yet: starting the run over from step 0")
                run.logger.truncate(0)
            resuming = False
        host_states, start_step = _restore(program, runs, specs[0].config.resume_strict, log) if resuming else (None, 0)

        compile_start = time.perf_counter()
        run_chunk, evaluate = program.compiled()  # compile once: the chunk (any length) and the evaluation
        compile_s = time.perf_counter() - compile_start
        log(f"compiled the training chunk and the evaluation in {compile_s:.1f} s")
        shared = program.layout.num_devices if jax.default_backend() == "cpu" else 1  # virtual CPU devices share RAM
        fits = buffer_lib.check_program_fits(run_chunk, copies=shared)
        if fits:
            log(fits)
        if resuming:
            state = program.place_members(host_states)  # onto this run's devices, whichever wrote it
            for run in runs:
                run.logger.truncate(start_step)
                log(f"resumed {run.run_dir} at step {start_step:,}")
        else:
            state = program.initial_state(specs[0].config)
        return cls(program=program, runs=runs, log=log, run_chunk=run_chunk, evaluate=evaluate, state=state,
                   start_step=start_step, compile_s=compile_s)

    # --- the loop -------------------------------------------------------------------------------
    def run(self, stop_at_step: Optional[int] = None) -> None:
        """Every chunk left, each trained, checked, evaluated, logged and checkpointed. SIGINT /
        SIGTERM stop after the running piece (`interrupt`); `stop_at_step` after that step's chunk."""
        config = self.config
        if config.progress:  # tqdm's own rate would average warm-up and updating steps; Pace keeps them apart
            desc = config.algo if len(self.runs) == 1 else f"{len(self.runs)} runs"
            self.bar = tqdm(total=config.steps, initial=self.start_step, unit="step", dynamic_ncols=True,
                            desc=desc,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
            self.log = beside_bars(self.log)  # log lines above the bar, never into its line
        self.stop = self.stop or StopSignals()  # `run` installs it before compiling
        self.log(f"training from step {self.start_step:,}; Ctrl-C (or SIGTERM) stops after the running piece, "
                 "with a checkpoint")
        try:
            for length in chunk_plan(self.start_step, config.steps, config.eval_every):
                stats = self.train_chunk(length)
                newly_failed = self.report_nonfinite()
                self.evaluate_and_log(stats)
                self.state = cleared(self.state)  # the next row sums from here
                if newly_failed and config.nonfinite == "stop":
                    self.stop_nonfinite(newly_failed)
                self.checkpoint()
                self.report()
                if self.stop.requested and self.step < config.steps:  # the chunk was complete: its evaluation is logged
                    self.interrupt()
                if stop_at_step is not None and self.step >= stop_at_step:
                    break
        finally:
            self.close()
        if self.step == config.steps:
            for run in self.runs:
                run.status = "finished"

    def close(self) -> None:
        self.stop.restore()
        if self.bar is not None:
            self.bar.close()
        for run in self.runs:
            run.checkpointer.close()
            run.logger.close()

    # --- TRAIN: one chunk, in pieces --------------------------------------------------------------
    def train_chunk(self, length: int) -> Any:
        """The chunk's `length` steps, dispatched in pieces of about two seconds, one queued behind
        the running one so the device never waits on the host; the chunk's per-seed sums (host arrays:
        the last piece's, since each piece goes on summing where the one before stopped)."""
        end, now = self.step + length, time.perf_counter()
        clock, total, queued, dispatched_to = ChunkClock(start=now, last=now), None, collections.deque(), self.step
        while dispatched_to < end or queued:
            tick = time.perf_counter()
            dispatched_to = self.dispatch(queued, dispatched_to, end)
            clock.dispatching += time.perf_counter() - tick
            if not queued:
                break
            total = self.collect(*queued.popleft(), clock)
            if not queued and not self.stop.requested and self.checkpoint_due() and self.step < end:
                self.save()  # mid-chunk: with the chunk's sums so far, so a resume's row is the whole chunk's
                clock.paused += time.perf_counter() - clock.last
                clock.last = time.perf_counter()
            self.show(evals_done=False)
        for run in self.runs:
            run.train_s += clock.busy
        if self.stop.requested and self.step < end:  # mid-chunk; a stop as the chunk ends waits for its evaluation
            self.interrupt()
        self.seed_steps_per_s = self.num_seeds * length / clock.busy
        return total

    def dispatch(self, queued: collections.deque, dispatched_to: int, end: int) -> int:
        """Queues pieces until two are in flight or the chunk is all dispatched; a stop request, or a
        checkpoint due by the clock, lets the queue drain instead (to a step to stop or save at). The
        state is donated to each piece: only the returned one is valid."""
        while dispatched_to < end and len(queued) < 2 and not (
                self.stop.requested or (queued and self.checkpoint_due())):
            piece = piece_length(self.pace, dispatched_to, end, self.config.progress_every)
            tick = time.perf_counter()
            self.state, stats = self.run_chunk(self.state, self.program.steps_array(piece))
            queued.append((piece, stats, time.perf_counter() - tick))
            dispatched_to += piece
        return dispatched_to

    def collect(self, piece: int, stats: Any, dispatch_s: float, clock: ChunkClock) -> Any:
        """The oldest queued piece's stats on the host (the gather waits for it), its rate timed: the
        time since the last collection, less the dispatches in it, plus its own dispatch (XLA:CPU runs a
        piece with host physics' callback while dispatching it: that time ran the next piece)."""
        stats = self.program.gather(stats)
        now = time.perf_counter()
        if self.step != self.start_step:  # the program's first run carries one-off costs: not a rate
            self.pace.add(self.step, piece, now - clock.last - clock.dispatching + dispatch_s)
        self.step, clock.last, clock.dispatching = self.step + piece, now, 0.0
        if not self.estimated and self.pace.eta(self.start_step) is not None:
            self.log_estimate()
        return stats

    # --- NON-FINITE seeds, EVALUATE, LOG ----------------------------------------------------------
    def report_nonfinite(self) -> dict[int, list[int]]:
        """Seeds gone non-finite in this chunk, reported once each with their step and reason: run ->
        the indices of its newly failed seeds."""
        fields = sharding_lib.to_host(self.program.per_group(
            self.state, lambda _, state: (state.seeds.failed_step, state.seeds.failed_reason)))
        newly = {}
        for run in self.runs:
            failed_step, failed_reason = self.program.member_rows(fields, run.member)
            new = [i for i, s in enumerate(run.seeds) if failed_step[i] >= 0 and str(s) not in run.failed]
            for i in new:
                reasons = [name for bit, name in NONFINITE_REASONS.items() if failed_reason[i] & bit]
                run.failed[str(run.seeds[i])] = {"step": int(failed_step[i]), "reason": ", ".join(reasons)}
                where = "" if len(self.runs) == 1 else f"{run.name}: "
                self.log(f"WARNING: {where}seed {run.seeds[i]} produced a non-finite {' and '.join(reasons)} at step "
                         f"{int(failed_step[i]):,}; " + ("its learner is frozen at its last finite state, the other "
                         "seeds go on" if self.config.nonfinite == "freeze" else "stopping the run"))
            if new:
                newly[run.member] = new
        return newly

    def evaluate_and_log(self, stats: Any) -> None:
        """The task policies evaluated, every run's policy/ exported, eval.csv, train.csv and curve.png
        written."""
        tick = time.perf_counter()
        scores = sharding_lib.to_host(self.evaluate(self.state))
        self.pace.eval_s = time.perf_counter() - tick
        actors = sharding_lib.to_host(self.program.per_group(
            self.state, lambda learner, state: policy_lib.actors_of(state.seeds.learner, learner.dual)))
        failed = sharding_lib.to_host(self.program.per_group(self.state, lambda _, state: state.seeds.failed_step))
        for run in self.runs:
            mine = self.program.member_rows(scores, run.member)
            success = None if mine.success is None else scoring.success_rate(mine.success)
            aggregate = run.logger.log_eval(self.step, run.seeds, mine.returns.mean(axis=1), success)
            run.last_iqm, run.last_iqm_std = aggregate["iqm"], aggregate["iqm_std"]
            self.export_policy(run, self.program.member_rows(actors, run.member))
            means = chunk_means(self.program.member_rows(stats, run.member))
            means["failed_step"] = self.program.member_rows(failed, run.member)
            run.logger.log_train(self.step, run.seeds, means, {"charts/seed_steps_per_s": self.seed_steps_per_s})
            run.logger.plot()

    def export_policy(self, run: RunRecord, actors: Any) -> None:
        learner = self.program.member_learner(run.member)
        policy_lib.export(run.run_dir, actors, task=run.config.task, algo=run.config.algo, seeds=run.seeds,
                          step=self.step, obs_size=self.program.obs_size, action_size=self.program.action_size,
                          run=run.config.identity(), **policy_lib.actor_shape(learner.config))

    def stop_nonfinite(self, newly_failed: dict[int, list[int]]) -> None:
        """--nonfinite stop: the summaries written, the runs ended (each keeps its last good checkpoint)."""
        messages = []
        for run in self.runs:
            run.status = "stopped: non-finite values"
            new = newly_failed.get(run.member, [])
            if new:
                latest = run.checkpointer.latest_step()
                messages.append(
                    f"{run.name}: seeds {[run.seeds[i] for i in new]} went non-finite ("
                    + ", ".join(f"seed {run.seeds[i]} at step {run.failed[str(run.seeds[i])]['step']:,}" for i in new)
                    + "); " + (f"the last good checkpoint is step {latest:,} in {run.checkpointer.directory}"
                               if latest is not None else "no checkpoint was written before it"))
        self.write_summaries()
        raise NonFiniteError(messages[0].split(": ", 1)[1] if len(self.runs) == 1 else "; ".join(messages))

    # --- CHECKPOINT -------------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """At the first chunk end past each multiple of checkpoint_every, and at the end; then the
        summaries, which say where the runs stand."""
        config = self.config
        every = config.checkpoint_every
        if self.step == config.steps or self.step // every > self.last_checkpoint // every:
            self.save()
            self.last_checkpoint = self.step
        for run in self.runs:
            run.status = "finished" if self.step == config.steps else "running"
        self.write_summaries()

    def save(self) -> None:
        """Every run's checkpoint of this step, each in its own run directory, in its own format."""
        for run, state in zip(self.runs, self.program.member_states(self.state)):
            run.checkpointer.save(self.step, state, {"train_s": run.train_s, "failed": run.failed})
        self.last_save = time.perf_counter()

    def checkpoint_due(self) -> bool:
        """--checkpoint-minutes: a checkpoint between evaluations too, once that long has passed."""
        minutes = self.config.checkpoint_minutes
        return minutes is not None and time.perf_counter() - self.last_save >= 60 * minutes

    def interrupt(self) -> None:
        """SIGINT / SIGTERM: a checkpoint of this exact step, the summaries, then `Interrupted`."""
        if any(run.checkpointer.latest_step() != self.step for run in self.runs):
            self.save()
        for run in self.runs:
            run.status = f"interrupted ({self.stop.name})"
        self.write_summaries()
        where = self.runs[0].run_dir if len(self.runs) == 1 else os.path.dirname(os.path.abspath(self.runs[0].run_dir))
        raise Interrupted(self.stop.signum, self.step, where, packed=len(self.runs) > 1)

    def fail(self, error: files.WriteError) -> files.WriteError:
        """A write failed (a full disk): summary.json marked failed where it can still be written;
        the error, saying which checkpoint is kept. The first failure is the one reported (closing
        the logs may fail as well, after it)."""
        while isinstance(error.__context__, files.WriteError):
            error = error.__context__
        for run in self.runs:
            run.status = f"failed: {error}"
        try:
            self.write_summaries()
            marked = "summary.json says so"
        except OSError:
            marked = "summary.json could not be marked failed either"
        if len(self.runs) > 1:
            error.message += (f" ({marked}). The runs' last checkpoints are untouched: free some space (or fix the "
                              "cause), then run the same command again to continue them")
            return error
        run_dir = self.runs[0].run_dir
        steps = checkpoint_lib.completed_steps(run_dir)
        error.message += (f" ({marked}). " + (
            f"The last checkpoint, of step {steps[-1]:,}, is untouched: free some space (or fix the cause), then "
            f"continue with: boxd-train --resume {run_dir}" if steps else
            f"No checkpoint was written yet: free some space, then boxd-train --resume {run_dir} starts it over"))
        return error

    # --- what the user sees -----------------------------------------------------------------------
    def report(self) -> None:
        """After an evaluation: the progress bar, or without one (a batch job, a log file) a line a run."""
        if self.bar is not None:
            self.show(evals_done=True)
            return
        config = self.config
        eta = self.pace.eta_text(self.step, True)
        rate = f", {self.seed_steps_per_s:,.0f} seed-steps/s" if np.isfinite(self.seed_steps_per_s) else ""
        when = ", done" if self.step == config.steps else f", ETA {eta}" if eta else ""
        for run in self.runs:
            where = "" if len(self.runs) == 1 else f"{run.name}: "
            self.log(f"{where}step {self.step:,}/{config.steps:,}: eval IQM {run.last_iqm:.1f} (IQM-std "
                     f"{run.last_iqm_std:.1f}){rate}{when}")

    def show(self, evals_done: bool) -> None:
        """The progress bar at this step, with what is known so far: warm-up, the current rate (of
        warm-up or updating), the ETA, and the last evaluation's IQM or the step of the first."""
        if self.bar is None:
            return
        config, parts = self.config, []
        rate = self.pace.seed_steps_per_s(self.num_seeds)
        current = rate["update"] if self.step >= config.warmup and rate["update"] else rate["warmup"]
        if self.step < config.warmup:
            parts.append("warm-up")
        if current and self.pace.settled:
            parts.append(f"{current:,.0f} seed-steps/s")
        eta = self.pace.eta_text(self.step, evals_done, fmt=tqdm.format_interval)
        if eta:
            parts.append(f"ETA {eta}")
        first_eval = self.start_step + chunk_plan(self.start_step, config.steps, config.eval_every)[0]
        iqms = [run.last_iqm for run in self.runs if np.isfinite(run.last_iqm)]
        parts.append(f"eval IQM {', '.join(f'{iqm:.1f}' for iqm in iqms)}" if iqms else f"first eval at {first_eval:,}")
        self.bar.set_postfix_str(", ".join(parts), refresh=False)
        self.bar.update(self.step - self.bar.n)

    def log_estimate(self) -> None:
        """The whole of this process's run, at the first timed pieces' rates: logged once, when they
        are `settled` (or at the first chunk's end)."""
        first_chunk_end = self.start_step + chunk_plan(self.start_step, self.config.steps, self.config.eval_every)[0]
        if not self.pace.settled and self.step < first_chunk_end:
            return
        self.estimated = True
        eta = self.pace.eta(self.start_step)
        config = self.config
        evals = len(chunk_plan(self.start_step, config.steps, config.eval_every))
        device = jax.devices()[0]
        where = "CPU" if device.platform == "cpu" else device.device_kind
        what = f"{self.num_seeds} seeds" if len(self.runs) == 1 else f"{len(self.runs)} runs of {self.num_seeds} seeds"
        self.log(f"estimate: about {format_duration(eta)} on this {where} for {what} x "
                 f"{config.steps - self.start_step:,} steps, plus {evals} evaluations (timed from the first one on)")

    def write_summaries(self) -> list[dict]:
        """Every run's summary.json, rewritten; the summaries."""
        rates = self.pace.seed_steps_per_s(self.num_seeds)
        summaries = []
        for run in self.runs:
            summary = summary_of(run, self.program, self.step, {
                "compile_s": self.compile_s, "train_s": run.train_s, "seed_steps_per_s": self.seed_steps_per_s,
                # this process's pieces only (a resumed run measures its own part); every run of the program
                "warmup_seed_steps_per_s": rates["warmup"], "update_seed_steps_per_s": rates["update"],
                "eval_s": self.pace.eval_s, "runs_in_program": len(self.runs)})
            run.logger.write_summary(summary)
            summaries.append(summary)
        return summaries


def _log_opening(program: Any, specs: list[RunSpec], resuming: bool, log: Callable[[str], None]) -> None:
    """What is about to train, where, and whether its replay buffers fit (before compiling)."""
    physics = getattr(getattr(program.env, "unwrapped", program.env), "backend", "?")
    verb = "resuming" if resuming else "training"
    if len(specs) == 1:
        config = specs[0].config
        log(f"{verb} {config.algo} on {config.task} ({physics} physics), seeds {config.seeds}: outputs in "
            f"{os.path.abspath(specs[0].run_dir)}")
    else:
        log(f"{verb} {len(specs)} runs in one program ({physics} physics):")
        for spec in specs:
            log(f"  {spec.config.task} / {spec.config.algo}, seeds {spec.config.seeds}: {os.path.abspath(spec.run_dir)}")
    log(program.describe())
    log(program.check_buffers_fit())


def _open_run(program: Any, member: int, spec: RunSpec) -> RunRecord:
    config = spec.config
    seeds = program.member_seeds(member)
    logger = metrics_lib.RunLogger(spec.run_dir, f"{config.task} / {config.algo} ({len(seeds)} seeds)",
                                   tensorboard=config.tensorboard, success=program.with_success,
                                   wandb=config.to_dict() if config.wandb else None)
    checkpointer = checkpoint_lib.Checkpointer(spec.run_dir, config.identity(), keep=config.keep_checkpoints,
                                               upgrade=config_lib.upgrade)
    if not spec.resuming and checkpointer.steps():
        raise checkpoint_lib.CheckpointError(f"{checkpointer.directory} already holds checkpoints")
    return RunRecord(member=member, config=config, run_dir=spec.run_dir, seeds=seeds, logger=logger,
                     checkpointer=checkpointer)


def _restore(program: Any, runs: list[RunRecord], strict: bool, log: Callable[[str], None]) -> tuple[list, int]:
    """Every run's newest checkpoint that verifies (read and hashed before compiling); runs packed
    together continue from the newest step they all have, and a run's newer checkpoints are set aside."""
    restored = [run.checkpointer.restore_verified(program.member_abstract_state(run.member), strict=strict, log=log)
                for run in runs]
    step = min(found_step for _, found_step, _ in restored)
    states = []
    for run, (state, found_step, extra) in zip(runs, restored):
        if found_step != step:  # this run's checkpoint is ahead of another's: both continue from `step`
            log(f"{run.run_dir}: its checkpoint of step {found_step:,} is ahead of the program's other runs; "
                f"continuing from step {step:,}")
            state, _, extra = run.checkpointer.restore(program.member_abstract_state(run.member), step)
            run.checkpointer.set_aside([s for s in run.checkpointer.steps() if s > step], log,
                                       folder="superseded_checkpoints")
        run.train_s, run.failed = float(extra.get("train_s", 0.0)), dict(extra.get("failed", {}))
        states.append(state)
    return states, step


def summary_of(run: RunRecord, program: Any, step: int, timing: dict) -> dict:
    """summary.json: where the run stands, its final and best evaluation, timing, devices, versions."""
    config, logger = run.config, run.logger
    steps_logged, iqms, iqm_stds = logger.curve()
    layout = program.member_layout(run.member)
    return {
        "run_dir": os.path.abspath(run.run_dir), "status": run.status, "task": config.task, "algo": config.algo,
        "seeds": list(run.seeds), "step": step, "steps": config.steps,
        "final": {
            "step": int(steps_logged[-1]) if len(steps_logged) else None,
            "iqm": float(iqms[-1]) if len(iqms) else None,
            "iqm_std": float(iqm_stds[-1]) if len(iqm_stds) else None,
            "returns": {str(s): r for s, r in logger.eval_history.get(step, {}).items()},
        },
        "best_iqm": float(np.max(iqms)) if len(iqms) else None,
        **(success_summary(logger, step) if logger.success else {}),
        "failed_seeds": run.failed, "nonfinite_policy": config.nonfinite, "timing": timing,
        "buffer_bytes": buffer_lib.memory_bytes(len(run.seeds), config.buffer_size, program.obs_size,
                                                program.action_size),
        "physics_backend": getattr(getattr(program.env, "unwrapped", program.env), "backend", "?"),
        "device": str(layout.mesh.devices.ravel()[0]), "devices": [str(d) for d in layout.mesh.devices.ravel()],
        "seeds_per_device": layout.seeds_per_device, "padding_seeds": layout.padding,
        "versions": versions(), "config": config.to_dict(),
    }


# ---------------------------------------------------------------------------------------------
# The run directory
# ---------------------------------------------------------------------------------------------


def success_summary(logger: metrics_lib.RunLogger, step: int) -> dict:
    """summary.json's success rates of a goal task: the final IQM, IQM-std and per-seed rates, and
    the best IQM over the evaluations."""
    steps_logged, iqms, iqm_stds = logger.curve(logger.success_history)
    return {
        "final_success": {
            "step": int(steps_logged[-1]) if len(steps_logged) else None,
            "iqm": float(iqms[-1]) if len(iqms) else None,
            "iqm_std": float(iqm_stds[-1]) if len(iqm_stds) else None,
            "rates": {str(s): r for s, r in logger.success_history.get(step, {}).items()},
        },
        "best_success_iqm": float(np.max(iqms)) if len(iqms) else None,
    }


def prepare_run_dir(config: TrainConfig) -> str:
    """Creates the run directory of a fresh run and writes its (settled) config.json."""
    run_dir = os.path.join(config.out, config.name or
                           f"{config.task}_{config.algo}_{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}")
    if config.name is None:
        base, suffix = run_dir, 1
        while os.path.exists(run_dir):
            run_dir, suffix = f"{base}-{suffix}", suffix + 1
    elif os.path.exists(run_dir) and os.listdir(run_dir):
        holder = rundir_lib.holder_of(run_dir)
        if holder is not None:
            raise rundir_lib.RunLockedError(
                f"--name {config.name!r}: {run_dir} is in use by process {holder['pid']} on {holder['host']}")
        raise config_lib.ConfigError(f"--name {config.name!r}: {run_dir} already holds a run; use --resume "
                                     f"{run_dir} to continue it, or choose another --name")
    try:
        os.makedirs(run_dir, exist_ok=True)
        if not os.access(run_dir, os.W_OK):
            raise PermissionError(f"{run_dir} is not writable")
    except OSError as error:
        raise config_lib.ConfigError(f"--out {config.out!r}: cannot create the run directory {run_dir} ({error})") from None
    files.write_json(os.path.join(run_dir, metrics_lib.CONFIG_FILE), config.replace(resume=None).to_dict())
    return run_dir


def _remove_run_dir(run_dir: str) -> None:
    """Deletes what a failed start wrote (config.json, the lock, an empty checkpoints/), no links.
    config.json goes last: a removal cut short leaves a directory that --resume starts over."""
    config_file = os.path.join(run_dir, metrics_lib.CONFIG_FILE)
    for root, dirs, names in os.walk(run_dir, topdown=False):
        for name in names + dirs:
            path = os.path.join(root, name)
            if path == config_file:
                continue
            if os.path.islink(path) or os.path.isfile(path):
                os.unlink(path)
            else:
                os.rmdir(path)
    if os.path.lexists(config_file):
        os.unlink(config_file)
    os.rmdir(run_dir)


# ---------------------------------------------------------------------------------------------
# Stats and versions
# ---------------------------------------------------------------------------------------------


def versions() -> dict[str, str]:
    found = {"python": platform_lib.python_version()}
    for name in ("jax", "jaxlib", "flax", "optax", "orbax.checkpoint", "mujoco", "mujoco.mjx", "brax"):
        module = sys.modules.get(name)
        if module is not None and hasattr(module, "__version__"):
            found[name] = str(module.__version__)
    return found


def cleared(state: Any) -> Any:
    """`state` (a TrainState, or a packed program's tuple of them) with its chunk sums at zero, each
    array placed as the one it replaces."""
    def clear(train_state):
        chunk = jax.tree_util.tree_map(lambda x: jax.device_put(np.zeros(x.shape, x.dtype), x.sharding),
                                       train_state.seeds.chunk)
        return train_state.replace(seeds=train_state.seeds.replace(chunk=chunk))
    return tuple(map(clear, state)) if isinstance(state, tuple) else clear(state)


def chunk_means(stats: ChunkStats) -> dict[str, np.ndarray]:
    """Per-seed chunk means for train.csv (NaN where a chunk had no update or no finished episode)."""
    updates = np.asarray(stats.updates, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        means = {name: np.where(updates > 0, np.asarray(total) / updates, np.nan)
                 for name, total in stats.metric_sums.items()}
        policy = np.asarray(stats.policy_steps, np.float64)
        means["charts/explore_share"] = np.where(policy > 0, np.asarray(stats.explore_steps) / policy, np.nan)
        episodes = np.asarray(stats.episodes, np.float64)
        means["charts/episode_return"] = np.where(episodes > 0, np.asarray(stats.return_sum) / episodes, np.nan)
    means["charts/updates"] = np.asarray(stats.updates)
    return means
