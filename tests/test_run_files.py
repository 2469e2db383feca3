"""Nothing read back silently wrong, nothing half written: every file of a run directory goes
through one checked path (`boxd_mjx.training.files`).

A damaged config.json, eval.csv or train.csv, an unusable lock, a --config of the wrong types: each
is refused with exit code 2 and a message naming the file, the line and what to do, without a
traceback. A write that fails (a full disk, a small tmpfs here when this process may mount one)
ends with one such message, marks summary.json failed, and leaves the last checkpoint as it was and
resumable. No write goes through a symbolic link in policy/ or tb/. A checkpoint whose metadata
changed is caught like one whose arrays did, and orbax's failed reads leave no noise behind.
"""
import contextlib
import errno
import json
import os
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.tools import experiment, plot, train
from boxd_mjx.training import checkpoint, files, rundir

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(ROOT, "tests", "cli_worker.py")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    config = fakes.small_config(tmp_path_factory.mktemp("whole"), steps=120, checkpoint_every=40)
    return fakes.run(config).host_state()


@pytest.fixture(scope="module")
def stopped_run(tmp_path_factory):
    """A run stopped at step 80 of 120 (checkpoints 40 and 80), to copy and damage."""
    out = tmp_path_factory.mktemp("stopped")
    fakes.run(fakes.small_config(out, steps=120, checkpoint_every=40), stop_at_step=80)
    return out / "run"


@pytest.fixture
def run_dir(tmp_path, stopped_run):
    shutil.copytree(stopped_run, tmp_path / "run")
    return tmp_path / "run"


def _resume(run_dir, **kwargs):
    return fakes.run(fakes.small_config(run_dir.parent, steps=120, checkpoint_every=40).replace(resume=str(run_dir)),
                     **kwargs)


def _cli(argv, capsys):
    code = train.main(argv)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


@contextlib.contextmanager
def _tmpfs(path, size):
    """A tmpfs of `size` mounted at `path` (skips the test where this process may not mount one)."""
    os.makedirs(path, exist_ok=True)
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.decode().strip()[:100]})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


# --- config.json, --config ------------------------------------------------------------------

@pytest.mark.parametrize("damage, said", [
    (lambda text: text[: len(text) // 2], lambda path, line: f"{path} line "),
    (lambda text: text.replace('"hidden_sizes": [\n    8\n  ]', '"hidden_sizes": 128'),
     lambda path, line: f"{path} line {line}: hidden_sizes: 128 is not a list of integers"),
    (lambda text: "\x00\x13garbage", lambda path, line: f"{path} line 1 column 1: not valid JSON"),
], ids=["truncated", "hidden_sizes-128", "garbage"])
def test_a_damaged_config_json_is_refused_naming_the_file_and_line(run_dir, damage, said, capsys):
    path = run_dir / "config.json"
    text = path.read_text()
    line = text[: text.index('"hidden_sizes"')].count("\n") + 1
    path.write_text(damage(text))
    code, err = _cli(["--resume", str(run_dir)], capsys)
    assert code == 2 and f"error: {said(path, line)}" in err, err
    assert "summary.json" in err  # what to do: it holds a copy of the settings


def test_a_config_file_of_the_wrong_types_is_named(tmp_path, capsys):
    bad = tmp_path / "seeds.json"
    bad.write_text('{"seeds": 5}')
    code, err = _cli(["--config", str(bad), "--out", str(tmp_path / "out")], capsys)
    assert code == 2 and "seeds: 5 is not a string" in err and "empty" not in err, err
    assert not (tmp_path / "out").exists()


# --- eval.csv, train.csv ---------------------------------------------------------------------

@pytest.mark.parametrize("name", ["eval.csv", "train.csv"])
@pytest.mark.parametrize("garbage", ["0,1,this is no number\r\n", "garbage\r\n", "80,1"], ids=["cell", "row", "cut-off"])
def test_a_garbage_line_in_a_log_is_refused_before_compiling(run_dir, name, garbage):
    path = run_dir / name
    lines = path.read_bytes().decode().splitlines(keepends=True)
    line = 3 if garbage != "80,1" else len(lines) + 1
    damaged = lines[:2] + [garbage] + lines[2:] if garbage != "80,1" else lines + [garbage]
    path.write_bytes("".join(damaged).encode())
    logs = []
    with pytest.raises(files.RunFileError, match=rf"{name} line {line}: .*delete that line") as refused:
        _resume(run_dir, logs=logs)
    assert not any(entry.startswith("compiled") for entry in logs)
    assert path.read_bytes() == "".join(damaged).encode()  # nothing rewritten


def test_the_command_line_refuses_a_damaged_log_with_exit_2(run_dir, capsys):
    with open(run_dir / "eval.csv", "a", newline="") as f:
        f.write("garbage\r\n")
    code, err = _cli(["--resume", str(run_dir)], capsys)
    assert code == 2 and "eval.csv line" in err and "delete that line" in err, err


# --- the lock -------------------------------------------------------------------------------

def test_a_resume_on_a_read_only_mount_is_refused_naming_the_lock(tmp_path, stopped_run, capsys, monkeypatch):
    mount = tmp_path / "ro"
    with _tmpfs(mount, "4m"):
        shutil.copytree(stopped_run, mount / "run")
        if subprocess.run(["mount", "-o", "remount,ro", str(mount)], capture_output=True).returncode != 0:
            pytest.skip("cannot remount the tmpfs read-only")
        code, err = _cli(["--resume", str(mount / "run")], capsys)
        assert code == 2, err
        assert f"its lock {mount / 'run' / '.lock'} cannot be opened for writing (Read-only file system)" in err, err
        assert "copy it somewhere writable" in err


def test_an_unopenable_lock_is_a_clear_error(tmp_path, monkeypatch):
    real_open = os.open

    def refusing(path, *args, **kwargs):
        if str(path).endswith(rundir.LOCK_FILE):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), path)
        return real_open(path, *args, **kwargs)

    monkeypatch.setattr(rundir.os, "open", refusing)
    with pytest.raises(rundir.RunDirError, match="cannot be opened for writing .Read-only file system."):
        rundir.RunLock(str(tmp_path))


