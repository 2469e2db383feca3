"""train.py: parsing, --help, and every bad value rejected (with the field named) before compiling."""
import json
import os
import subprocess
import sys

import pytest

import train
from boxd_mjx import build, trainer
from boxd_mjx import config as C

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_defaults_are_the_documented_run():
    """The paper's protocol (SPEC §2); the learner's settings come from the learner registry."""
    cfg = train.parse_args([])
    assert (cfg.task, cfg.algo, cfg.seeds) == ("cheetah-run", "boxd-td3", "0-9")
    assert cfg.seed_list == tuple(range(10))
    assert (cfg.warmup, cfg.buffer_size, cfg.batch_size, cfg.eval_every, cfg.eval_episodes) == (
        10_000, 1_000_000, None, 10_000, 20)
    assert build.resolve(cfg).batch_size == 256  # the algorithm's default
    assert (cfg.lr, cfg.hidden_sizes, cfg.boxd_n, cfg.dropout) == (None, None, None, None)  # left to the learner
    assert (cfg.preset, cfg.schedule, cfg.matmul_precision) == ("default", "step", "highest")
    assert (cfg.backend, cfg.boxd_fuse, cfg.overlap) == ("auto", "auto", False)
    resolved = build.resolve(cfg)
    assert (resolved.hidden_sizes, resolved.lr, resolved.gamma, resolved.tau) == ((256, 256), 3e-4, 0.99, 0.005)
    assert (resolved.boxd_n, resolved.boxd_k, resolved.dropout, resolved.policy_delay) == (2, 2, 0.001, 2)
    assert (resolved.exploration_noise, resolved.target_noise, resolved.target_noise_clip) == (0.1, 0.2, 0.5)
    assert resolved.schedule_horizon == cfg.steps


def test_flags_parse_into_the_config():
    cfg = train.parse_args([
        "--task", "cartpole-balance", "--algo", "sac", "--seeds", "0,3,7", "--steps", "5000", "--warmup", "500",
        "--hidden-sizes", "32", "32", "--batch-size", "32", "--eval-horizon", "50", "--no-progress",
        "--schedule", "fixed:0.1", "--boxd-n", "3",
    ])
    assert cfg.seed_list == (0, 3, 7) and cfg.hidden_sizes == (32, 32) and cfg.eval_horizon == 50
    assert not cfg.progress and cfg.schedule == "fixed:0.1" and cfg.boxd_n == 3
    assert build.resolve(cfg).init_temperature == 1.0  # SAC's own default


def test_help_lists_tasks_and_algorithms():
    quiet_env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # as a user's shell has it
    out = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True, text=True,
                         env={**quiet_env, "COLUMNS": "200"}, timeout=300)
    assert out.returncode == 0, out.stderr
    for noise in ("Failed to import warp", "GLFWError", "DISPLAY"):  # third-party import noise is silenced
        assert noise not in out.stdout + out.stderr, noise
    text = " ".join(out.stdout.split())
    import envs
    from boxd_mjx import learners

    for name in envs.ALL_TASKS + learners.ALL_LEARNERS:
        assert name in text, name
    for flag in ("--oac-beta-ub", "--oac-delta", "--rnd-coef", "--bro-resets"):
        assert flag in text, flag
    for flag in ("--seeds", "--steps", "--resume", "--boxd-n", "--boxd-k", "--dropout", "--schedule", "--out"):
        assert flag in text
    assert "take the algorithm's own default: --hidden-sizes (256, 256); --lr 0.0003;" in text and "--gating" not in text


