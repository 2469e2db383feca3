"""From a `TrainConfig` to the parts of a training program: `build(config) -> Parts`.

This is the one place where a config is checked and resolved, in Python, before anything is traced:

- `auto` becomes what it means for this platform and seed count (`backend`, `boxd_fuse`);
- BOXD's (n, k) come from `--preset` where not given; every other `None` becomes the learner's own
  default (`boxd_mjx.agents.registry.DEFAULTS`; a batch size left out, the algorithm's trainer default in
  `registry.TRAINER_DEFAULTS`, else 256), so config.json records the values the run used;
- each value is checked once, against its one source: the trainer's own fields here, the learner's
  settings by the learner registry, the task, solver and backend names by the env registry.

A bad value raises `ConfigError` naming the flag, the value and what is valid. `build` then makes
the training env (all seeds as one batch, time limit, fresh auto-reset), the evaluation env, the
learner, the annealing schedule (dual learners only) and the seeds' device layout.
"""
from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any, Optional

import jax

import envs
from boxd_mjx.agents import registry, schedule as schedule_lib
from boxd_mjx.training import sharding
from boxd_mjx.training.config import (DEFAULT_BATCH_SIZE, DEFAULT_BOXD_NK, PAPER_BOXD_NK, ConfigError, TrainConfig,
                             check_choices)
from boxd_mjx.agents.types import Learner

MAX_INT32 = 2**31 - 1  # buffer slots and step counts are int32

# TrainConfig field -> the learner registry's name for it.
LEARNER_SETTINGS = {
    "hidden_sizes": "hidden_sizes", "lr": "lr", "gamma": "gamma", "tau": "tau",
    "exploration_noise": "exploration_noise", "target_noise": "target_noise",
    "target_noise_clip": "target_noise_clip", "policy_delay": "policy_delay",
    "init_temperature": "init_temperature", "redq_critics": "num_critics", "redq_subset": "target_subset",
    "boxd_n": "n", "boxd_k": "k", "dropout": "dropout", "explore_actor_reduction": "explore_actor_reduction",
    "explore_target_reduction": "explore_target_reduction",
    "oac_beta_ub": "beta_ub", "oac_delta": "delta", "rnd_coef": "rnd_coef", "bro_resets": "resets",
}

# TrainConfig fields of the trainer whose default an algorithm may fix (registry.TRAINER_DEFAULTS).
TRAINER_SETTINGS = {"batch_size": DEFAULT_BATCH_SIZE}


@dataclasses.dataclass(frozen=True)
class Parts:
    """Everything a training program is made of, built once from a resolved config."""

    config: TrainConfig  # resolved: no "auto", no learner default left as None
    env: Any  # batched over seeds, time limit, fresh auto-reset
    eval_env: Any  # one plain env, for evaluation
    learner: Learner
    schedule: Any  # the annealing schedule of a dual learner, else None
    layout: sharding.SeedLayout
    obs_size: int
    action_size: int


def build(config: TrainConfig, *, env: Any = None, eval_env: Any = None, learner: Optional[Learner] = None,
          schedule: Any = None, platform: Optional[str] = None) -> Parts:
    """The parts of `config`'s program. `env`, `eval_env`, `learner` and `schedule` default to what
    the config names (tests and benchmarks inject their own; `env` must be batched and wrapped)."""
    config, made_learner = _resolve(config, platform)
    learner = made_learner if learner is None else learner
    if env is None or eval_env is None:
        raw = envs.make(config.task, solver=config.solver, backend=config.backend)
        env = envs.wrappers.wrap(raw, episode_length=config.time_limit, batched=True) if env is None else env
        eval_env = raw if eval_env is None else eval_env
    if not learner.dual:
        schedule = None
    elif schedule is None:
        schedule = schedule_lib.parse_schedule(config.schedule)
    return Parts(config=config, env=env, eval_env=eval_env, learner=learner, schedule=schedule,
                 layout=sharding.make_layout(config.seed_list, config.devices),
                 obs_size=int(env.observation_size), action_size=int(env.action_size))


