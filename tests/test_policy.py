"""Policy export and load: the run's policy/ holds each seed's task (and explore) actor, and
`policy.load(...).act` gives the very action the learner's deterministic act gives; and the
schedule's horizon T (--schedule-steps) sets the explore share, not --steps."""
import csv
import json
import os
import re

import jax
import numpy as np
import pytest

import trainer_fakes as fakes
from boxd_mjx.tools import rescore
from boxd_mjx.training import policy, trainer


# BOXD with dropout 0 (the actors do not depend on the critics' dropout): the programs of
# tests/test_trainer.py's fused-vs-unfused test, so a session compiles them once.
@pytest.mark.xdist_group("boxd_dropout0")  # one worker compiles the BOXD programs
@pytest.mark.parametrize("overrides", [
    {"algo": "td3"},
    {"algo": "boxd-td3", "boxd_fuse": "off", "dropout": 0.0},
    {"algo": "boxd-td3", "boxd_fuse": "on", "dropout": 0.0},
    {"algo": "sac"},
])
def test_exported_policy_acts_like_the_learner(tmp_path, overrides):
    config = fakes.small_config(tmp_path, **overrides)
    result = fakes.run(config)
    loaded = policy.load(result.run_dir)  # a run directory; its policy/ works as well
    assert policy.load(os.path.join(result.run_dir, "policy")).seeds == loaded.seeds
    assert (loaded.task, loaded.algo, loaded.seeds, loaded.step) == (config.task, config.algo, (0, 1, 2), config.steps)
    assert loaded.has_explore == config.algo.startswith("boxd-")
    host = result.host_state()
    learner = result.program.learner
    obs = np.random.default_rng(0).uniform(-1, 1, size=(5, loaded.obs_size)).astype(np.float32)
    for i, seed in enumerate(loaded.seeds):
        state = jax.tree_util.tree_map(lambda x: x[i], host.seeds.learner)
        for explore in ([False, True] if loaded.has_explore else [False]):
            expected = np.asarray(learner.act(state, obs, jax.random.PRNGKey(0), True, explore=explore))
            got = loaded.act(obs, seed, explore=explore)
            if config.boxd_fuse == "on":  # the fused act runs both actors as one vmapped matmul: rounding differs
                np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
            else:
                np.testing.assert_array_equal(got, expected)
            assert np.all(np.abs(got) <= 1.0)
        np.testing.assert_array_equal(loaded.act(obs[0], seed), loaded.act(obs[:1], seed)[0])
    seeds_differ = not np.array_equal(loaded.act(obs, 0), loaded.act(obs, 1))
    assert seeds_differ
    size = sum(os.path.getsize(os.path.join(result.run_dir, "policy", f)) for f in os.listdir(os.path.join(result.run_dir, "policy")))
    assert size < 100_000  # actors only: no critics, optimiser moments or replay buffer


def test_policy_errors_are_clear(tmp_path, capsys):
    config = fakes.small_config(tmp_path, steps=80)
    result = fakes.run(config)
    loaded = policy.load(result.run_dir)
    with pytest.raises(KeyError, match="seed 7 is not in this policy"):
        loaded.act(np.zeros(loaded.obs_size), 7)
    with pytest.raises(KeyError, match="no 'explore' actor"):
        loaded.act(np.zeros(loaded.obs_size), 0, explore=True)
    # boxd_mjx.tools.rescore refuses --explore for it before playing anything.
    assert rescore.main([result.run_dir, "--explore"]) == 2
    assert "this td3 policy has no explore actor" in capsys.readouterr().err
    with pytest.raises(ValueError, match="obs of shape"):
        loaded.act(np.zeros(loaded.obs_size + 1), 0)
    with pytest.raises(policy.PolicyError, match="holds no policy"):
        policy.load(str(tmp_path))


