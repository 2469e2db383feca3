"""The host loop: `run(config)` trains a config end to end in a run directory.

    config  -> resume.settle      a resume: the run's config.json with the request's changes, checked
            -> build.build        settled (checked, defaults filled), env / learner / schedule / layout made
            -> program.make_train the compiled chunk, init and evaluation
            -> the loop below     per chunk of eval_every steps: train in pieces, report non-finite
                                  seeds, evaluate, export the policy, log, checkpoint

A run directory holds config.json (the settled config), eval.csv, train.csv, summary.json,
curve.png, policy/ and checkpoints/ (`boxd_mjx.training.metrics`); a goal task's (the PointMazes') also
record each seed's success rate. A resume (`--resume DIR`) takes the
run's config for every setting the request does not give, refuses a conflicting one (`resume`), verifies the newest
checkpoint before compiling (falling back to an older one unless `resume_strict`) and replays the
same chunk boundaries, so it ends bitwise equal to an uninterrupted run. SIGINT or SIGTERM stops
after the running piece with a checkpoint of that exact step (`pacing.Interrupted`).
"""
from __future__ import annotations

import collections
import dataclasses
import datetime
import os
import platform as platform_lib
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
from boxd_mjx.training import scoring
from boxd_mjx.training import metrics as metrics_lib
from boxd_mjx.training import policy as policy_lib
from boxd_mjx.training import resume as resume_lib
from boxd_mjx.training import rundir as rundir_lib
from boxd_mjx.training.config import TrainConfig
from boxd_mjx.training.pacing import Interrupted, Pace, StopSignals, chunk_plan, format_duration, piece_length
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
    if resuming:
        config = resume_lib.settle(config, given)
    parts = None
    if program is None and build is None:
        parts = build_lib.build(config)  # every check before anything is made or compiled
        config = parts.config
    else:
        config = build_lib.settle(config)
    run_dir = config.resume if resuming else prepare_run_dir(config)
    lock = rundir_lib.RunLock(run_dir)  # one process per run directory, from here to the exit
    if lock.describe_previous():
        log(lock.describe_previous())
    try:
        _log_settled(requested, config, resuming=resuming, log=log)
        if program is None:
            program = build(config) if build is not None else make_train(parts)
        return _train(program, config, run_dir, resuming, stop_at_step=stop_at_step, log=log,
                      keep_state=keep_state)
    except BaseException:
        # A fresh run that failed before its first evaluation leaves no half-made directory behind.
        checkpoints = os.path.join(run_dir, checkpoint_lib.CHECKPOINT_DIR)
        if (not resuming and not os.path.exists(os.path.join(run_dir, metrics_lib.EVAL_FILE))
                and not (os.path.isdir(checkpoints) and os.listdir(checkpoints))):
            _remove_run_dir(run_dir)
        raise
    finally:
        lock.release()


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