@pytest.mark.parametrize("flags, field, words", [
    (["--task", "cartpole-swingup"], "--task", "not one of"),
    (["--algo", "ppo"], "--algo", "boxd-td3"),
    (["--seeds", "3-1"], "--seeds", "backwards"),
    (["--seeds", "a,b"], "--seeds", "cannot read"),
    (["--seeds", "1,1"], "--seeds", "more than once"),
    (["--steps", "0"], "--steps", "at least 1"),
    (["--warmup", "-1"], "--warmup", "at least 0"),
    (["--warmup", "200000"], "--warmup", "below --steps"),
    (["--buffer-size", "0"], "--buffer-size", "at least 1"),
    (["--buffer-size", "3000000000"], "--buffer-size", "at most"),
    (["--batch-size", "0"], "--batch-size", "at least 1"),
    # the learner's settings, checked by the learner registry (their one source of ranges)
    (["--hidden-sizes", "0"], "--hidden-sizes", "positive integers"),
    (["--lr", "-1"], "--lr", "expected a finite number >= 0"),
    (["--gamma", "1.5"], "--gamma", "a number in (0, 1]"),
    (["--tau", "nan"], "--tau", "a number in (0, 1]"),
    (["--exploration-noise", "-0.1"], "--exploration-noise", "a finite number >= 0"),
    (["--policy-delay", "0"], "--policy-delay", "an integer >= 1"),
    (["--algo", "sac", "--init-temperature", "0"], "--init-temperature", "a finite number > 0"),
    (["--algo", "redq", "--redq-subset", "11"], "--redq-subset", "an integer in [1, 10]"),
    (["--boxd-n", "0"], "--boxd-n", "an integer >= 1"),
    (["--boxd-k", "0"], "--boxd-k", "an integer >= 1"),
    (["--dropout", "1.0"], "--dropout", "a number in [0, 1)"),
    (["--schedule", "cosine"], "--schedule", "step, linear"),
    (["--schedule", "fixed:1.5"], "--schedule", "[0, 1]"),
    (["--explore-actor-reduction", "median"], "--explore-actor-reduction", "one of base, mean, max"),
    (["--eval-every", "0"], "--eval-every", "at least 1"),
    (["--eval-episodes", "0"], "--eval-episodes", "at least 1"),
    (["--episode-length", "0"], "--episode-length", "at least 1"),
    (["--eval-horizon", "0"], "--eval-horizon", "at least 1"),
    (["--checkpoint-every", "0"], "--checkpoint-every", "at least 1"),
    (["--keep-checkpoints", "0"], "--keep-checkpoints", "at least 1"),
    (["--progress-every", "0"], "--progress-every", "at least 1"),
    (["--name", "a/b"], "--name", "plain directory name"),
    (["--gating", "cond"], "--gating", "always gated by a select"),  # removed: says what replaced it
    (["--explore-target-reduction", "min"], "--explore-target-reduction", "one of max, mean"),
    (["--algo", "boxd-redq", "--boxd-fuse", "on"], "--algo", "fuse=True needs both BOXD learners to have the same shapes"),
    (["--algo", "oac", "--oac-beta-ub", "-1"], "--oac-beta-ub", "a finite number >= 0 (the paper: 4.66"),
    (["--algo", "oac", "--oac-delta", "0"], "--oac-delta", "a finite number > 0"),
    (["--algo", "derl-sac", "--rnd-coef", "-0.5"], "--rnd-coef", "a finite number >= 0 (the paper tried 0.1, 1, 5)"),
    (["--algo", "bro", "--batch-size", "2000000"], "--batch-size", "at most --buffer-size"),
    (["--solver", "exact"], "--solver", "fast"),
    (["--backend", "warp"], "--backend", "mjx, mujoco"),  # the env registry's names
    (["--devices", "0"], "--devices", "use a number from 1 to 1"),  # this CPU has one device
    (["--devices", "4"], "--devices", "has 1 cpu device; use a number from 1 to 1"),
])
def test_bad_value_is_rejected_before_compiling(flags, field, words, monkeypatch, capsys, tmp_path):
    def no_build(*args, **kwargs):
        raise AssertionError("the program was built despite a bad value")

    monkeypatch.setattr(trainer, "make_train", no_build)
    code = train.main(flags + ["--out", str(tmp_path), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2
    assert f"error: {field} " in err and words in err, err
    assert not os.listdir(tmp_path), "a run directory was created for a bad config"


@pytest.mark.parametrize("flag, bad, choices", [
    ("--matmul-precision", "tf32", "('default', 'high', 'highest')"),
    ("--nonfinite", "ignore", "('freeze', 'stop')"),
    ("--preset", "tuned", "('default', 'paper')"),
    ("--boxd-fuse", "yes", "('auto', 'on', 'off')"),
])
def test_a_setting_with_fixed_choices_lists_them_and_refuses_others(flag, bad, choices, monkeypatch, capsys, tmp_path):
    monkeypatch.setenv("COLUMNS", "200")  # the parser's box would wrap the message
    with pytest.raises(SystemExit) as exited:
        train.main([flag, bad, "--out", str(tmp_path)])
    err = capsys.readouterr().err
    assert exited.value.code == 2 and f"invalid choice '{bad}' for argument '{flag}'" in err and choices in err, err
    assert not os.listdir(tmp_path)
    field = flag.removeprefix("--").replace("-", "_")
    with pytest.raises(C.ConfigError, match=f"{flag} '{bad}': not one of"):  # the same check without the CLI
        build.resolve(C.TrainConfig(**{field: bad}))


@pytest.mark.parametrize("algo, batch", [("bro", 128), ("bro-boxd", 128), ("top", 256), ("oac", 256),
                                         ("derl-td3", 256), ("derl-sac", 256)])
def test_comparison_algorithms_resolve_with_their_trainer_defaults(algo, batch):
    from boxd_mjx import learners

    assert algo in learners.ALL_LEARNERS
    cfg = build.resolve(train.parse_args(["--algo", algo]))
    assert cfg.batch_size == batch  # what config.json records
    assert build.resolve(train.parse_args(["--algo", algo, "--batch-size", "64"])).batch_size == 64
    assert build.make_learner(cfg).dual == (algo.startswith("derl-") or algo == "bro-boxd")
    if algo == "oac":
        assert cfg.oac_beta_ub == 4.66 and build.resolve(train.parse_args(["--algo", "oac", "--oac-beta-ub", "3"])
                                                         ).oac_beta_ub == 3.0
    if algo.startswith("derl-"):
        learner = build.make_learner(build.resolve(train.parse_args(["--algo", algo, "--rnd-coef", "5"])))
        assert float(learner.config.rnd.hparams.coef) == 5.0
    if algo.startswith("bro"):
        assert cfg.bro_resets is True
        off = build.make_learner(build.resolve(train.parse_args(["--algo", algo, "--bro-resets", "False"])))
        assert off.observe is None
    assert cfg.oac_beta_ub is None or algo == "oac"  # a setting of another algorithm stays unset


def test_resume_of_a_missing_run_is_a_clear_error(capsys, tmp_path):
    assert train.main(["--resume", str(tmp_path / "nope")]) == 2
    assert "no such run directory" in capsys.readouterr().err


def test_resume_takes_the_runs_config_and_reports_changed_flags(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "old"
    os.makedirs(run_dir)
    saved = C.TrainConfig(task="cartpole-balance", algo="td3", seeds="0-2", steps=3000, warmup=100, out=str(tmp_path), name="old")
    with open(run_dir / "config.json", "w") as f:
        json.dump(saved.to_dict(), f)
    cfg = train.parse_args(["--resume", str(run_dir)])
    assert cfg.replace(resume=None) == saved and cfg.resume == str(run_dir)

    monkeypatch.setattr(trainer, "make_train", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    assert train.main(["--resume", str(run_dir), "--steps", "6000"]) == 2
    err = capsys.readouterr().err
    assert "steps: 3000 (checkpoint) vs 6000 (now)" in err


def test_resume_does_not_inherit_the_device_count(tmp_path):
    run_dir = tmp_path / "on_four"
    os.makedirs(run_dir)
    saved = C.TrainConfig(task="cartpole-balance", devices=4, out=str(tmp_path), name="on_four")
    with open(run_dir / "config.json", "w") as f:
        json.dump(saved.to_dict(), f)
    assert train.parse_args(["--resume", str(run_dir)]).devices is None  # all devices of this machine
    assert train.parse_args(["--resume", str(run_dir), "--devices", "1"]).devices == 1


def test_parse_seeds():
    assert C.parse_seeds("0-9") == tuple(range(10))
    assert C.parse_seeds("0,3,7") == (0, 3, 7)
    assert C.parse_seeds(" 0-2, 5 ") == (0, 1, 2, 5)
    assert C.parse_seeds("42") == (42,)
    for bad in ("", "-1", "1-", "0-9,5", "x"):
        with pytest.raises(C.ConfigError, match="--seeds"):
            C.parse_seeds(bad)


def test_config_round_trips_through_json():
    cfg = C.TrainConfig(hidden_sizes=(64, 64, 64), eval_horizon=10)
    assert C.TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    with pytest.raises(C.ConfigError, match="unknown fields"):
        C.TrainConfig.from_dict({"nonsense": 1})
    assert "out" not in cfg.identity() and "resume" not in cfg.identity() and "steps" in cfg.identity()


def test_library_imports_without_tyro_and_the_config_imports_nothing_of_ours():
    code = ("import sys; sys.modules['tyro'] = None; import boxd_mjx.config; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('boxd_mjx', 'envs', 'jax'))); "
            "import boxd_mjx.trainer; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
    assert out.stdout.splitlines()[0] == "['boxd_mjx', 'boxd_mjx.config']"


def test_paper_preset_sets_table_2_and_given_flags_win():
    """The paper's Table 2 (Appendix C): (n, k) per task and base; n = k = 2 elsewhere."""
    paper = lambda *args: build.resolve(train.parse_args(["--preset", "paper", *args]), platform="gpu")
    table = {
        ("hopper-hop", "boxd-td3"): (10, 2), ("hopper-hop", "boxd-sac"): (10, 2), ("hopper-hop", "boxd-redq"): (2, 2),
        ("quadruped-run", "boxd-td3"): (2, 10), ("quadruped-run", "boxd-sac"): (2, 3),
        ("humanoid-run", "boxd-td3"): (2, 2), ("humanoid-run", "boxd-sac"): (2, 3),
        ("humanoid-stand", "boxd-td3"): (2, 4), ("humanoid-walk", "boxd-sac"): (2, 4),
        ("quadruped-walk", "boxd-sac"): (2, 3), ("cheetah-run", "boxd-td3"): (2, 2), ("walker-run", "boxd-sac"): (2, 2),
    }
    for (task, algo), nk in table.items():
        cfg = paper("--task", task, "--algo", algo)
        assert (cfg.boxd_n, cfg.boxd_k) == nk, (task, algo)
    # n = 10 cannot stack with TD3's 2 critics: auto falls back to unfused on a GPU
    assert paper("--task", "hopper-hop", "--algo", "boxd-td3").boxd_fuse == "off"
    assert paper("--task", "cheetah-run", "--algo", "boxd-td3").boxd_fuse == "on"
    given = paper("--task", "hopper-hop", "--algo", "boxd-td3", "--boxd-n", "3")
    assert (given.boxd_n, given.boxd_k) == (3, 2)
    assert build.resolve(train.parse_args(["--task", "hopper-hop"])).boxd_n == 2  # the default preset


def test_seed_parsing_is_linear_and_bounded():
    import time

    start = time.perf_counter()
    assert C.parse_seeds("0-99999") == tuple(range(100_000))
    assert time.perf_counter() - start < 2.0  # was quadratic: 0-100000 hung
    with pytest.raises(C.ConfigError, match="100,001 seeds; at most 100,000"):
        C.parse_seeds("0-100000")
    with pytest.raises(C.ConfigError, match="at most 2147483647"):
        C.parse_seeds("0-2147483648")  # refused before billions of integers are built
    with pytest.raises(C.ConfigError, match=r"seeds \[2, 3\] appear more than once"):
        C.parse_seeds("0-3,2-3")


def test_bad_out_and_batch_are_clear_errors(tmp_path, capsys):
    a_file = tmp_path / "file"
    a_file.write_text("x")
    small = ["--task", "cartpole-balance", "--algo", "td3", "--steps", "200", "--warmup", "100",
             "--buffer-size", "1000", "--no-progress"]
    assert train.main([*small, "--out", str(a_file)]) == 2
    assert "--out" in capsys.readouterr().err
    assert train.main([*small, "--batch-size", "2000"]) == 2
    assert "--batch-size 2000: must be at most --buffer-size (1,000)" in capsys.readouterr().err


def test_every_seed_frozen_is_exit_3():
    summary = {"seeds": [0, 1], "failed_seeds": {"0": {"step": 5}, "1": {"step": 9}}}
    assert train.every_seed_frozen(summary)
    assert not train.every_seed_frozen({**summary, "failed_seeds": {"0": {"step": 5}}})
    assert not train.every_seed_frozen({**summary, "failed_seeds": {}})
