"""train.py: parsing, --help (sections, choices, no heavy import), --config and --print-config, and every
bad value rejected (with the field named) before compiling."""
import dataclasses
import errno
import json
import os
import re
import signal
import subprocess
import sys

import pytest

from boxd_mjx.tools import train
from boxd_mjx.training import build, files, pacing, trainer
from boxd_mjx.training import config as C

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_defaults_are_the_documented_run():
    """The paper's protocol (SPEC §2); the learner's settings come from the learner registry."""
    cfg = train.parse_args([])
    assert (cfg.task, cfg.algo, cfg.seeds) == ("cheetah-run", "boxd-td3", "0-9")
    assert cfg.seed_list == tuple(range(10))
    assert (cfg.warmup, cfg.buffer_size, cfg.batch_size, cfg.eval_every, cfg.eval_episodes) == (
        10_000, 1_000_000, None, 10_000, 20)
    assert build.settle(cfg).batch_size == 256  # the algorithm's default
    assert (cfg.lr, cfg.hidden_sizes, cfg.boxd_n, cfg.dropout) == (None, None, None, None)  # left to the learner
    assert (cfg.preset, cfg.schedule, cfg.matmul_precision) == ("default", "step", "highest")
    assert (cfg.backend, cfg.boxd_fuse, cfg.overlap) == ("auto", "auto", False)
    resolved = build.settle(cfg)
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
    assert build.settle(cfg).init_temperature == 1.0  # SAC's own default


def _help_text() -> str:
    quiet_env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # as a user's shell has it
    out = subprocess.run([sys.executable, "train.py", "--help"], cwd=ROOT, capture_output=True, text=True,
                         env={**quiet_env, "COLUMNS": "120"}, timeout=300)  # one column of sections
    assert out.returncode == 0, out.stderr
    for noise in ("Failed to import warp", "GLFWError", "DISPLAY", "Warning"):  # no third-party import noise
        assert noise not in out.stdout + out.stderr, noise
    return out.stdout


def _sections(text: str) -> dict[str, str]:
    """--help's sections by title ("task and run", ...), each section's text with its box drawn out."""
    sections, title = {}, None
    for line in text.splitlines():
        if line.startswith("╭─ "):
            title = line.removeprefix("╭─ ").rstrip("─╮ ").removesuffix("options").strip() or "options"
            sections[title] = ""
        elif title is not None and line.startswith("│"):
            sections[title] += " " + line.strip("│ ")
    return {name: " ".join(body.split()) for name, body in sections.items()}


def test_help_lists_every_choice_in_its_section_with_one_default_each():
    from boxd_mjx.agents import registry, schedule
    from envs import names

    sections = _sections(_help_text())
    assert list(sections) == ["options", *C.GROUPS]  # -h, --config, --print-config; then the sections in order
    for title, (about, fields) in C.GROUPS.items():
        body = sections[title]
        assert about in body
        for field in fields:  # each flag in its own section, under its own name
            assert re.search(f"--{field.replace('_', '-')}[ ,]", body), (title, field)
    text = " ".join(sections.values())
    packed = "".join(text.split())  # a long list of values wraps anywhere
    # A setting with a fixed set of values shows them, from the registries' own name lists.
    listed = {"task": names.ALL_TASKS, "algo": registry.ALL_LEARNERS, "solver": names.SOLVER_NAMES,
              "backend": ("auto", *names.BACKEND_NAMES), "schedule": schedule.SCHEDULES}
    for field, values in {**{f: tuple(v for v in vs if v is not None) for f, vs in C.CHOICES.items()},
                          **listed}.items():
        assert f"--{field.replace('_', '-')}{{{','.join(values)}}}" in packed, field
    assert " STR " not in text and "{None}" not in text
    for flag in ("--config FILE", "--print-config", "--resume RUN_DIR", "--hidden-sizes INT [INT ...]"):
        assert flag in sections["options"] + sections["outputs"] + sections["algorithm"], flag
    # Each default once, and a None default said in words.
    assert "(default: None)" not in text and text.count("(default:") == len(dataclasses.fields(C.TrainConfig))
    assert "--lr FLOAT Adam learning rate of actors, critics and SAC's temperature. (default: the algorithm's)" in text
    assert "--schedule-steps INT Horizon T of the annealing schedule. (default: --steps)" in text
    assert "--gating" not in text