def resolve(config: TrainConfig, platform: Optional[str] = None) -> TrainConfig:
    """`config` checked, with every "auto" and learner default filled in (what config.json records).
    Resolving a resolved config changes nothing."""
    return _resolve(config, platform)[0]


def _resolve(config: TrainConfig, platform: Optional[str]) -> tuple[TrainConfig, Learner]:
    config = config.replace(**{field: trainer_default(config.algo, field) for field in TRAINER_SETTINGS
                               if getattr(config, field) is None})
    check(config)
    config = config.replace(episode_length=config.time_limit)  # the task's own limit, unless given
    platform = platform or jax.default_backend()
    n, k = boxd_nk(config)
    config = config.replace(boxd_n=n, boxd_k=k) if config.algo.startswith("boxd-") else config
    given = {field: getattr(config, field) for field in LEARNER_SETTINGS if getattr(config, field) is not None}
    defaults = registry.default_settings(config.algo)
    for field, setting in LEARNER_SETTINGS.items():
        if field not in given and setting in defaults and applies(field, config.algo):
            given[field] = defaults[setting]
    config = config.replace(**given)
    backend = envs.auto_backend(len(config.seed_list), platform) if config.backend == "auto" else config.backend
    fuse = config.boxd_fuse
    if fuse == "auto":
        fuse = "on" if platform != "cpu" and fusable(config) else "off"
    config = config.replace(backend=backend, boxd_fuse=fuse)
    return config, make_learner(config)


def trainer_default(algo: str, field: str) -> Any:
    """The default of trainer setting `field` for `algo`: the algorithm's own (BRO's batch of 128),
    else the trainer's."""
    return registry.TRAINER_DEFAULTS.get(algo, {}).get(field, TRAINER_SETTINGS[field])


def applies(field: str, algo: str) -> bool:
    """Whether `field` is a setting of `algo` (REDQ's ensemble size means nothing to TD3's pair)."""
    return not field.startswith("redq_") or algo.endswith("redq")


def learner_settings(config: TrainConfig) -> dict[str, Any]:
    """The settings `config` gives the learner registry, by its names (None: the learner's default)."""
    accepted = registry.default_settings(config.algo)
    settings = {setting: getattr(config, field) for field, setting in LEARNER_SETTINGS.items()
                if setting in accepted and applies(field, config.algo) and getattr(config, field) is not None}
    if "fuse" in accepted:
        settings["fuse"] = config.boxd_fuse == "on"
    return settings


def make_learner(config: TrainConfig) -> Learner:
    """The learner of `config`; its registry checks every setting (the ranges' one source)."""
    try:
        return registry.make_learner(config.algo, **learner_settings(config))
    except ValueError as error:
        setting = getattr(error, "setting", None)
        field = next((f for f, s in LEARNER_SETTINGS.items() if s == setting), None)
        flag = f"--{field.replace('_', '-')} {getattr(config, field)!r}" if field else f"--algo {config.algo!r}"
        raise ConfigError(f"{flag}: {error}") from None


def preset_nk(config: TrainConfig) -> tuple[int, int]:
    """BOXD's (n, k) under config.preset for this task and base algorithm."""
    if config.preset == "paper":
        return PAPER_BOXD_NK.get((config.task, config.algo.removeprefix("boxd-")), DEFAULT_BOXD_NK)
    return DEFAULT_BOXD_NK


def boxd_nk(config: TrainConfig) -> tuple[int, int]:
    """BOXD's (n, k): --boxd-n / --boxd-k where given, else the preset's."""
    n, k = preset_nk(config)
    return (n if config.boxd_n is None else config.boxd_n, k if config.boxd_k is None else config.boxd_k)


def base_critics(config: TrainConfig) -> int:
    """The base learner's critic count: REDQ's ensemble, or the registry's default (TD3, SAC: 2)."""
    if config.algo.endswith("redq") and config.redq_critics is not None:
        return config.redq_critics
    return registry.default_settings(config.algo)["num_critics"]