def test_policy_follows_each_evaluation(tmp_path):
    result = fakes.run(fakes.small_config(tmp_path, steps=120))
    assert policy.latest_step(result.run_dir) == 120
    stopped = trainer.run(fakes.small_config(tmp_path, name="stopped", steps=120), build=fakes.shared_program,
                          log=lambda _: None, stop_at_step=80)
    assert policy.latest_step(stopped.run_dir) == 80  # the policy of the last evaluation, as a kill there leaves it


def _explore_shares(run_dir):
    by_step = {}
    with open(os.path.join(run_dir, "train.csv")) as f:
        for row in csv.DictReader(f):
            by_step.setdefault(int(row["step"]), []).append(float(row["charts/explore_share"]))
    # the warm-up chunk acts uniformly at random: its share is NaN
    return {step: float(np.mean(v)) for step, v in sorted(by_step.items()) if not np.isnan(np.mean(v))}


@pytest.mark.xdist_group("boxd_dropout0")  # the BOXD dropout-0 programs: one worker compiles them
def test_explore_share_follows_the_schedule_horizon_not_the_run_length(tmp_path):
    """Eq. 9 with T: P(explore at t) = 1 - floor(10 t / T) / 10. Steps 40-79 and 80-119 of a
    120-step run are deciles 1 and 2 of T = 400 (P = 0.9, 0.8), decile 0 of T = 1200 (P = 1), and
    deciles 3-6 and 6-9 of T = steps = 120."""
    shares = {}
    for name, schedule_steps in (("t400", 400), ("t1200", 1200), ("t120", None)):
        config = fakes.small_config(tmp_path, algo="boxd-td3", dropout=0.0, steps=120, name=name,
                                    schedule_steps=schedule_steps)
        shares[name] = _explore_shares(fakes.run(config).run_dir)
        assert json.load(open(os.path.join(tmp_path, name, "config.json")))["schedule_steps"] == schedule_steps
    assert shares["t1200"] == {80: 1.0, 120: 1.0}
    assert abs(shares["t400"][80] - 0.9) < 0.1 and abs(shares["t400"][120] - 0.8) < 0.1, shares["t400"]
    for end, expected in ((80, np.mean([1 - np.floor(10 * t / 120) / 10 for t in range(40, 80)])),
                          (120, np.mean([1 - np.floor(10 * t / 120) / 10 for t in range(80, 120)]))):
        assert abs(shares["t120"][end] - expected) < 0.12, (shares["t120"], expected)


# --- integrity: a hash per array, the record's own hash, the run it belongs to -------------------

@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Two finished runs' directories: td3 on seeds 0-2, and one of other seeds (a policy to copy in)."""
    out = tmp_path_factory.mktemp("policies")
    mine = fakes.run(fakes.small_config(out, steps=80, name="mine")).run_dir
    other = fakes.run(fakes.small_config(out, steps=80, name="other", seeds="3-5")).run_dir
    return mine, other


@pytest.fixture
def run_dir(tmp_path, exported):
    import shutil

    shutil.copytree(exported[0], tmp_path / "run")
    return str(tmp_path / "run")