def test_parsing_and_help_load_nothing_heavy():
    """--help, a good command line, and a bad name are all answered before JAX, MuJoCo or a registry loads."""
    code = (
        "import sys\nfrom boxd_mjx.tools import train\n"
        "heavy = ('jax', 'mujoco', 'flax', 'optax', 'brax', 'envs.registry', 'boxd_mjx.agents.registry')\n"
        "train.parse_args(['--task', 'hopper-hop', '--algo', 'sac', '--hidden-sizes', '64', '64'])\n"
        "for argv in (['--help'], ['--task', 'cartpole-swingup']):\n"
        "    try:\n"
        "        train.main(argv)\n"
        "    except SystemExit as exited:\n"
        "        print('exit', exited.code)\n"
        "print('loaded:', sorted(m for m in heavy if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYTHONPATH": ROOT})
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "exit 0" in lines and "exit 2" in lines and "invalid choice 'cartpole-swingup'" in out.stderr
    assert lines[-1] == "loaded: []", lines[-1]


def test_the_choices_are_the_registries_own_lists():
    """One list of names each: the registries take theirs from the name modules the config reads."""
    import envs
    from boxd_mjx.agents import boxd, names, schedule
    from boxd_mjx.agents import registry as learners
    from envs import base, names as env_names, registry

    assert registry.ALL_TASKS is env_names.ALL_TASKS and envs.ALL_TASKS is env_names.ALL_TASKS
    assert learners.ALL_LEARNERS is names.ALL_LEARNERS and learners.COMPARISONS is names.COMPARISONS
    assert boxd.EXPLORE_ACTOR_REDUCTIONS is names.EXPLORE_ACTOR_REDUCTIONS
    assert boxd.EXPLORE_TARGET_REDUCTIONS is names.EXPLORE_TARGET_REDUCTIONS and schedule.SCHEDULES is names.SCHEDULES
    assert tuple(registry.BACKENDS) == env_names.BACKEND_NAMES and set(base.SOLVER_SETTINGS) == set(env_names.SOLVER_NAMES)
    assert set(learners.DEFAULTS) == set(names.ALL_LEARNERS) and envs.available_tasks() == env_names.ALL_TASKS
    assert C.CHOICES["task"] == env_names.ALL_TASKS and C.CHOICES["algo"] == names.ALL_LEARNERS
    assert C.CHOICES["backend"] == ("auto", *env_names.BACKEND_NAMES)
    assert sorted(f for _, fields in C.GROUPS.values() for f in fields) == sorted(
        f.name for f in dataclasses.fields(C.TrainConfig))  # every field in exactly one section