# --- checkpoints: their metadata, orbax's failed reads ----------------------------------------

def _meta_file(run_dir, step):
    return run_dir / "checkpoints" / str(step) / "meta" / "metadata"


def test_an_edited_checkpoint_record_is_caught_and_the_older_one_resumes_exactly(run_dir, uninterrupted):
    path = _meta_file(run_dir, 80)
    meta = json.loads(path.read_text())
    meta["extra"]["train_s"] = 12345.0
    path.write_text(json.dumps(meta))
    logs = []
    resumed = _resume(run_dir, logs=logs)
    warning = next(line for line in logs if line.startswith("WARNING"))
    assert "checkpoints/80: its metadata" in warning and "does not match the hash" in warning
    assert fakes.tree_equal(resumed.host_state(), uninterrupted)


def test_when_no_checkpoint_verifies_the_hint_offers_none_of_them(run_dir):
    fakes.run(fakes.small_config(run_dir.parent, steps=120, checkpoint_every=40).replace(resume=str(run_dir)),
              stop_at_step=120)  # a third checkpoint, at 120
    for step in (40, 80, 120):
        _meta_file(run_dir, step).write_bytes(np.random.default_rng(step).bytes(200))
    (run_dir / "summary.json").unlink()  # else the finished run's resume has nothing to read or train
    with pytest.raises(checkpoint.CheckpointCorrupt) as refused:
        _resume(run_dir)
    text = str(refused.value)
    assert "none of the 3 checkpoints" in text and "move" in text and "starts over" in text
    assert "resume from an earlier one" not in text and "[40, 80]" not in text