def _flip_bit(path):
    data = bytearray(open(path, "rb").read())
    data[len(data) // 2] ^= 0x10
    open(path, "wb").write(bytes(data))


def _edit_meta(run_dir, **changes):
    path = os.path.join(run_dir, "policy", policy.META_FILE)
    meta = json.load(open(path))
    json.dump(meta | changes, open(path, "w"))


PARAMS = os.path.join("policy", policy.PARAMS_FILE)
META = os.path.join("policy", policy.META_FILE)


@pytest.mark.parametrize("damage, file, said", [
    (lambda d: _flip_bit(os.path.join(d, PARAMS)), PARAMS, "does not match the hash recorded when it was exported"),
    (lambda d: os.truncate(os.path.join(d, PARAMS), 100), PARAMS, "not a policy's parameters, cut off or garbage"),
    (lambda d: open(os.path.join(d, PARAMS), "wb").write(b"\x93garbage" * 50), PARAMS, "cut off or garbage"),
    (lambda d: _edit_meta(d, task="cartpole-balance"), META, "was changed after it was exported"),
    (lambda d: _edit_meta(d, hidden_sizes=[16]), META, "was changed after it was exported"),
    (lambda d: os.truncate(os.path.join(d, META), 40), META, "line 3 column"),
], ids=["bit-flip", "truncated", "garbage", "edited-task", "edited-hidden-size", "truncated-json"])
def test_a_damaged_policy_is_refused_naming_its_file(run_dir, damage, file, said, capsys):
    from boxd_mjx.tools import render

    damage(run_dir)
    with pytest.raises(policy.PolicyError, match=re.escape(os.path.join(run_dir, file))) as refused:
        policy.load(run_dir)
    assert said in str(refused.value)
    for main in (rescore.main, lambda argv: render.main([*argv, "--seed", "0"])):
        assert main([run_dir, "--episodes", "1"] if main is rescore.main else [run_dir]) == 2
        err = capsys.readouterr().err
        assert f"error: {os.path.join(run_dir, file)}" in err and said in err and "Traceback" not in err, err


def test_another_runs_policy_copied_in_is_refused(run_dir, exported, capsys):
    import shutil

    shutil.rmtree(os.path.join(run_dir, "policy"))
    shutil.copytree(os.path.join(exported[1], "policy"), os.path.join(run_dir, "policy"))
    with pytest.raises(policy.PolicyError, match="is not the policy of the run in .*seeds: \\[3, 4, 5\\] .policy. "
                                                 "vs \\[0, 1, 2\\] .run."):
        policy.load(run_dir)
    assert rescore.main([run_dir, "--episodes", "1"]) == 2
    assert "copied from another run" in capsys.readouterr().err
    assert policy.load(os.path.join(exported[1], "policy")).seeds == (3, 4, 5)  # in its own run it loads


def _as_format_1(run_dir):
    """The policy as versions before hashes wrote it."""
    path = os.path.join(run_dir, META)
    meta = json.load(open(path))
    for key in ("hashes", "run", "meta_hash"):
        meta.pop(key)
    json.dump(meta | {"format": 1}, open(path, "w"))


def test_a_policy_without_hashes_loads_unverified_after_its_shapes_are_checked(run_dir):
    verified = policy.load(run_dir)
    _as_format_1(run_dir)
    loaded = policy.load(run_dir)
    assert verified.verified and not loaded.verified
    obs = np.random.default_rng(0).uniform(-1, 1, size=(4, loaded.obs_size))
    np.testing.assert_array_equal(loaded.act(obs, 1), verified.act(obs, 1))
    _flip_bit(os.path.join(run_dir, PARAMS))  # unverifiable, but it still decodes
    assert not policy.load(run_dir).verified
    _edit_meta(run_dir, hidden_sizes=[16])  # a record that does not fit its arrays
    with pytest.raises(policy.PolicyError, match="actor's arrays do not fit a DeterministicActor of hidden sizes \\[16\\]"):
        policy.load(run_dir)


def test_the_committed_policies_of_older_runs_still_rescore(tmp_path, capsys):
    """docs/results/ holds policies exported before hashes were recorded: each loads, with a note."""
    root = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "docs", "results")
    found = sorted(os.path.dirname(d) for d, _, names in os.walk(root) if policy.META_FILE in names)
    assert len(found) >= 5, found
    for run in found:
        loaded = policy.load(run)
        assert not loaded.verified and loaded.seeds == tuple(range(10)), run
    out = str(tmp_path / "rescore.json")
    assert rescore.main([found[0], "--seeds", "0", "--episodes", "1", "--out", out]) == 0
    err = capsys.readouterr().err
    assert "was written by an older version, without array hashes" in err
    assert json.load(open(out))["policy_verified"] is False
