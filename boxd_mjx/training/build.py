"""From a `TrainConfig` to the parts of a training program: `settle(config)`, then `build(config) -> Parts`.

`settle` is the one place where a config is checked and completed, in Python, before anything is
traced. In one pass:

- the names (task, algorithm, solver, backend, ...) are checked against the registries' lists;
- every setting left to the algorithm (`None`) takes the learner registry's default for this
  algorithm, task and preset (`registry.algorithm_defaults`: the learner's settings, its minibatch
  size, BOXD's (n, k)), so config.json records the values the run used;
- the trainer's own fields are checked against their ranges (`check`);
- `auto` becomes what it means for this platform and seed count (`backend`, `boxd_fuse`);
- the learner is made, and with it the learner registry checks every learner setting (the ranges'
  one source; a bad one is reported under its flag, whose name is the setting's).

A bad value raises `ConfigError` naming the flag, the value and what is valid. Settling a settled
config changes nothing. `build` then makes the training env (all seeds as one batch, time limit,
fresh auto-reset), the evaluation env, the learner, the annealing schedule (dual learners only) and
the seeds' device layout.
"""
from __future__ import annotations

import dataclasses
import importlib.util
from typing import Any, Optional

import jax

import envs
from boxd_mjx.agents import registry
from boxd_mjx.agents import schedule as schedule_lib
from boxd_mjx.agents.types import Learner
from boxd_mjx.training import sharding, wandb_log
from boxd_mjx.training.config import ConfigError, TrainConfig, check_choice, check_choices

MAX_INT32 = 2**31 - 1  # buffer slots and step counts are int32
FIELDS = frozenset(field.name for field in dataclasses.fields(TrainConfig))


@dataclasses.dataclass(frozen=True)
class Parts:
    """Everything a training program is made of, built once from a settled config."""

    config: TrainConfig  # settled: no "auto", no algorithm default left as None
    env: Any  # batched over seeds, time limit, fresh auto-reset
    eval_env: Any  # one plain env, for evaluation
    learner: Learner
    schedule: Any  # the annealing schedule of a dual learner, else None
    layout: sharding.SeedLayout
    obs_size: int
    action_size: int
    # The update index goes to the learner (`Batch.update_index`), so that a delayed step is a real
    # branch: on the CPU, where a branch is free; a GPU's would wait for its predicate on the host.
    branch_delays: bool = False


def build(config: TrainConfig, *, env: Any = None, eval_env: Any = None, learner: Optional[Learner] = None,
          schedule: Any = None, platform: Optional[str] = None) -> Parts:
    """The parts of `config`'s program, `config` settled first. `env`, `eval_env`, `learner` and
    `schedule` default to what the config names (tests and benchmarks inject their own; `env` must be
    batched and wrapped)."""
    platform = platform or jax.default_backend()
    config, made_learner = _settle(config, platform)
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
                 obs_size=int(env.observation_size), action_size=int(env.action_size),
                 branch_delays=platform == "cpu")


def settle(config: TrainConfig, platform: Optional[str] = None) -> TrainConfig:
    """`config` checked, with every algorithm default and every "auto" filled in (what config.json
    records); see the module docstring."""
    return _settle(config, platform)[0]


def _settle(config: TrainConfig, platform: Optional[str]) -> tuple[TrainConfig, Learner]:
    check_choice("algo", config.algo)
    defaults = registry.algorithm_defaults(config.algo, config.task, config.preset)
    # The learner's own choices (BOXD's reductions) are the registry's to check; boxd_fuse's auto / on /
    # off is the config's (the registry takes a bool).
    check_choices(config, skip=set(defaults) - {"boxd_fuse"})
    config = config.replace(**{field: value for field, value in defaults.items()
                               if field in FIELDS and getattr(config, field) is None})
    check(config)
    platform = platform or jax.default_backend()
    fuse = config.boxd_fuse
    if fuse == "auto":
        fuse = "on" if platform != "cpu" and fusable(config) else "off"
    config = config.replace(
        episode_length=config.time_limit,  # the task's own limit, unless given
        backend=envs.auto_backend(len(config.seed_list), platform) if config.backend == "auto" else config.backend,
        boxd_fuse=fuse)
    return config, make_learner(config)


def learner_settings(config: TrainConfig) -> dict[str, Any]:
    """The settings `config` gives the learner registry: every learner setting of its algorithm that
    the config holds and has a value for (a settled config: all of them)."""
    accepted = registry.default_settings(config.algo)
    settings = {field: getattr(config, field) for field in accepted
                if field in FIELDS and getattr(config, field) is not None}
    if "boxd_fuse" in accepted:
        settings["boxd_fuse"] = config.boxd_fuse == "on"
    return settings


def make_learner(config: TrainConfig) -> Learner:
    """The learner of `config`; its registry checks every setting (the ranges' one source)."""
    try:
        return registry.make_learner(config.algo, **learner_settings(config))
    except ValueError as error:
        setting = getattr(error, "setting", None)
        flag = (f"--{setting.replace('_', '-')} {getattr(config, setting)!r}" if setting in FIELDS
                else f"--algo {config.algo!r}")
        raise ConfigError(f"{flag}: {error}") from None


