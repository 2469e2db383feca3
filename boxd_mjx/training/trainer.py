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
from typing import Callable, Collection, Optional

import jax
import numpy as np
from tqdm import tqdm

from boxd_mjx.training import build as build_lib
from boxd_mjx.training import buffer as buffer_lib
from boxd_mjx.training import checkpoint as checkpoint_lib
from boxd_mjx.training import config as config_lib
from boxd_mjx.training import files
from boxd_mjx.training import metrics as metrics_lib
from boxd_mjx.training import policy as policy_lib
from boxd_mjx.training import resume as resume_lib
from boxd_mjx.training import rundir as rundir_lib
from boxd_mjx.training import scoring
from boxd_mjx.training.config import TrainConfig
from boxd_mjx.training.pacing import (Interrupted, Pace, StopNow, StopSignals, chunk_plan, format_duration,
                                     piece_length, stopped_at_once_before_the_run)
from boxd_mjx.training.program import TrainProgram, make_train
from boxd_mjx.training.state import NONFINITE_REASONS, ChunkStats, TrainState

__all__ = ["Interrupted", "NonFiniteError", "RunResult", "chunk_plan", "make_train", "run"]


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
    loop = HostLoop.open(program, config, run_dir, resuming, log)
    loop.stop, stop.waiting_for = stop, "the running piece"
    if stop.requested:  # a signal while compiling: nothing trained, nothing to checkpoint
        loop.close()
        raise Interrupted(stop.signum, None, run_dir)
    try:
        loop.run(stop_at_step)
        summary = loop.summarise()
        loop.logger.write_summary(summary)
    except files.WriteError as error:
        raise loop.fail(error) from None
    return RunResult(run_dir=run_dir, summary=summary, state=loop.state if keep_state else None, program=program)


@dataclasses.dataclass
class ChunkClock:
    """The wall clock of one chunk: when it started, when its last piece was collected, and the
    seconds spent on mid-chunk checkpoints (not training)."""

    start: float
    last: float
    paused: float = 0.0

    @property
    def busy(self) -> float:
        return self.last - self.start - self.paused