def test_a_failed_orbax_read_leaves_no_event_loop_noise(tmp_path):
    """Orbax closed its event loop while tensorstore still completed the other arrays' reads: one
    'RuntimeError: Event loop is closed' per array. The loop is now closed once they have ended."""
    rng = np.random.default_rng(0)  # incompressible: the arrays' reads take a moment
    state = {f"a{i:03d}": rng.standard_normal(4096, dtype=np.float32) for i in range(150)}
    saver = checkpoint.Checkpointer(str(tmp_path), {"x": 1})
    saver.save(10, state)
    saver.close()
    data = tmp_path / "checkpoints" / "10" / "state" / "d"
    for path in data.iterdir():
        os.truncate(path, path.stat().st_size // 2)
    abstract = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
    unraisable = []
    hook, sys.unraisablehook = sys.unraisablehook, unraisable.append
    try:
        with pytest.raises(checkpoint.CheckpointCorrupt):
            checkpoint.Checkpointer(str(tmp_path), {"x": 1}, create=False).restore(abstract)
        import gc
        import time

        time.sleep(1.0)  # tensorstore completes the abandoned reads on its own threads
        gc.collect()
    finally:
        sys.unraisablehook = hook
    assert not [u for u in unraisable if "Event loop is closed" in str(u.exc_value)], unraisable[:3]


# --- a write that fails -------------------------------------------------------------------------

def test_an_append_that_fails_leaves_no_half_row(tmp_path, monkeypatch):
    path = str(tmp_path / "eval.csv")
    files.append_text(path, "step,seed,return\r\n")
    real_write = os.write

    def half_then_full(fd, data):
        real_write(fd, bytes(data[:5]))
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(files.os, "write", half_then_full)
    with pytest.raises(files.WriteError, match="could not write .*eval.csv: the disk is full"):
        files.append_text(path, "40,0,-1.5\r\n")
    assert open(path, "rb").read() == b"step,seed,return\r\n"


def test_a_failed_write_marks_the_summary_and_keeps_the_checkpoint_resumable(run_dir, uninterrupted, monkeypatch):
    real = files.write_bytes

    def policy_fails(path, data):
        if path.endswith("actors.msgpack"):
            raise files.WriteError(path, OSError(errno.ENOSPC, os.strerror(errno.ENOSPC)))
        return real(path, data)

    monkeypatch.setattr(files, "write_bytes", policy_fails)
    with pytest.raises(files.WriteError) as failed:
        _resume(run_dir)
    text = str(failed.value)
    assert text.startswith(f"could not write {run_dir}/policy/actors.msgpack: the disk is full (summary.json says so)")
    assert f"The last checkpoint, of step 80, is untouched" in text and f"--resume {run_dir}" in text
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"].startswith("failed: could not write") and summary["step"] == 120
    assert checkpoint.completed_steps(str(run_dir)) == [40, 80]
    monkeypatch.undo()
    assert fakes.tree_equal(_resume(run_dir).host_state(), uninterrupted)


def test_a_failed_checkpoint_write_leaves_no_temporary_directory(run_dir, monkeypatch):
    saver = checkpoint.Checkpointer(str(run_dir), {"x": 1})

    def fails(step, *args, **kwargs):  # orbax's own wrapping of tensorstore's ENOSPC, after it made its directory
        os.makedirs(os.path.join(saver.directory, f"{step}.orbax-checkpoint-tmp", "state"))
        raise ValueError('RESOURCE_EXHAUSTED: Error writing "00002/0.0" in OCDBT database')

    monkeypatch.setattr(saver._manager, "save", fails)
    with pytest.raises(files.WriteError, match=r"checkpoints/120: the disk is full"):
        saver.save(120, {"a": np.zeros(3)})
    assert sorted(os.listdir(saver.directory)) == ["40", "80"]


def test_a_full_disk_ends_with_one_message_and_the_last_checkpoint_resumes_exactly(tmp_path, uninterrupted, capfd):
    """On a 300 kB tmpfs the third checkpoint no longer fits: the run ends there, and the first two resume."""
    with _tmpfs(tmp_path / "small", "300k") as out:
        config = fakes.small_config(out, steps=120, checkpoint_every=40)
        with pytest.raises(files.WriteError) as failed:
            fakes.run(config)
        run_dir = out / "run"
        steps = checkpoint.completed_steps(str(run_dir))
        text = str(failed.value)
        assert "the disk is full (summary.json says so)" in text and steps, text
        assert f"The last checkpoint, of step {steps[-1]:,}, is untouched" in text
        assert json.loads((run_dir / "summary.json").read_text())["status"].startswith("failed: could not write")
        assert not [n for n in os.listdir(run_dir / "checkpoints") if not n.isdigit()]  # no half checkpoint left
        noise = capfd.readouterr().err
        assert "Traceback" not in noise and "Event loop is closed" not in noise, noise[-2000:]
        shutil.copytree(run_dir, tmp_path / "copy" / "run")
    resumed = fakes.run(config.replace(out=str(tmp_path / "copy"), resume=str(tmp_path / "copy" / "run")))
    assert fakes.tree_equal(resumed.host_state(), uninterrupted)


def test_the_command_line_on_a_full_disk_prints_one_message_and_exits_2(tmp_path):
    with _tmpfs(tmp_path / "small", "200k") as out:
        done = subprocess.run([sys.executable, WORKER, str(out), "run", "--steps", "400"], cwd=ROOT,
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 2, done.stdout[-2000:] + done.stderr[-3000:]
        assert "Traceback" not in done.stderr and "Event loop" not in done.stderr, done.stderr[-3000:]
        errors = [line for line in done.stderr.splitlines() if line.strip()]
        assert len(errors) == 1 and errors[0].startswith("error: could not write") and "the disk is full" in errors[0], \
            done.stderr[-3000:]


# --- symbolic links in policy/ and tb/ ----------------------------------------------------------

@pytest.mark.parametrize("entry", ["policy", "tb", "policy/actors.msgpack"])
def test_a_link_anywhere_in_the_run_directory_is_refused_before_training(run_dir, tmp_path, entry):
    outside = tmp_path / "outside"
    target = run_dir / entry
    shutil.move(str(target), str(outside))
    os.symlink(outside, target)
    before = sorted(p.name for p in outside.iterdir()) if outside.is_dir() else outside.read_bytes()
    logs = []
    with pytest.raises(rundir.UnsafePathError, match=f"{entry} is a symbolic link"):
        _resume(run_dir, logs=logs)
    assert not any(line.startswith("compiled") for line in logs)
    after = sorted(p.name for p in outside.iterdir()) if outside.is_dir() else outside.read_bytes()
    assert after == before


def test_the_writers_refuse_a_linked_policy_or_tb_directory(tmp_path):
    from boxd_mjx.training import policy, tensorboard

    outside = tmp_path / "outside"
    outside.mkdir()
    for name in ("policy", "tb"):
        os.symlink(outside, tmp_path / name)
    actors = {"task": {"params": {"Dense_0": {"kernel": np.zeros((1, 2, 8), np.float32)}}}}
    with pytest.raises(rundir.UnsafePathError):
        policy.export(str(tmp_path), actors, task="point_mass-easy", algo="td3", seeds=[0], step=0, obs_size=2,
                      action_size=2, hidden_sizes=(8,))
    with pytest.raises(rundir.UnsafePathError):
        tensorboard.TensorBoardLog(str(tmp_path)).write(0, {"eval/iqm": 1.0})
    assert not list(outside.iterdir())


# --- the tools ----------------------------------------------------------------------------------

def test_plot_refuses_zero_resamples(stopped_run, tmp_path, capsys):
    assert plot.main([str(stopped_run), "--reps", "0", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--reps 0: the bootstrap needs at least 1 resample" in err and "Traceback" not in err


def test_plot_names_a_damaged_eval_csv(run_dir, tmp_path, capsys):
    with open(run_dir / "eval.csv", "a") as f:
        f.write("40,x,1\r\n")
    assert plot.main([str(run_dir), "--out", str(tmp_path)]) == 2
    assert "eval.csv line" in capsys.readouterr().err


def test_experiment_refuses_an_out_it_cannot_create(capsys):
    code = experiment.main(["--tasks", "cartpole-balance", "--algos", "td3", "--steps", "100", "--out", "/proc/x",
                            "--", "--warmup", "10"])
    err = capsys.readouterr().err
    assert code == 2 and "--out '/proc/x': cannot create the experiment's directory" in err and "Traceback" not in err


def test_experiment_names_a_damaged_summary(tmp_path, capsys):
    pair = tmp_path / "cartpole-balance_td3"
    pair.mkdir()
    (pair / "summary.json").write_text('{"status": "fini')
    code = experiment.main(["--tasks", "cartpole-balance", "--algos", "td3", "--steps", "100", "--out", str(tmp_path),
                            "--", "--warmup", "10"])
    err = capsys.readouterr().err
    assert code == 2 and f"{pair / 'summary.json'} line 1 column" in err and "delete it" in err, err


def test_render_writes_into_a_directory_given_as_out(tmp_path):
    from boxd_mjx.tools import render

    (tmp_path / "videos").mkdir()
    assert render.video_path(str(tmp_path / "videos"), "RUN", 3) == str(tmp_path / "videos" / "render_seed3.mp4")
    assert render.video_path(None, "RUN", 3) == "RUN/render_seed3.mp4"
    assert render.video_path(str(tmp_path / "a.gif"), "RUN", 3) == str(tmp_path / "a.gif")
    with pytest.raises(render.RenderError, match=r"give a \.mp4 or \.gif path, or a directory"):
        render.video_path(str(tmp_path / "a.avi"), "RUN", 3)
