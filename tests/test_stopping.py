"""Stopping a run at any moment leaves no dead end (the README's "Stopping and resuming").

A stop before the first checkpoint (the signal while compiling) ends with 130 / 143 and a message,
and a fresh run's directory is removed: the same command starts it again. A run killed before its
first checkpoint (its directory left behind) is started over by --resume. A stop in the first piece
checkpoints that step. A second signal stops at once, and the process exits without the abort that
tearing Python down under a compile that XLA still runs on its threads gave (glibc's "corrupted size
vs. prev_size", "pure virtual method called"). The in-process tests raise the signals inside the
program's compile; the command-line ones send them to a real process while XLA compiles.
"""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.training import checkpoint, config as config_lib, pacing, trainer

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "cli_worker.py")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    out = tmp_path_factory.mktemp("whole")
    result = fakes.run(fakes.small_config(out, steps=120, checkpoint_every=40))
    rows = {name: open(os.path.join(result.run_dir, name)).read() for name in ("eval.csv", "train.csv")}
    return result.host_state(), rows


class _SignalsWhileCompiling:
    """A program that raises `signals` at this process inside its compile (as a user's Ctrl-C lands)."""

    def __init__(self, program, *signals):
        self._program, self._signals = program, signals

    def __getattr__(self, name):
        return getattr(self._program, name)

    def compiled(self):
        for signum in self._signals:
            signal.raise_signal(signum)
        return self._program.compiled()


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_while_compiling_stops_when_compiling_ends_and_leaves_nothing(tmp_path, signum):
    config = fakes.small_config(tmp_path)
    program = _SignalsWhileCompiling(fakes.shared_program(config), signum)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    assert stopped.value.exit_code == 128 + signum and not stopped.value.at_once
    name = signal.Signals(signum).name
    assert str(stopped.value) == (f"stopped by {name} before training started, before the first checkpoint: nothing "
                                  f"to keep, so {tmp_path / 'run'} was removed; run the same command again to start over")
    assert not (tmp_path / "run").exists()
    assert fakes.run(config).summary["status"] == "finished"  # the same command (the same --name) starts it again


def test_a_removal_cut_short_leaves_a_directory_that_resume_starts_over(tmp_path, monkeypatch, uninterrupted):
    """A file that appears in the directory while a stop removes it (a writer's thread, at once):
    config.json is removed last, so what is left is a run that --resume starts over, as the message says."""
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    program = _SignalsWhileCompiling(fakes.shared_program(config), signal.SIGINT)
    rmdir = os.rmdir

    def rmdir_but_checkpoints(path):
        if os.path.basename(path) == "checkpoints":
            raise OSError(39, "Directory not empty", path)
        rmdir(path)

    monkeypatch.setattr(os, "rmdir", rmdir_but_checkpoints)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    monkeypatch.undo()
    run_dir = str(tmp_path / "run")
    assert str(stopped.value) == (f"stopped by SIGINT before training started, before the first checkpoint: "
                                  f"boxd-train --resume {run_dir} starts it over from step 0")
    assert fakes.tree_equal(fakes.run(config.replace(resume=run_dir)).host_state(), uninterrupted[0])


def test_a_signal_while_a_resume_compiles_keeps_its_checkpoint_untouched(tmp_path, uninterrupted):
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    fakes.run(config, stop_at_step=40)
    resume = config.replace(resume=str(tmp_path / "run"))
    program = _SignalsWhileCompiling(fakes.shared_program(config), signal.SIGTERM)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(resume, program=program, log=lambda _: None)
    assert stopped.value.exit_code == 143 and stopped.value.step == 40
    assert "the last checkpoint, of step 40, is in" in str(stopped.value) and "--resume" in str(stopped.value)
    assert checkpoint.completed_steps(str(tmp_path / "run")) == [40]
    assert fakes.tree_equal(fakes.run(resume).host_state(), uninterrupted[0])