@dataclasses.dataclass
class HostLoop:
    """The host side of one run: the devices' state and what the loop keeps between chunks.

    Per chunk of `eval_every` steps: `train_chunk` (dispatch pieces, collect their stats),
    `report_nonfinite`, `evaluate_and_log`, `checkpoint`, `report`. `open` restores or initialises
    the state and compiles the program; `run` is the loop over chunks."""

    program: TrainProgram
    config: TrainConfig
    run_dir: str
    log: Callable[[str], None]
    logger: metrics_lib.RunLogger
    checkpointer: checkpoint_lib.Checkpointer
    run_chunk: Callable  # the compiled chunk: (state, steps) -> (state, stats); donates its state
    evaluate: Callable  # the compiled evaluation: state -> EpisodeScores
    state: TrainState  # on the devices; donated to every piece, so only the latest is valid
    start_step: int  # where this process started (0, or the step a resume restored)
    compile_s: float
    train_s: float = 0.0  # seconds spent training, over every process of the run
    failed: dict = dataclasses.field(default_factory=dict)  # seed -> {"step", "reason"} of its first non-finite value
    step: int = 0
    last_checkpoint: int = 0  # the step of the last checkpoint at a chunk's end
    last_save: float = dataclasses.field(default_factory=time.perf_counter)  # when the last checkpoint was written
    seed_steps_per_s: float = float("nan")  # of the last chunk
    last_iqm: float = float("nan")
    status: str = "running"
    estimated: bool = False  # the whole run's estimate is logged once, after the first timed piece
    pace: Pace = None
    stop: Optional[StopSignals] = None
    bar: Optional[tqdm] = None

    def __post_init__(self):
        self.pace = Pace(self.config.warmup, self.config.steps, self.config.eval_every)
        self.step = self.last_checkpoint = self.start_step

    @property
    def seeds(self) -> list[int]:
        return list(self.program.seeds)

    @classmethod
    def open(cls, program: TrainProgram, config: TrainConfig, run_dir: str, resuming: bool,
             log: Callable[[str], None]) -> "HostLoop":
        """The loop of a run: its logs opened, a resume's checkpoint verified (before compiling),
        the program compiled and the state placed on the devices (restored, or initialised)."""
        layout = program.layout
        physics = getattr(getattr(program.env, "unwrapped", program.env), "backend", "?")
        log(f"{'resuming' if resuming else 'training'} {config.algo} on {config.task} ({physics} physics), "
            f"seeds {config.seeds}: outputs in {os.path.abspath(run_dir)}")
        log(layout.describe())
        # Memory, before compiling anything: each device holds its own block of seeds' buffers.
        report = buffer_lib.check_fits(layout.seeds_per_device, config.buffer_size, program.obs_size,
                                       program.action_size)
        log(report if layout.num_devices == 1 else f"per device: {report}")
        logger = metrics_lib.RunLogger(run_dir, f"{config.task} / {config.algo} ({len(program.seeds)} seeds)",
                                       tensorboard=config.tensorboard, success=program.with_success)
        checkpointer = checkpoint_lib.Checkpointer(run_dir, config.identity(), keep=config.keep_checkpoints,
                                                   upgrade=config_lib.upgrade)
        previous = {"train_s": 0.0, "failed": {}}
        if resuming and not checkpointer.steps():  # stopped or killed before its first checkpoint
            log(f"no checkpoint in {checkpointer.directory} yet: starting the run over from step 0")
            logger.truncate(0)
            resuming = False
        elif resuming:  # read and verify (hashes) before compiling: a corrupt newest one falls back
            host_state, start_step, previous = checkpointer.restore_verified(
                program.saved_abstract_state(), strict=config.resume_strict, log=log)
        elif checkpointer.steps():
            raise checkpoint_lib.CheckpointError(f"{checkpointer.directory} already holds checkpoints")

        compile_start = time.perf_counter()
        run_chunk, evaluate = program.compiled()  # compile once: the chunk (any length) and the evaluation
        compile_s = time.perf_counter() - compile_start
        log(f"compiled the training chunk and the evaluation in {compile_s:.1f} s")
        shared = layout.num_devices if jax.default_backend() == "cpu" else 1  # virtual CPU devices share RAM
        fits = buffer_lib.check_program_fits(run_chunk, copies=shared)
        if fits:
            log(fits)
        if resuming:
            state = program.place_state(host_state)  # onto this run's devices, whichever wrote it
            del host_state
            logger.truncate(start_step)
            log(f"resumed {run_dir} at step {start_step:,}")
        else:
            state, start_step = program.initial_state(config), 0
        return cls(program=program, config=config, run_dir=run_dir, log=log, logger=logger, checkpointer=checkpointer,
                   run_chunk=run_chunk, evaluate=evaluate, state=state, start_step=start_step, compile_s=compile_s,
                   train_s=float(previous.get("train_s", 0.0)), failed=dict(previous.get("failed", {})))

    # --- the loop -------------------------------------------------------------------------------
    def run(self, stop_at_step: Optional[int] = None) -> None:
        """Every chunk left, each trained, checked, evaluated, logged and checkpointed. SIGINT /
        SIGTERM stop after the running piece (`interrupt`); `stop_at_step` after that step's chunk."""
        config = self.config
        if config.progress:  # tqdm's own rate would average warm-up and updating steps; Pace keeps them apart
            self.bar = tqdm(total=config.steps, initial=self.start_step, unit="step", dynamic_ncols=True,
                            desc=config.algo,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")
        self.stop = self.stop or StopSignals()  # `run` installs it before compiling
        self.log(f"training from step {self.start_step:,}; Ctrl-C (or SIGTERM) stops after the running piece, "
                 "with a checkpoint")
        try:
            for length in chunk_plan(self.start_step, config.steps, config.eval_every):
                stats = self.train_chunk(length)
                newly_failed, failed_step = self.report_nonfinite()
                aggregate = self.evaluate_and_log(stats, failed_step)
                if newly_failed and config.nonfinite == "stop":
                    self.stop_nonfinite(newly_failed, failed_step)
                self.checkpoint()
                self.report(aggregate)
                if self.stop.requested and self.step < config.steps:  # the chunk was complete: its evaluation is logged
                    self.interrupt()
                if stop_at_step is not None and self.step >= stop_at_step:
                    break
        finally:
            self.close()
        if self.step == config.steps:
            self.status = "finished"

    def close(self) -> None:
        self.stop.restore()
        if self.bar is not None:
            self.bar.close()
        self.checkpointer.close()
        self.logger.close()

    # --- TRAIN: one chunk, in pieces --------------------------------------------------------------
    def train_chunk(self, length: int) -> ChunkStats:
        """The chunk's `length` steps, dispatched in pieces of about two seconds, one queued behind
        the running one so the device never waits on the host; the chunk's per-seed sums."""
        end, now = self.step + length, time.perf_counter()
        clock, total, queued, dispatched_to = ChunkClock(start=now, last=now), None, collections.deque(), self.step
        while dispatched_to < end or queued:
            dispatched_to = self.dispatch(queued, dispatched_to, end)
            if not queued:
                break
            total = add_stats(total, self.collect(*queued.popleft(), clock))
            if not queued and not self.stop.requested and self.checkpoint_due() and self.step < end:
                self.save()  # mid-chunk: a resume replays this chunk's rest (train.csv's row: from here)
                clock.paused += time.perf_counter() - clock.last
                clock.last = time.perf_counter()
            self.show(evals_done=False)
        self.train_s += clock.busy
        if self.stop.requested and self.step < end:  # mid-chunk; a stop as the chunk ends waits for its evaluation
            self.interrupt()
        self.seed_steps_per_s = len(self.seeds) * length / clock.busy
        return total

    def dispatch(self, queued: collections.deque, dispatched_to: int, end: int) -> int:
        """Queues pieces until two are in flight or the chunk is all dispatched; a stop request, or a
        checkpoint due by the clock, lets the queue drain instead (to a step to stop or save at). The
        state is donated to each piece: only the returned one is valid."""
        while dispatched_to < end and len(queued) < 2 and not (
                self.stop.requested or (queued and self.checkpoint_due())):
            piece = piece_length(self.pace, dispatched_to, end, self.config.progress_every)
            self.state, stats = self.run_chunk(self.state, self.program.steps_array(piece))
            queued.append((piece, stats))
            dispatched_to += piece
        return dispatched_to

    def collect(self, piece: int, stats: ChunkStats, clock: ChunkClock) -> ChunkStats:
        """The oldest queued piece's stats on the host (the gather waits for it), its rate timed."""
        stats = self.program.host_seeds(stats)
        now = time.perf_counter()
        if self.step != self.start_step:  # the program's first run carries one-off costs: not a rate
            self.pace.add(self.step, piece, now - clock.last)
        self.step, clock.last = self.step + piece, now
        if not self.estimated and self.pace.eta(self.start_step) is not None:
            self.log_estimate()
        return stats

    # --- NON-FINITE seeds, EVALUATE, LOG ----------------------------------------------------------
    def report_nonfinite(self) -> tuple[list[int], np.ndarray]:
        """Seeds gone non-finite in this chunk, reported once each with their step and reason: (their
        indices, every seed's failed step, -1 where healthy)."""
        seeds = self.seeds
        failed_step, failed_reason = self.program.host_seeds(
            (self.state.seeds.failed_step, self.state.seeds.failed_reason))
        newly_failed = [i for i, s in enumerate(seeds) if failed_step[i] >= 0 and str(s) not in self.failed]
        for i in newly_failed:
            reasons = [name for bit, name in NONFINITE_REASONS.items() if failed_reason[i] & bit]
            self.failed[str(seeds[i])] = {"step": int(failed_step[i]), "reason": ", ".join(reasons)}
            self.log(f"WARNING: seed {seeds[i]} produced a non-finite {' and '.join(reasons)} at step "
                     f"{int(failed_step[i]):,}; " + ("its learner is frozen at its last finite state, the other "
                     "seeds go on" if self.config.nonfinite == "freeze" else "stopping the run"))
        return newly_failed, failed_step

    def evaluate_and_log(self, stats: ChunkStats, failed_step: np.ndarray) -> dict:
        """The task policy evaluated, policy/ exported, eval.csv, train.csv and curve.png written;
        the evaluation's aggregate (IQM, IQM-std)."""
        tick = time.perf_counter()
        scores = self.program.host_seeds(self.evaluate(self.state))
        self.pace.eval_s = time.perf_counter() - tick
        success = None if scores.success is None else scoring.success_rate(scores.success)
        aggregate = self.logger.log_eval(self.step, self.seeds, scores.returns.mean(axis=1), success)
        self.last_iqm = aggregate["iqm"]
        self.export_policy()
        means = chunk_means(stats)
        means["failed_step"] = failed_step
        self.logger.log_train(self.step, self.seeds, means, {"charts/seed_steps_per_s": self.seed_steps_per_s})
        self.logger.plot()
        return aggregate

    def export_policy(self) -> None:
        program = self.program
        actors = program.host_seeds(policy_lib.actors_of(self.state.seeds.learner, program.learner.dual))
        policy_lib.export(self.run_dir, actors, task=self.config.task, algo=self.config.algo, seeds=self.seeds,
                          step=self.step, obs_size=program.obs_size, action_size=program.action_size,
                          run=self.config.identity(), **policy_lib.actor_shape(program.learner.config))

    def stop_nonfinite(self, newly_failed: list[int], failed_step: np.ndarray) -> None:
        """--nonfinite stop: the summary written, the run ended (its last good checkpoint kept)."""
        seeds = self.seeds
        self.status = "stopped: non-finite values"
        self.logger.write_summary(self.summarise())
        latest = self.checkpointer.latest_step()
        raise NonFiniteError(
            f"seeds {[seeds[i] for i in newly_failed]} went non-finite "
            f"({', '.join(f'seed {seeds[i]} at step {int(failed_step[i]):,}' for i in newly_failed)}); "
            + (f"the last good checkpoint is step {latest:,} in {self.checkpointer.directory}"
               if latest is not None else "no checkpoint was written before it"))

    # --- CHECKPOINT -------------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """At the first chunk end past each multiple of checkpoint_every, and at the end; then the
        summary, which says where the run stands."""
        config = self.config
        every = config.checkpoint_every
        if self.step == config.steps or self.step // every > self.last_checkpoint // every:
            self.save()
            self.last_checkpoint = self.step
        self.status = "finished" if self.step == config.steps else "running"
        self.logger.write_summary(self.summarise())

    def save(self) -> None:
        self.checkpointer.save(self.step, self.program.host_state(self.state),
                               {"train_s": self.train_s, "failed": self.failed})
        self.last_save = time.perf_counter()

    def checkpoint_due(self) -> bool:
        """--checkpoint-minutes: a checkpoint between evaluations too, once that long has passed."""
        minutes = self.config.checkpoint_minutes
        return minutes is not None and time.perf_counter() - self.last_save >= 60 * minutes

    def interrupt(self) -> None:
        """SIGINT / SIGTERM: a checkpoint of this exact step, the summary, then `Interrupted`."""
        if self.checkpointer.latest_step() != self.step:
            self.save()
        self.status = f"interrupted ({self.stop.name})"
        self.logger.write_summary(self.summarise())
        raise Interrupted(self.stop.signum, self.step, self.run_dir)

    def fail(self, error: files.WriteError) -> files.WriteError:
        """A write failed (a full disk): summary.json marked failed where it can still be written;
        the error, saying which checkpoint is kept. The first failure is the one reported (closing
        the logs may fail as well, after it)."""
        while isinstance(error.__context__, files.WriteError):
            error = error.__context__
        self.status = f"failed: {error}"
        try:
            self.logger.write_summary(self.summarise())
            marked = "summary.json says so"
        except OSError:
            marked = "summary.json could not be marked failed either"
        steps = checkpoint_lib.completed_steps(self.run_dir)
        error.message += (f" ({marked}). " + (
            f"The last checkpoint, of step {steps[-1]:,}, is untouched: free some space (or fix the cause), then "
            f"continue with: boxd-train --resume {self.run_dir}" if steps else
            f"No checkpoint was written yet: free some space, then boxd-train --resume {self.run_dir} starts it over"))
        return error

    # --- what the user sees -----------------------------------------------------------------------
    def report(self, aggregate: dict) -> None:
        """After an evaluation: the progress bar, or without one (a batch job, a log file) a line."""
        if self.bar is not None:
            self.show(evals_done=True)
            return
        config = self.config
        eta = self.pace.eta(self.step, True)
        self.log(f"step {self.step:,}/{config.steps:,}: eval IQM {self.last_iqm:.1f} (IQM-std "
                 f"{aggregate['iqm_std']:.1f}), {self.seed_steps_per_s:,.0f} seed-steps/s, "
                 + ("done" if self.step == config.steps else f"ETA {'?' if eta is None else format_duration(eta)}"))

    def show(self, evals_done: bool) -> None:
        """The progress bar at this step: the current rate (warm-up or updating), ETA, last IQM."""
        if self.bar is None:
            return
        eta, rate = self.pace.eta(self.step, evals_done), self.pace.seed_steps_per_s(len(self.seeds))
        current = rate["update"] if self.step > self.config.warmup and rate["update"] else rate["warmup"]
        self.bar.set_postfix_str(f"{current or float('nan'):,.0f} seed-steps/s, "
                                 f"ETA {'?' if eta is None else tqdm.format_interval(eta)}, "
                                 f"eval IQM {self.last_iqm:.1f}", refresh=False)
        self.bar.update(self.step - self.bar.n)

    def log_estimate(self) -> None:
        """The whole of this process's run, at the first timed pieces' rates: logged once."""
        self.estimated = True
        eta = self.pace.eta(self.start_step)
        config = self.config
        evals = len(chunk_plan(self.start_step, config.steps, config.eval_every))
        device = jax.devices()[0]
        where = "CPU" if device.platform == "cpu" else device.device_kind
        self.log(f"estimate: about {format_duration(eta)} on this {where} for {len(self.seeds)} seeds x "
                 f"{config.steps - self.start_step:,} steps, plus {evals} evaluations (timed from the first one on)")

    def summarise(self) -> dict:
        rates = self.pace.seed_steps_per_s(len(self.seeds))
        return summary_of(self.config, self.run_dir, self.program, self.logger, self.status, self.step, self.failed, {
            "compile_s": self.compile_s, "train_s": self.train_s, "seed_steps_per_s": self.seed_steps_per_s,
            # this process's pieces only (a resumed run measures its own part)
            "warmup_seed_steps_per_s": rates["warmup"], "update_seed_steps_per_s": rates["update"],
            "eval_s": self.pace.eval_s})


def summary_of(config: TrainConfig, run_dir: str, program: TrainProgram, logger: metrics_lib.RunLogger,
               status: str, step: int, failed: dict, timing: dict) -> dict:
    """summary.json: where the run stands, its final and best evaluation, timing, devices, versions."""
    steps_logged, iqms, iqm_stds = logger.curve()
    layout = program.layout
    return {
        "run_dir": os.path.abspath(run_dir), "status": status, "task": config.task, "algo": config.algo,
        "seeds": list(program.seeds), "step": step, "steps": config.steps,
        "final": {
            "step": int(steps_logged[-1]) if len(steps_logged) else None,
            "iqm": float(iqms[-1]) if len(iqms) else None,
            "iqm_std": float(iqm_stds[-1]) if len(iqm_stds) else None,
            "returns": {str(s): r for s, r in logger.eval_history.get(step, {}).items()},
        },
        "best_iqm": float(np.max(iqms)) if len(iqms) else None,
        **(success_summary(logger, step) if logger.success else {}),
        "failed_seeds": failed, "nonfinite_policy": config.nonfinite, "timing": timing,
        "buffer_bytes": program.buffer_bytes(),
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
    for root, dirs, files in os.walk(run_dir, topdown=False):
        for name in files + dirs:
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


def add_stats(total: Optional[ChunkStats], stats: ChunkStats) -> ChunkStats:
    """Host-side sum of two pieces' stats (float sums in float64)."""
    widen = lambda a: np.asarray(a, np.float64) if np.issubdtype(np.asarray(a).dtype, np.floating) else np.asarray(a)
    stats = jax.tree_util.tree_map(widen, stats)
    return stats if total is None else jax.tree_util.tree_map(np.add, total, stats)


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
