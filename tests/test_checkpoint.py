"""Checkpoints: exact round trip (empty leaves and keys too), pruning, atomicity, clear errors."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from boxd_mjx.training import checkpoint


@struct.dataclass
class Toy:
    params: dict
    key: jax.Array
    empty: jax.Array  # like MJX's zero-size Data fields, which orbax refuses to write
    step: jax.Array


def toy(seed=0, width=3):
    k = jax.random.PRNGKey(seed)
    return Toy(
        params={"w": jax.random.normal(k, (2, width)), "b": jnp.arange(width, dtype=jnp.float32) / 7},
        key=jax.random.split(k, 4),
        empty=jnp.zeros((4, 0)),
        step=jnp.asarray(11, jnp.int32),
    )


def abstract(tree):
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), tree)


def leaves_equal(a, b):
    return all(np.array_equal(np.asarray(x), np.asarray(y)) and np.asarray(x).dtype == np.asarray(y).dtype
               for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))


def test_round_trip_is_bitwise(tmp_path):
    state = toy()
    ckpt = checkpoint.Checkpointer(str(tmp_path), {"a": 1})
    ckpt.save(100, state, {"train_s": 1.5})
    restored, step, extra = ckpt.restore(abstract(state))
    assert step == 100 and extra == {"train_s": 1.5}
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(state)
    assert leaves_equal(restored, state) and restored.empty.shape == (4, 0)


def test_keeps_the_last_few_and_restores_the_latest(tmp_path):
    ckpt = checkpoint.Checkpointer(str(tmp_path), {}, keep=2)
    for step in (10, 20, 30):
        ckpt.save(step, toy(step))
    assert ckpt.steps() == [20, 30]
    restored, step, _ = ckpt.restore(abstract(toy()))
    assert step == 30 and leaves_equal(restored, toy(30))
    restored, step, _ = ckpt.restore(abstract(toy()), step=20)
    assert leaves_equal(restored, toy(20))


def test_unfinished_temporary_checkpoint_is_ignored(tmp_path):
    ckpt = checkpoint.Checkpointer(str(tmp_path), {})
    ckpt.save(10, toy())
    ckpt.close()
    # What a process killed mid-save leaves: orbax's temporary directory, never renamed into place.
    os.makedirs(tmp_path / "checkpoints" / "20.orbax-checkpoint-tmp-123" / "state")
    reopened = checkpoint.Checkpointer(str(tmp_path), {})
    assert reopened.steps() == [10]
    _, step, _ = reopened.restore(abstract(toy()))
    assert step == 10


def test_clear_errors(tmp_path):
    ckpt = checkpoint.Checkpointer(str(tmp_path), {"hidden": [32]})
    with pytest.raises(checkpoint.CheckpointError, match="no completed checkpoint"):
        ckpt.restore(abstract(toy()))
    ckpt.save(5, toy())
    with pytest.raises(checkpoint.CheckpointError, match="no checkpoint for step 6"):
        ckpt.restore(abstract(toy()), step=6)
    other = checkpoint.Checkpointer(str(tmp_path), {"hidden": [64]})
    with pytest.raises(checkpoint.CheckpointError, match=r"different config:\n  hidden: \[32\] \(checkpoint\) vs \[64\] \(now\)"):
        other.restore(abstract(toy()))
    with pytest.raises(checkpoint.CheckpointError, match="differently shaped training state"):
        ckpt.restore(abstract(toy(width=4)))
    # Arrays deleted from a completed checkpoint.
    state_dir = tmp_path / "checkpoints" / "5" / "state"
    for root, _, files in os.walk(state_dir):
        for name in files:
            if not name.startswith("_"):
                os.remove(os.path.join(root, name))
    with pytest.raises(checkpoint.CheckpointError, match="incomplete or unreadable"):
        ckpt.restore(abstract(toy()))


def test_config_mismatches_lists_every_field():
    lines = checkpoint.config_mismatches({"a": 1, "b": 2}, {"a": 1, "b": 3, "c": 4})
    assert lines == ["b: 2 (checkpoint) vs 3 (now)", "c: '<absent>' (checkpoint) vs 4 (now)"]


def test_an_identity_written_by_an_older_version_is_upgraded_before_the_comparison(tmp_path):
    from boxd_mjx.training import config

    state = toy()
    checkpoint.Checkpointer(str(tmp_path), {"boxd_fuse": False, "steps": 5}).save(10, state)  # before "auto"
    now = config.upgrade({"boxd_fuse": "off", "steps": 5})  # as upgrade() writes it
    assert now["schedule_steps"] is None and now["batch_size"] == 256 and now["oac_beta_ub"] is None
    with pytest.raises(checkpoint.CheckpointError, match="boxd_fuse: False \\(checkpoint\\) vs 'off' \\(now\\)"):
        checkpoint.Checkpointer(str(tmp_path), now, create=False).check(abstract(state))
    restored, step, _ = checkpoint.Checkpointer(str(tmp_path), now, create=False, upgrade=config.upgrade).restore(
        abstract(state))
    assert step == 10 and leaves_equal(restored, state)
    with pytest.raises(checkpoint.CheckpointError, match="boxd_fuse: 'off' \\(checkpoint\\) vs 'on' \\(now\\)"):
        checkpoint.Checkpointer(str(tmp_path), {**now, "boxd_fuse": "on"}, create=False,
                                upgrade=config.upgrade).check(abstract(state))


FIXTURES = os.path.join(os.path.dirname(__file__), "fixtures")


def test_a_run_written_before_the_trainer_redesign_resumes_and_ends_as_it_would_have(tmp_path):
    """tests/fixtures/old_run was written by the trainer before its redesign (its config.json and
    checkpoint identity still have the removed gating field) and stopped at step 80 of 120. Resumed
    now, it ends as the old code's uninterrupted run ended (old_run_expected.npz, whose arrays hash
    to what that run recorded in old_run_expected.json): to tests/recordings.py's tolerances, since
    the recording's bits are those of the CPU that made it."""
    import json
    import shutil

    import recordings
    import trainer_fakes as fakes
    from boxd_mjx.training import trainer

    run_dir = tmp_path / "old_run"
    shutil.copytree(os.path.join(FIXTURES, "old_run"), run_dir)
    assert json.load(open(run_dir / "config.json"))["gating"] == "select"
    expected = json.load(open(os.path.join(FIXTURES, "old_run_expected.json")))
    want = recordings.load_arrays(os.path.join(FIXTURES, "old_run_expected.npz"))
    assert recordings.hashes(want) == expected["state"]
    config = fakes.small_config(tmp_path, steps=120, checkpoint_every=40, resume=str(run_dir))
    result = trainer.run(config, build=lambda c: fakes.shared_program(c, as_train_py=True), log=lambda _: None)
    final = recordings.flatten(result.host_state())
    # The recording predates the leaves added since (the chunk's running sums): they restored as zeros.
    added = [path for path in final if path.startswith(checkpoint.ADDED_LEAVES)]
    assert added and not any(path in want for path in added)
    comparison = recordings.compare_leaves({p: x for p, x in final.items() if p not in added}, want)
    problems = recordings.compare_eval_csv(open(run_dir / "eval.csv").read(), expected["eval_csv"]) + comparison.problems
    assert not problems, recordings.message("the resumed pre-redesign run", problems, comparison, expected["recorded_on"])