def test_a_second_signal_stops_at_once(tmp_path):
    config = fakes.small_config(tmp_path)
    program = _SignalsWhileCompiling(fakes.shared_program(config), signal.SIGINT, signal.SIGINT)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    assert stopped.value.at_once and stopped.value.exit_code == 130
    assert str(stopped.value).startswith("stopped by SIGINT at once, before the first checkpoint: nothing to keep")
    assert not (tmp_path / "run").exists()


def test_a_stop_recorded_by_a_run_stands_for_the_command_around_it():
    """The command's handlers, restored after the run, take over the run's stop: one more signal
    (while the command prints that stop) is the second, and stops at once."""
    command = pacing.StopSignals(waiting_for="set-up")
    try:
        run = pacing.StopSignals()
        assert not run.requested
        signal.raise_signal(signal.SIGTERM)
        run.restore()
        assert command.signum == signal.SIGTERM
        with pytest.raises(pacing.StopNow):
            signal.raise_signal(signal.SIGINT)
    finally:
        command.restore()


def test_a_second_signal_ends_the_command_where_python_would_swallow_an_exception():
    """A signal that lands in a garbage-collector callback (JAX has one): an exception raised from
    the handler there is printed and dropped, and the process would go on. The command's handler
    ends the process instead, with 128 + signum and the line saying what was kept."""
    script = ("import gc, signal, sys\n"
              "from boxd_mjx.training import pacing\n"
              "stop = pacing.StopSignals(exit_at_once=True)\n"
              "stop.on_stop_now = lambda signum: 'KEPT: what the run kept'\n"
              "signal.raise_signal(signal.SIGINT)\n"
              "def in_gc(phase, info):\n"
              "    if phase == 'start':\n"
              "        gc.callbacks.remove(in_gc)\n"
              "        signal.raise_signal(signal.SIGINT)\n"
              "gc.callbacks.append(in_gc)\n"
              "gc.collect()\n"
              "print('went on after the second signal')\n")
    done = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 130, done.stdout + done.stderr
    assert "went on" not in done.stdout and "Traceback" not in done.stderr
    assert done.stderr.endswith("\nKEPT: what the run kept\n"), done.stderr


def test_a_run_killed_before_its_first_checkpoint_is_started_over_by_resume(tmp_path, uninterrupted):
    """What a kill -9 while compiling leaves (config.json and the lock, here also a logged evaluation
    without a checkpoint): --resume trains it from step 0, as the run never stopped."""
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40)
    run_dir = trainer.prepare_run_dir(config)
    with open(os.path.join(run_dir, ".lock"), "w") as f:
        f.write("pid=999999 host=elsewhere\n")
    with pytest.raises(config_lib.ConfigError, match="already holds a run; use --resume"):
        trainer.prepare_run_dir(config)
    with open(os.path.join(run_dir, "eval.csv"), "w", newline="") as f:
        f.write("step,seed,return\r\n40,0,-1.0\r\n40,1,-1.0\r\n40,2,-1.0\r\n")
    logs = []
    resumed = fakes.run(config.replace(resume=run_dir), logs)
    assert any("no checkpoint in" in line and "starting the run over from step 0" in line for line in logs), logs
    assert fakes.tree_equal(resumed.host_state(), uninterrupted[0])
    assert open(os.path.join(run_dir, "eval.csv")).read() == uninterrupted[1]["eval.csv"]  # the stale row is gone
    steps_and_seeds = lambda text: [line.split(",")[:2] for line in text.splitlines()]
    assert steps_and_seeds(open(os.path.join(run_dir, "train.csv")).read()) == steps_and_seeds(uninterrupted[1]["train.csv"])


def test_a_stop_in_the_first_piece_checkpoints_that_step(tmp_path, uninterrupted):
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, progress_every=10)
    program = fakes.SignalOnPiece(fakes.shared_program(config), n=1, signum=signal.SIGINT)
    with pytest.raises(trainer.Interrupted) as stopped:
        trainer.run(config, program=program, log=lambda _: None)
    assert stopped.value.step == 10 and "a checkpoint of that step is in" in str(stopped.value)
    assert checkpoint.completed_steps(str(tmp_path / "run")) == [10]
    assert fakes.tree_equal(fakes.run(config.replace(resume=str(tmp_path / "run"))).host_state(), uninterrupted[0])