def _train(program: TrainProgram, config: TrainConfig, run_dir: str, resuming: bool, *,
           stop_at_step: Optional[int], log: Callable[[str], None], keep_state: bool) -> RunResult:
    """The body of `run`, inside the run directory's lock."""
    seeds, layout = list(program.seeds), program.layout
    physics = getattr(getattr(program.env, "unwrapped", program.env), "backend", "?")
    log(f"{'resuming' if resuming else 'training'} {config.algo} on {config.task} ({physics} physics), "
        f"seeds {config.seeds}: outputs in {os.path.abspath(run_dir)}")
    log(layout.describe())
    # Memory, before compiling anything: each device holds its own block of seeds' buffers.
    report = buffer_lib.check_fits(layout.seeds_per_device, config.buffer_size, program.obs_size, program.action_size)
    log(report if layout.num_devices == 1 else f"per device: {report}")

    logger = metrics_lib.RunLogger(run_dir, f"{config.task} / {config.algo} ({len(seeds)} seeds)",
                                   tensorboard=config.tensorboard, success=program.with_success)
    checkpointer = checkpoint_lib.Checkpointer(run_dir, config.identity(), keep=config.keep_checkpoints,
                                               upgrade=config_lib.upgrade)
    previous = {"train_s": 0.0, "failed": {}}
    if resuming:  # read and verify (hashes) before compiling: a corrupt newest one falls back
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
        state, start_step = program.init(program.seed_array()), 0
        # A program may serve configs that differ only in these two leaves (see TrainState).
        state = state.replace(warmup=program.steps_array(config.warmup),
                              total_steps=program.steps_array(config.schedule_horizon))
    failed: dict[str, dict] = dict(previous.get("failed", {}))
    train_s = float(previous.get("train_s", 0.0))
    pace = Pace(config.warmup, config.steps, config.eval_every)
    step, last_checkpoint, seed_steps_per_s = start_step, start_step, float("nan")
    status, last_iqm = "running", float("nan")

    def summarise() -> dict:
        rates = pace.seed_steps_per_s(len(seeds))
        return summary_of(config, run_dir, program, logger, status, step, failed, {
            "compile_s": compile_s, "train_s": train_s, "seed_steps_per_s": seed_steps_per_s,
            # this process's pieces only (a resumed run measures its own part)
            "warmup_seed_steps_per_s": rates["warmup"], "update_seed_steps_per_s": rates["update"],
            "eval_s": pace.eval_s})

    bar = None
    if config.progress:  # tqdm's own rate would average warm-up and updating steps; Pace keeps them apart
        bar = tqdm(total=config.steps, initial=start_step, unit="step", dynamic_ncols=True, desc=config.algo,
                   bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}{postfix}]")

    def show(evals_done: bool) -> None:
        eta, rate = pace.eta(step, evals_done), pace.seed_steps_per_s(len(seeds))
        current = rate["update"] if step > config.warmup and rate["update"] else rate["warmup"]
        bar.set_postfix_str(f"{current or float('nan'):,.0f} seed-steps/s, "
                            f"ETA {'?' if eta is None else tqdm.format_interval(eta)}, eval IQM {last_iqm:.1f}",
                            refresh=False)
        bar.update(step - bar.n)

    last_save = time.perf_counter()

    def save() -> None:
        nonlocal last_save
        checkpointer.save(step, program.host_state(state), {"train_s": train_s, "failed": failed})
        last_save = time.perf_counter()

    def checkpoint_due() -> bool:  # --checkpoint-minutes: a checkpoint between evaluations too
        return (config.checkpoint_minutes is not None
                and time.perf_counter() - last_save >= 60 * config.checkpoint_minutes)

    def log_estimate() -> None:
        eta = pace.eta(start_step)  # the whole of this process's run, at the first piece's rate
        if eta is not None:
            evals = len(chunk_plan(start_step, config.steps, config.eval_every))
            device = jax.devices()[0]
            where = "CPU" if device.platform == "cpu" else device.device_kind
            log(f"estimate: about {format_duration(eta)} on this {where} for {len(seeds)} seeds x "
                f"{config.steps - start_step:,} steps, plus {evals} evaluations (timed from the first one on)")

    def interrupt() -> None:  # SIGINT / SIGTERM: a checkpoint of this exact step, then exit
        nonlocal status
        if checkpointer.latest_step() != step:
            save()
        status = f"interrupted ({stop.name})"
        logger.write_summary(summarise())
        raise Interrupted(stop.signum, step, run_dir)

    estimated = False
    stop = StopSignals()
    log(f"training from step {start_step:,}; Ctrl-C (or SIGTERM) stops after the running piece, with a checkpoint")
    try:
        for length in chunk_plan(start_step, config.steps, config.eval_every):
            # TRAIN one chunk in pieces (the state is donated: only the returned one is valid). One
            # piece stays queued behind the running one, so the device never waits on the host.
            tick = time.perf_counter()
            chunk_stats, last, end, queued, dispatched_to = None, tick, step + length, collections.deque(), step
            paused = 0.0  # seconds spent on mid-chunk checkpoints
            while dispatched_to < end or queued:
                # A stop request, or a checkpoint due by the clock, lets the queue drain to a step to save at.
                while dispatched_to < end and len(queued) < 2 and not (stop.requested or (queued and checkpoint_due())):
                    piece = piece_length(pace, dispatched_to, end, config.progress_every)
                    state, stats = run_chunk(state, program.steps_array(piece))
                    queued.append((piece, stats))
                    dispatched_to += piece
                if not queued:
                    break
                piece, stats = queued.popleft()
                stats = program.host_seeds(stats)  # the gather blocks until this piece is done
                now = time.perf_counter()
                if step != start_step:  # the program's first run carries one-off costs: not a rate
                    pace.add(step, piece, now - last)
                step, last = step + piece, now
                chunk_stats = add_stats(chunk_stats, stats)
                if not estimated and pace.eta(start_step) is not None:
                    log_estimate()
                    estimated = True
                if not queued and not stop.requested and checkpoint_due() and step < end:
                    save()  # mid-chunk: a resume replays this chunk's rest (train.csv's row: from here)
                    paused += time.perf_counter() - last
                    last = time.perf_counter()
                if bar is not None:
                    show(evals_done=False)
            train_s += last - tick - paused
            if stop.requested and step < end:  # mid-chunk; a stop as the chunk ends waits for its evaluation
                interrupt()
            seed_steps_per_s = len(seeds) * length / (last - tick - paused)

            # NON-FINITE seeds, reported once with their seed and step
            failed_step, failed_reason = program.host_seeds((state.seeds.failed_step, state.seeds.failed_reason))
            newly_failed = [i for i, s in enumerate(seeds) if failed_step[i] >= 0 and str(s) not in failed]
            for i in newly_failed:
                reasons = [name for bit, name in NONFINITE_REASONS.items() if failed_reason[i] & bit]
                failed[str(seeds[i])] = {"step": int(failed_step[i]), "reason": ", ".join(reasons)}
                log(f"WARNING: seed {seeds[i]} produced a non-finite {' and '.join(reasons)} at step "
                    f"{int(failed_step[i]):,}; " + ("its learner is frozen at its last finite state, the other "
                    "seeds go on" if config.nonfinite == "freeze" else "stopping the run"))

            # EVALUATE, export the policy, LOG
            tick = time.perf_counter()
            scores = program.host_seeds(evaluate(state))
            pace.eval_s = time.perf_counter() - tick
            success = None if scores.success is None else scoring.success_rate(scores.success)
            aggregate = logger.log_eval(step, seeds, scores.returns.mean(axis=1), success)
            last_iqm = aggregate["iqm"]
            actors = program.host_seeds(policy_lib.actors_of(state.seeds.learner, program.learner.dual))
            policy_lib.export(run_dir, actors, task=config.task, algo=config.algo, seeds=seeds, step=step,
                              obs_size=program.obs_size, action_size=program.action_size,
                              **policy_lib.actor_shape(program.learner.config))
            means = chunk_means(chunk_stats)
            means["failed_step"] = failed_step
            logger.log_train(step, seeds, means, {"charts/seed_steps_per_s": seed_steps_per_s})
            logger.plot()

            if newly_failed and config.nonfinite == "stop":
                status = "stopped: non-finite values"
                logger.write_summary(summarise())
                latest = checkpointer.latest_step()
                raise NonFiniteError(
                    f"seeds {[seeds[i] for i in newly_failed]} went non-finite "
                    f"({', '.join(f'seed {seeds[i]} at step {int(failed_step[i]):,}' for i in newly_failed)}); "
                    + (f"the last good checkpoint is step {latest:,} in {checkpointer.directory}"
                       if latest is not None else "no checkpoint was written before it"))

            # CHECKPOINT at the first chunk end past each multiple of checkpoint_every, and at the end
            if step == config.steps or step // config.checkpoint_every > last_checkpoint // config.checkpoint_every:
                save()
                last_checkpoint = step
            status = "finished" if step == config.steps else "running"
            logger.write_summary(summarise())
            if bar is not None:
                show(evals_done=True)
            else:  # a log without the bar (a batch job, a log file) gets one line per evaluation
                eta = pace.eta(step, True)
                log(f"step {step:,}/{config.steps:,}: eval IQM {last_iqm:.1f} (IQM-std {aggregate['iqm_std']:.1f}), "
                    f"{seed_steps_per_s:,.0f} seed-steps/s, "
                    + ("done" if step == config.steps else f"ETA {'?' if eta is None else format_duration(eta)}"))
            if stop.requested and step < config.steps:  # the chunk was complete: its evaluation is logged
                interrupt()
            if stop_at_step is not None and step >= stop_at_step:
                break
    finally:
        stop.restore()
        if bar is not None:
            bar.close()
        checkpointer.close()
        logger.close()
    if step == config.steps:
        status = "finished"
    summary = summarise()
    logger.write_summary(summary)
    return RunResult(run_dir=run_dir, summary=summary, state=state if keep_state else None, program=program)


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
    metrics_lib.write_json(os.path.join(run_dir, metrics_lib.CONFIG_FILE), config.replace(resume=None).to_dict())
    return run_dir


def _remove_run_dir(run_dir: str) -> None:
    """Deletes what a failed start wrote (config.json, the lock, an empty checkpoints/), no links."""
    for root, dirs, files in os.walk(run_dir, topdown=False):
        for name in files + dirs:
            path = os.path.join(root, name)
            if os.path.islink(path) or os.path.isfile(path):
                os.unlink(path)
            else:
                os.rmdir(path)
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
