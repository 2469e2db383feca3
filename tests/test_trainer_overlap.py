"""`overlap=True`: the update samples the buffer before the step's transition is added and sits
between the two halves of the env step. On the host backend the split changes nothing but timing;
the order change itself is real."""
import jax
import pytest
import numpy as np
from brax.envs.base import Wrapper

import envs
import trainer_fakes as fakes
import xla_codegen
from boxd_mjx.training import build, program as program_lib, trainer


def _leaves_equal(a, b) -> bool:
    return all(np.array_equal(np.asarray(x), np.asarray(y)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


class _OnePhase(Wrapper):
    """The env with its two-phase step hidden: `envs.wrappers.step_begin` then steps it whole."""


def _host_program(config, hide_two_phase: bool):
    raw = envs.make("cartpole-balance", backend="mujoco")
    inner = _OnePhase(raw) if hide_two_phase else raw
    env = envs.wrappers.wrap(inner, episode_length=config.episode_length, batched=True)
    # The two programs' bits are compared: compiled as train.py compiles.
    return program_lib.make_train(build.build(config, env=env, eval_env=raw), compiler_options=xla_codegen.jit_options(True))


def test_overlapped_host_step_equals_the_unsplit_step(tmp_path):
    config = fakes.small_config(tmp_path, task="cartpole-balance", backend="mujoco", overlap=True, steps=80,
                                episode_length=30, seeds="0-1")
    results = []
    for name, hide in (("split", False), ("whole", True)):
        results.append(trainer.run(config.replace(name=name), build=lambda c, h=hide: _host_program(c, h), log=lambda _: None))
    split, whole = results
    assert _leaves_equal(jax.device_get(split.state), jax.device_get(whole.state))
    assert open(tmp_path / "split" / "eval.csv").read() == open(tmp_path / "whole" / "eval.csv").read()


def test_overlap_changes_only_what_the_update_samples(tmp_path):
    base = fakes.small_config(tmp_path, buffer_size=200)  # holds every step: warm-up slots kept
    plain = trainer.run(base.replace(name="plain"), build=fakes.shared_program, log=lambda _: None)
    over = trainer.run(base.replace(name="over", overlap=True), build=fakes.shared_program, log=lambda _: None)
    # The same transitions are stored (the env and the random warm-up actions do not depend on the
    # order), but the learners differ once updates start.
    warm = base.warmup
    np.testing.assert_array_equal(np.asarray(over.state.seeds.buffer.obs)[:, :warm],
                                  np.asarray(plain.state.seeds.buffer.obs)[:, :warm])
    assert not _leaves_equal(jax.device_get(over.state.seeds.learner), jax.device_get(plain.state.seeds.learner))


def _buffer_copies(tmp_path, overlap: bool, seeds: str = "0-2") -> int:
    import re

    config = fakes.small_config(tmp_path, buffer_size=4999, overlap=overlap, seeds=seeds)  # 4999: a unique shape
    hlo = fakes.make_program(config).compiled()[0].as_text()
    return len([line for line in hlo.splitlines() if re.search(r"= f32\[\d+,4999(,2)?\]\{[^}]*\} copy\(", line)])


@pytest.mark.parametrize("overlap,seeds", [(False, "0-2"), (False, "0"), (True, "0-2")])
def test_the_loop_updates_the_buffer_in_place(tmp_path, overlap, seeds):
    """A step's minibatch is gathered at the end of the step before (`step.prefetch`): gathered in
    the step that adds to the buffer, XLA fused a copy of the add into the gather (at one seed) and
    the loop copied each sampled field every step. Without overlap the prefetched sample is
    completed with the step's own transition; with it, it is the buffer before the add."""
    assert _buffer_copies(tmp_path, overlap=overlap, seeds=seeds) == 0


def test_overlap_results_do_not_depend_on_the_piece_length(tmp_path):
    """The carried minibatch is re-gathered at each piece's start: 7-step pieces give the bits of
    whole chunks."""
    base = fakes.small_config(tmp_path, overlap=True, buffer_size=200)  # the program of the test above
    whole = trainer.run(base.replace(name="whole"), build=fakes.shared_program, log=lambda _: None)
    pieces = trainer.run(base.replace(name="pieces", progress_every=7), build=fakes.shared_program, log=lambda _: None)
    assert _leaves_equal(jax.device_get(whole.state), jax.device_get(pieces.state))