# --- the command line, in a process of its own ------------------------------------------------

def _start(out, *flags):
    return subprocess.Popen([sys.executable, "-u", WORKER, str(out), "run", *flags], cwd=ROOT, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)


def _wait_for(process, prefix):
    """The output up to and including the first line starting with `prefix`."""
    seen = []
    for line in process.stdout:
        seen.append(line)
        if line.startswith(prefix):
            return "".join(seen)
    raise AssertionError(f"no line starting with {prefix!r}:\n" + "".join(seen))


def _signal_while_compiling(tmp_path, *signals, delay_s=0.3):
    """Starts the command with a real compile and sends `signals` once it compiles, each after the
    handler has said it took the one before (signals sent closer together would count once);
    (returncode, output)."""
    process = _start(tmp_path, "--no-compile-cache")
    out = _wait_for(process, "replay buffers:")  # the last line before the compile
    time.sleep(delay_s)
    for i, signum in enumerate(signals):
        process.send_signal(signum)
        if i + 1 < len(signals):
            out += _wait_for(process, f"{signal.Signals(signum).name}: stopping after")
    out += process.communicate(timeout=300)[0]
    return process.returncode, out


def test_cli_sigterm_while_compiling_exits_143_with_a_message_and_no_dead_end(tmp_path):
    code, out = _signal_while_compiling(tmp_path, signal.SIGTERM)
    assert code == 143, out
    assert "SIGTERM: stopping after set-up, before training starts" in out and "Traceback" not in out
    assert "stopped by SIGTERM before training started, before the first checkpoint: nothing to keep" in out
    assert not (tmp_path / "run").exists()


def test_cli_a_second_sigint_while_compiling_exits_at_once_without_an_abort(tmp_path):
    code, out = _signal_while_compiling(tmp_path, signal.SIGINT, signal.SIGINT)
    assert code == 130, out  # not -6 (abort) or -11: the process did not tear Python down under XLA's compile
    assert "stopped by SIGINT at once" in out and "Traceback" not in out, out
    if (tmp_path / "run").exists():  # stopped before the directory was made, or removed with nothing in it
        assert not checkpoint.completed_steps(str(tmp_path / "run"))


@pytest.mark.slow  # twelve processes, each compiling (~10 s each on a 2-core CPU)
@pytest.mark.parametrize("trial", range(12))
def test_cli_signals_at_random_moments_always_end_cleanly_and_resumably(tmp_path, trial):
    """One or two signals at a random moment from start-up to the first pieces: always 130 / 143 and
    a message, never an abort or a traceback, and the directory is gone or resumes to the end."""
    rng = np.random.default_rng(20261224 + trial)
    signals = [signal.SIGINT, signal.SIGTERM][trial % 2:trial % 2 + 1] * (1 + (trial % 3 == 0))
    process = _start(tmp_path, "--no-compile-cache")
    time.sleep(float(rng.uniform(0.5, 12.0)))
    for signum in signals:
        process.send_signal(signum)
        time.sleep(0.2)
    out = process.communicate(timeout=300)[0]
    summary = tmp_path / "run" / "summary.json"
    if summary.exists() and json.load(open(summary))["status"] == "finished":  # the signals met only its exit
        assert process.returncode in {0, 128 + signals[0], -signals[0]} and "Traceback" not in out, out
        return
    # A second signal in the last moments of the exit meets the default handlers (Python's finalisation
    # restores them): killed by it, which loses nothing the first stop had not already settled.
    assert process.returncode in {128 + signals[0], *([-signals[0]] if len(signals) > 1 else [])}, out
    assert "Traceback" not in out and ("stopped by" in out or "interrupted by" in out), out
    run_dir = tmp_path / "run"
    if run_dir.exists():
        resumed = subprocess.run([sys.executable, WORKER, str(tmp_path), "run", "--resume", str(run_dir),
                                  "--no-progress"], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert resumed.returncode == 0, resumed.stdout[-2000:] + resumed.stderr[-2000:]
        assert json.load(open(run_dir / "summary.json"))["status"] == "finished"