def test_print_config_shows_the_resolved_settings_and_runs_nothing(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(trainer, "run", lambda *a, **k: (_ for _ in ()).throw(AssertionError("ran")))
    assert train.main(["--algo", "bro", "--task", "cartpole-balance", "--out", str(tmp_path), "--print-config"]) == 0
    shown = json.loads(capsys.readouterr().out)
    resolved = build.settle(train.parse_args(["--algo", "bro", "--task", "cartpole-balance", "--out", str(tmp_path)]))
    assert shown == json.loads(json.dumps(resolved.to_dict()))  # what config.json would record
    assert (shown["batch_size"], shown["bro_resets"], shown["lr"]) == (128, True, 3e-4)  # BRO's own defaults
    assert not os.listdir(tmp_path)


def test_print_config_prints_json_alone():
    """Nothing else reaches stdout: mujoco-mjx's notice about its optional Warp backend is swallowed
    wherever the env registry first loads it."""
    out = subprocess.run([sys.executable, "train.py", "--task", "cartpole-balance", "--algo", "sac", "--print-config"],
                         cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    shown = json.loads(out.stdout)
    assert (shown["backend"], shown["init_temperature"]) == ("mujoco", 1.0)  # auto and the learner's default, resolved
    assert "warp" not in out.stdout + out.stderr


def test_an_old_runs_config_json_still_loads_with_config(tmp_path):
    """tests/fixtures/old_run/config.json was written before the redesign (it has the removed gating field)."""
    path = os.path.join(ROOT, "tests", "fixtures", "old_run", "config.json")
    saved = json.load(open(path))
    assert "gating" in saved
    cfg = train.parse_args(["--config", path])
    for field, value in saved.items():
        if field not in ("gating", "resume", "name"):  # a run's own name is that run's directory: not taken
            assert getattr(cfg, field) == (tuple(value) if field == "hidden_sizes" else value), field
    assert saved["name"] == "old_run" and cfg.name is None
    assert train.parse_args(["--config", path, "--steps", "240"]).replace(steps=120) == cfg  # flags override
    resolved = build.settle(cfg)
    assert (resolved.task, resolved.algo, resolved.backend, resolved.batch_size) == ("point_mass-easy", "td3", "mujoco", 8)
    run_dir = os.path.dirname(path)  # and as the run --resume continues (settling only: nothing is written)
    assert train.settled_config(["--resume", run_dir]) == resolved.replace(resume=run_dir, devices=None, name="old_run")


@pytest.mark.parametrize("flags, field, words", [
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
    (["--eval-every", "0"], "--eval-every", "at least 1"),
    (["--eval-episodes", "0"], "--eval-episodes", "at least 1"),
    (["--episode-length", "0"], "--episode-length", "at least 1"),
    (["--eval-horizon", "0"], "--eval-horizon", "at least 1"),
    (["--checkpoint-every", "0"], "--checkpoint-every", "at least 1"),
    (["--keep-checkpoints", "0"], "--keep-checkpoints", "at least 1"),
    (["--progress-every", "0"], "--progress-every", "at least 1"),
    (["--name", "a/b"], "--name", "plain directory name"),
    (["--gating", "cond"], "--gating", "always gated by a select"),  # removed: says what replaced it
    (["--algo", "boxd-redq", "--boxd-fuse", "on"], "--boxd-fuse", "fuse=True needs both BOXD learners to have the same shapes"),
    (["--algo", "oac", "--oac-beta-ub", "-1"], "--oac-beta-ub", "a finite number >= 0 (the paper: 4.66"),
    (["--algo", "oac", "--oac-delta", "0"], "--oac-delta", "a finite number > 0"),
    (["--algo", "derl-sac", "--rnd-coef", "-0.5"], "--rnd-coef", "a finite number >= 0 (the paper tried 0.1, 1, 5)"),
    (["--algo", "bro", "--batch-size", "2000000"], "--batch-size", "at most --buffer-size"),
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


@pytest.mark.parametrize("flag, bad", [
    ("--task", "cartpole-swingup"), ("--algo", "ppo"), ("--solver", "exact"), ("--backend", "warp"),
    ("--explore-actor-reduction", "median"), ("--explore-target-reduction", "min"),
    ("--matmul-precision", "tf32"), ("--nonfinite", "ignore"), ("--preset", "tuned"), ("--boxd-fuse", "yes"),
])
def test_a_setting_with_fixed_choices_lists_them_and_refuses_others(flag, bad, monkeypatch, capsys, tmp_path):
    field = flag.removeprefix("--").replace("-", "_")
    choices = tuple(v for v in C.CHOICES[field] if v is not None)
    monkeypatch.setattr(trainer, "make_train", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built")))
    with pytest.raises(SystemExit) as exited:
        train.main([flag, bad, "--out", str(tmp_path)])
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())  # the parser's box, unwrapped
    assert exited.value.code == 2 and f"invalid choice '{bad}' for argument '{flag}'" in err, err
    listed = re.search(r"Expected one of \((.*?)\)\.", err).group(1)  # an Optional one takes None too
    assert set(re.findall(r"'([^']*)'", listed)) == {str(v) for v in C.CHOICES[field]}, err
    assert not os.listdir(tmp_path)
    # Without the CLI, the config is refused when it settles: BOXD's reductions by the learner registry
    # (the default algorithm is boxd-td3), every other choice by the config's own check.
    said = (f"{flag} '{bad}': boxd-td3: setting {field}='{bad}' is invalid; expected one of: {', '.join(choices)}"
            if field.startswith("explore_") else f"{flag} '{bad}': not one of: {', '.join(choices)}")
    with pytest.raises(C.ConfigError, match=re.escape(said) + "$"):
        build.settle(C.TrainConfig(**{field: bad}))
    bad_file = tmp_path / "bad.json"  # and from a config file, which the parser lets through to that check
    bad_file.write_text(json.dumps({field: bad}))
    assert train.main(["--config", str(bad_file), "--out", str(tmp_path / "out")]) == 2
    assert f"error: {said}" in capsys.readouterr().err
    assert train.parse_args(["--config", str(bad_file), flag, choices[-1]]) == C.TrainConfig.from_dict({field: choices[-1]})


@pytest.mark.parametrize("algo, batch", [("bro", 128), ("bro-boxd", 128), ("top", 256), ("oac", 256),
                                         ("derl-td3", 256), ("derl-sac", 256)])
def test_comparison_algorithms_resolve_with_their_trainer_defaults(algo, batch):
    from boxd_mjx.agents import registry

    assert algo in registry.ALL_LEARNERS
    cfg = build.settle(train.parse_args(["--algo", algo]))
    assert cfg.batch_size == batch  # what config.json records
    assert build.settle(train.parse_args(["--algo", algo, "--batch-size", "64"])).batch_size == 64
    assert build.make_learner(cfg).dual == (algo.startswith("derl-") or algo == "bro-boxd")
    if algo == "oac":
        assert cfg.oac_beta_ub == 4.66 and build.settle(train.parse_args(["--algo", "oac", "--oac-beta-ub", "3"])
                                                         ).oac_beta_ub == 3.0
    if algo.startswith("derl-"):
        learner = build.make_learner(build.settle(train.parse_args(["--algo", algo, "--rnd-coef", "5"])))
        assert float(learner.config.rnd.hparams.coef) == 5.0
    if algo.startswith("bro"):
        assert cfg.bro_resets is True
        off = build.make_learner(build.settle(train.parse_args(["--algo", algo, "--bro-resets", "False"])))
        assert off.observe is None and off.before_update is None
        assert build.make_learner(cfg).before_update is not None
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
    assert train.parse_args(["--resume", str(run_dir)]) == C.TrainConfig(resume=str(run_dir))  # the command's own
    assert train.given_flags(["--resume", str(run_dir), "--no-progress", "--steps=5"]) == {"resume", "progress", "steps"}
    cfg = train.settled_config(["--resume", str(run_dir)])  # the run's, settled
    assert cfg.replace(resume=None) == build.settle(saved) and cfg.resume == str(run_dir)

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
    assert train.settled_config(["--resume", str(run_dir)]).devices is None  # all devices of this machine
    assert train.settled_config(["--resume", str(run_dir), "--devices", "1"]).devices == 1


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


def test_library_imports_without_tyro_and_the_config_imports_only_the_name_lists():
    code = ("import sys; sys.modules['tyro'] = None; import boxd_mjx.training.config; "
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('boxd_mjx', 'envs', 'jax'))); "
            "import boxd_mjx.training.trainer; print('ok')")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr
    assert out.stdout.splitlines()[0] == ("['boxd_mjx', 'boxd_mjx.agents', 'boxd_mjx.agents.names', 'boxd_mjx.training', "
                                          "'boxd_mjx.training.config', 'envs', 'envs.names']")


def test_paper_preset_sets_table_2_and_given_flags_win():
    """The paper's Table 2 (Appendix C): (n, k) per task and base; n = k = 2 elsewhere."""
    paper = lambda *args: build.settle(train.parse_args(["--preset", "paper", *args]), platform="gpu")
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
    assert build.settle(train.parse_args(["--task", "hopper-hop"])).boxd_n == 2  # the default preset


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


def test_tensorboard_without_tensorboardx_fails_before_compiling(monkeypatch, capsys):
    """The writer is opened at the first log, after the compile; its missing package is named up front."""
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "tensorboardX" else real(name, *a))
    small = ["--task", "cartpole-balance", "--algo", "td3", "--steps", "200", "--warmup", "100", "--no-progress"]
    assert train.main(small) == 2
    assert "--tensorboard True: needs tensorboardX" in capsys.readouterr().err
    assert build.check(build.settle(train.parse_args([*small, "--no-tensorboard"]))).tensorboard is False


def test_every_seed_frozen_is_exit_3():
    summary = {"seeds": [0, 1], "failed_seeds": {"0": {"step": 5}, "1": {"step": 9}}}
    assert train.every_seed_frozen(summary)
    assert not train.every_seed_frozen({**summary, "failed_seeds": {"0": {"step": 5}}})
    assert not train.every_seed_frozen({**summary, "failed_seeds": {}})


@pytest.mark.parametrize("error, code, line", [
    (C.ConfigError("--steps 0: must be at least 1"), 2, "error: --steps 0: must be at least 1\n"),
    (files.WriteError("/x/eval.csv", OSError(errno.ENOSPC, "No space left")), 2,
     "error: could not write /x/eval.csv: the disk is full\n"),
    (MemoryError("buffers need 9 GiB"), 2, "error: buffers need 9 GiB\n"),
    (trainer.NonFiniteError("seed 1 went non-finite"), 3, "error: seed 1 went non-finite\n"),
    (pacing.Interrupted(signal.SIGINT, 40, "/x/run"), 130, "\ninterrupted by SIGINT at step 40"),
    (pacing.Interrupted(signal.SIGTERM, None, "/x/run"), 143, "\nstopped by SIGTERM before training started; more\n"),
])
def test_each_failure_of_a_training_command_is_one_message_and_its_exit_code(error, code, line, capsys):
    """The exit codes of docs/cli.md, as boxd-train, its --grid and boxd-experiment's programs end."""
    assert isinstance(error, train.failures())
    assert train.report_failure(error, after_stop="; more") == code
    err = capsys.readouterr().err
    assert err.startswith(line) and err.count("\n") == 1 + line.startswith("\n"), err


@pytest.mark.parametrize("task, limit", [("cheetah-run", 1000), ("pointmaze-large", 800), ("pointmaze-medium", 600)])
def test_episode_length_defaults_to_the_tasks_own_limit(task, limit):
    cfg = build.settle(train.parse_args(["--task", task, "--algo", "td3"]))
    assert (cfg.episode_length, cfg.horizon) == (limit, limit)  # what config.json records
    given = build.settle(train.parse_args(["--task", task, "--algo", "td3", "--episode-length", "50"]))
    assert (given.episode_length, given.horizon) == (50, 50)
    assert C.TrainConfig(task=task).time_limit == limit  # unresolved configs build the same env


def test_a_runs_config_json_starts_a_new_run_beside_it(tmp_path):
    """--config RUN/config.json keeps the run's out (the new run sits beside it) but not its name, the
    directory that run already holds; a hand-written file's name is kept."""
    run_dir = tmp_path / "runs" / "more"
    os.makedirs(run_dir)
    saved = C.TrainConfig(task="cartpole-balance", algo="td3", out=str(tmp_path / "runs"), name="more")
    (run_dir / "config.json").write_text(json.dumps(saved.to_dict()))
    cfg = train.parse_args(["--config", str(run_dir / "config.json"), "--seeds", "10-19"])
    assert (cfg.out, cfg.name, cfg.seeds, cfg.task) == (str(tmp_path / "runs"), None, "10-19", "cartpole-balance")
    assert train.parse_args(["--config", str(run_dir / "config.json"), "--name", "more2"]).name == "more2"
    hand = tmp_path / "mine.yaml"
    hand.write_text("task: hopper-hop\nname: first\n")
    assert train.parse_args(["--config", str(hand)]).name == "first"


def test_print_config_help_says_what_its_nulls_mean(capsys):
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "every default filled in" not in text
    assert "schedule_steps: --steps" in text and "eval_horizon: --episode-length" in text


def test_top_runs_the_bandit_unless_told_to_fix_beta(tmp_path):
    settled = build.settle(train.parse_args(["--algo", "top", "--task", "cartpole-balance", "--out", str(tmp_path)]))
    assert settled.top_bandit is True and build.make_learner(settled).config.bandit_arms == (-1.0, 0.0)
    fixed = build.settle(train.parse_args(["--algo", "top", "--top-bandit", "False", "--out", str(tmp_path)]))
    assert build.make_learner(fixed).config.bandit_arms == ()  # BRO's fixed beta = 0
    assert build.settle(train.parse_args(["--algo", "td3", "--out", str(tmp_path)])).top_bandit is None
    # A top run recorded before the setting existed ran the bandit, which is the default it resumes with.
    old = settled.to_dict()
    del old["top_bandit"]
    assert build.settle(C.TrainConfig.from_dict(old)).top_bandit is True