def fusable(config: TrainConfig) -> bool:
    """Whether BOXD's two learners have the same shapes, so `boxd_fuse` can stack them: the explore
    learner's n critics equal the base's critic count."""
    return config.algo.startswith("boxd-") and boxd_nk(config)[0] == base_critics(config)


# ---------------------------------------------------------------------------------------------
# The trainer's own fields (the learner's and env's are checked by their registries)
# ---------------------------------------------------------------------------------------------


def check(config: TrainConfig) -> TrainConfig:
    """Checks the fields the trainer owns and the names the registries know; raises ConfigError."""

    def fail(field: str, problem: str) -> None:
        raise ConfigError(f"--{field.replace('_', '-')} {getattr(config, field)!r}: {problem}")

    def integer(field: str, minimum: int, maximum: int = MAX_INT32, optional: bool = False) -> None:
        value = getattr(config, field)
        if value is None and optional:
            return
        if isinstance(value, bool) or not isinstance(value, int):
            fail(field, "must be an integer")
        if value < minimum:
            fail(field, f"must be at least {minimum}")
        if value > maximum:
            fail(field, f"must be at most {maximum:,}")

    check_choices(config)  # task, algo, solver, backend, ...: the registries' names
    if config.task not in envs.available_tasks():
        fail("task", "is not ported to MJX yet; available now: " + ", ".join(envs.available_tasks()))
    config.seed_list  # noqa: B018 - parses (and caches) the seeds, raising ConfigError
    integer("steps", 1)
    integer("warmup", 0)
    if config.warmup >= config.steps:
        fail("warmup", f"must be below --steps ({config.steps}), or no update would ever run")
    integer("buffer_size", 1)
    integer("batch_size", 1)
    if config.batch_size > config.buffer_size:
        fail("batch_size", f"must be at most --buffer-size ({config.buffer_size:,}): a batch is drawn from the buffer")
    if config.hidden_sizes is not None and not isinstance(config.hidden_sizes, tuple):
        fail("hidden_sizes", "must be a tuple of positive integers, e.g. 256 256")
    try:
        if not isinstance(config.schedule, str):
            raise ValueError("must be a string")
        schedule_lib.parse_schedule(config.schedule)
    except ValueError as error:
        raise ConfigError(f"--schedule {config.schedule!r}: not a schedule ({error}); valid: "
                          f"{', '.join(schedule_lib.SCHEDULES)} (x in [0, 1]; fixed:0 always explores)") from None
    integer("schedule_steps", 1, optional=True)
    for field in ("eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints", "progress_every"):
        integer(field, 1)
    integer("episode_length", 1, optional=True)
    integer("eval_horizon", 1, optional=True)
    if not isinstance(config.out, str) or not config.out:
        fail("out", "must be a directory path")
    if config.name is not None and (not config.name or "/" in config.name or config.name in (".", "..")):
        fail("name", "must be a plain directory name (no '/')")
    if config.resume is not None and (not isinstance(config.resume, str) or not config.resume):
        fail("resume", "must be a run directory")
    if config.checkpoint_minutes is not None and (isinstance(config.checkpoint_minutes, bool) or not isinstance(
            config.checkpoint_minutes, (int, float)) or not config.checkpoint_minutes > 0):
        fail("checkpoint_minutes", "must be a positive number of minutes")
    for field in ("overlap", "progress", "resume_strict", "compile_cache", "tensorboard"):
        if not isinstance(getattr(config, field), bool):
            fail(field, "must be True or False")
    if config.tensorboard and importlib.util.find_spec("tensorboardX") is None:  # imported at the first log
        fail("tensorboard", "needs tensorboardX (pip install tensorboardX); pass --no-tensorboard to train without it")
    if config.devices is not None:  # asks the backend for its device count (compiles nothing)
        try:
            sharding.check_device_count(config.devices)
        except sharding.DeviceCountError as error:
            raise ConfigError(str(error)) from None
    return config