def base_critics(config: TrainConfig) -> int:
    """The base learner's critic count: REDQ's ensemble, or the registry's default (TD3, SAC: 2)."""
    if config.algo.endswith("redq"):
        return config.redq_critics
    return registry.default_settings(config.algo)["num_critics"]


def fusable(config: TrainConfig) -> bool:
    """Whether BOXD's two learners have the same shapes, so `boxd_fuse` can stack them: the explore
    learner's n critics equal the base's critic count (of a config whose defaults are filled in)."""
    return config.algo.startswith("boxd-") and config.boxd_n == base_critics(config)


# ---------------------------------------------------------------------------------------------
# The trainer's own fields (the learner's and env's are checked by their registries)
# ---------------------------------------------------------------------------------------------


def check(config: TrainConfig) -> TrainConfig:
    """Checks the fields the trainer owns: the run's counts and ranges, then its outputs and switches;
    raises ConfigError."""
    _check_counts(config)
    _check_outputs(config)
    return config


def _fail(config: TrainConfig, field: str, problem: str) -> None:
    raise ConfigError(f"--{field.replace('_', '-')} {getattr(config, field)!r}: {problem}")


def _integer(config: TrainConfig, field: str, minimum: int, maximum: int = MAX_INT32, optional: bool = False) -> None:
    value = getattr(config, field)
    if value is None and optional:
        return
    if isinstance(value, bool) or not isinstance(value, int):
        _fail(config, field, "must be an integer")
    if value < minimum:
        _fail(config, field, f"must be at least {minimum}")
    if value > maximum:
        _fail(config, field, f"must be at most {maximum:,}")


def _check_counts(config: TrainConfig) -> None:
    """The task, the seeds, and every count and size of the run."""
    if config.task not in envs.available_tasks():
        _fail(config, "task", "is not ported to MJX yet; available now: " + ", ".join(envs.available_tasks()))
    config.seed_list  # noqa: B018 - parses (and caches) the seeds, raising ConfigError
    _integer(config, "steps", 1)
    _integer(config, "warmup", 0)
    if config.warmup >= config.steps:
        _fail(config, "warmup", f"must be below --steps ({config.steps}), or no update would ever run")
    _integer(config, "buffer_size", 1)
    _integer(config, "batch_size", 1)
    if config.batch_size > config.buffer_size:
        _fail(config, "batch_size",
              f"must be at most --buffer-size ({config.buffer_size:,}): a batch is drawn from the buffer")
    if config.hidden_sizes is not None and not isinstance(config.hidden_sizes, tuple):
        _fail(config, "hidden_sizes", "must be a tuple of positive integers, e.g. 256 256")
    try:
        if not isinstance(config.schedule, str):
            raise ValueError("must be a string")
        schedule_lib.parse_schedule(config.schedule)
    except ValueError as error:
        raise ConfigError(f"--schedule {config.schedule!r}: not a schedule ({error}); valid: "
                          f"{', '.join(schedule_lib.SCHEDULES)} (x in [0, 1]; fixed:0 always explores)") from None
    _integer(config, "schedule_steps", 1, optional=True)
    for field in ("eval_every", "eval_episodes", "checkpoint_every", "keep_checkpoints", "progress_every"):
        _integer(config, field, 1)
    _integer(config, "episode_length", 1, optional=True)
    _integer(config, "eval_horizon", 1, optional=True)


def _check_outputs(config: TrainConfig) -> None:
    """Where the run writes, its switches, and the devices asked for."""
    if not isinstance(config.out, str) or not config.out:
        _fail(config, "out", "must be a directory path")
    if config.name is not None and (not config.name or "/" in config.name or config.name in (".", "..")):
        _fail(config, "name", "must be a plain directory name (no '/')")
    if config.resume is not None and (not isinstance(config.resume, str) or not config.resume):
        _fail(config, "resume", "must be a run directory")
    if config.checkpoint_minutes is not None and (isinstance(config.checkpoint_minutes, bool) or not isinstance(
            config.checkpoint_minutes, (int, float)) or not config.checkpoint_minutes > 0):
        _fail(config, "checkpoint_minutes", "must be a positive number of minutes")
    for field in ("overlap", "progress", "resume_strict", "compile_cache", "tensorboard", "wandb"):
        if not isinstance(getattr(config, field), bool):
            _fail(config, field, "must be True or False")
    if config.tensorboard and importlib.util.find_spec("tensorboardX") is None:  # imported at the first log
        _fail(config, "tensorboard",
              "needs tensorboardX (pip install tensorboardX); pass --no-tensorboard to train without it")
    if config.wandb and wandb_log.problem():
        _fail(config, "wandb", wandb_log.problem())
    if config.devices is not None:  # asks the backend for its device count (compiles nothing)
        try:
            sharding.check_device_count(config.devices)
        except sharding.DeviceCountError as error:
            raise ConfigError(str(error)) from None
