"""The typed training config behind `train.py`, and its validation.

`TrainConfig` is a plain dataclass: each field's docstring is its `--help` line (tyro renders it), and
its defaults are the paper's protocol (SPEC §2) except `steps`, which defaults to a budget that
finishes in minutes on one GPU. `validate(config)` checks every value before anything is built or
compiled and raises `ConfigError` naming the field, the value and what would be valid.

This module imports neither tyro nor the envs/learners (nor starts a JAX backend) at import time, so
the library works without the CLI; the task and algorithm lists are read from `envs.ALL_TASKS` and
`boxd_mjx.learners.LEARNERS` when validating.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import re
from typing import Any, Optional

MATMUL_PRECISIONS = ("default", "high", "highest")
GATINGS = ("auto", "cond", "select")
FUSES = ("auto", "on", "off")
# Fields whose "auto" the trainer resolves once, when a run starts, from the platform and the seed count
# (`resolve`); the run's config.json records what they became.
AUTO_FIELDS = ("backend", "gating", "boxd_fuse")
NONFINITE_POLICIES = ("freeze", "stop")

# BOXD's (n, k) per preset. "paper" is the paper's Table 2 (Appendix C), by task and base algorithm;
# a task or base it does not list takes the default, n = k = 2 (the paper's Fig. 8 setting).
PRESETS = ("default", "paper")
DEFAULT_BOXD_NK = (2, 2)
PAPER_BOXD_NK = {
    ("hopper-hop", "td3"): (10, 2), ("hopper-hop", "sac"): (10, 2),
    ("humanoid-run", "sac"): (2, 3),
    ("humanoid-stand", "td3"): (2, 4), ("humanoid-stand", "sac"): (2, 3),
    ("humanoid-walk", "sac"): (2, 4),
    ("quadruped-run", "td3"): (2, 10), ("quadruped-run", "sac"): (2, 3),
    ("quadruped-walk", "sac"): (2, 3),
}

# Fields that only say where outputs go or how the run is driven: they may differ on resume.
# Everything else defines the computation, and a checkpoint written under other values is refused.
NON_IDENTITY_FIELDS = ("out", "name", "resume", "resume_strict", "devices", "compile_cache", "progress",
                       "progress_every")


class ConfigError(ValueError):
    """A config value is invalid. The message names the field, the value and the valid choices."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train one algorithm on one task for many seeds at once, in one compiled program."""

    # --- what to run --------------------------------------------------------------------------
    task: str = "cheetah-run"
    """DeepMind Control task, e.g. cheetah-run (the list is printed above)."""
    algo: str = "boxd-td3"
    """Algorithm: a base learner or its BOXD version (the list is printed above)."""
    seeds: str = "0-9"
    """Seeds to train together: a range '0-9', a list '0,3,7', or both '0-4,8'."""
    steps: int = 100_000
    """Environment steps per seed (the paper: 3,000,000; the default finishes in minutes on a GPU)."""

    # --- shared hyperparameters (SPEC §2) -----------------------------------------------------
    warmup: int = 10_000
    """Initial steps with uniform-random actions; learner updates start after them."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity per seed (transitions)."""
    batch_size: int = 256
    """Minibatch size of each update, drawn uniformly with replacement from the filled buffer (so it may exceed --warmup)."""
    hidden_sizes: tuple[int, ...] = (256, 256)
    """Hidden layer widths of every actor and critic."""
    lr: float = 3e-4
    """Adam learning rate of actors, critics (and SAC's temperature)."""
    gamma: float = 0.99
    """Discount factor."""
    tau: float = 0.005
    """Polyak rate of the target networks."""

    # --- base-algorithm details (the jaxrl defaults the paper inherits) -----------------------
    exploration_noise: float = 0.1
    """TD3: std of the Gaussian noise added to acting actions."""
    target_noise: float = 0.2
    """TD3: std of the target-policy smoothing noise."""
    target_noise_clip: float = 0.5
    """TD3: clip of the target-policy smoothing noise."""
    policy_delay: int = 2
    """TD3: actor and target updates every this many critic updates."""
    init_temperature: float = 1.0
    """SAC/REDQ: initial entropy temperature alpha."""
    redq_critics: int = 10
    """REDQ: ensemble size N."""
    redq_subset: int = 2
    """REDQ: critics M drawn for the target minimum."""

    # --- BOXD ---------------------------------------------------------------------------------
    preset: str = "default"
    """BOXD: where --boxd-n and --boxd-k come from when not given: default (n = k = 2, the paper's Fig. 8) or paper (its Table 2, per task and base)."""
    boxd_n: Optional[int] = None
    """BOXD: critics n of the explore learner (default: from --preset)."""
    boxd_k: Optional[int] = None
    """BOXD: dropout samples k per critic in the explore target (default: from --preset)."""
    dropout: float = 0.001
    """BOXD: DroQ dropout rate p of the critics."""
    schedule: str = "step"
    """BOXD: annealing of the acting policy: step (Eq. 9), linear, or fixed:<s> (fixed:0 = always explore)."""
    schedule_steps: Optional[int] = None
    """BOXD: the horizon T of the annealing schedule (default: --steps); with --schedule-steps 3000000, a shorter run is a prefix of the paper's."""
    explore_actor_reduction: str = "base"
    """BOXD: how the explore actor reduces its n critics: base (TD3 first, SAC min, REDQ mean), mean or max."""
    explore_target_reduction: str = "max"
    """BOXD: the explore critics' target over their n critics (each averaged over k dropout samples): max (Eq. 7, the UCB) or mean (the paper's ablation of the max, Fig. 13: no optimism, c = 0)."""
    boxd_fuse: str = "auto"
    """BOXD: on runs both learners' updates (and actors) as one base update vmapped over the pair, so each matmul is one kernel for both; it needs boxd_n equal to the base's critic count (TD3/SAC: 2), and the task learner's target masks are then other draws than unfused (same distribution). auto: on on a GPU where the shapes allow it (10 seeds on the H100: -12 to -16 % per iteration), off on the CPU (+3 to +20 %)."""

    # --- evaluation ---------------------------------------------------------------------------
    eval_every: int = 10_000
    """Evaluate (and log) every this many steps; also the length of one compiled chunk."""
    eval_episodes: int = 20
    """Evaluation episodes per seed, deterministic task policy."""
    episode_length: int = 1000
    """Control steps per episode (time limit; DMC uses 1000). Shorter only for tests."""
    eval_horizon: Optional[int] = None
    """Steps per evaluation episode (default: episode_length)."""

    # --- outputs and resume -------------------------------------------------------------------
    out: str = "runs"
    """Directory under which the run directory is created."""
    name: Optional[str] = None
    """Run directory name under --out (default: <task>_<algo>_<date>-<time>)."""
    resume: Optional[str] = None
    """Continue the run in this directory from its latest checkpoint (its config.json is the config)."""
    resume_strict: bool = False
    """With --resume: refuse a checkpoint that fails its integrity check instead of falling back to an older one."""
    checkpoint_every: int = 50_000
    """Checkpoint at the first evaluation at or after every multiple of this many steps, and at the end."""
    keep_checkpoints: int = 3
    """Checkpoints kept; older ones are deleted."""

    # --- numerics and hardware ----------------------------------------------------------------
    matmul_precision: str = "highest"
    """Matmul precision of every learner and env computation: default, high or highest (TF32 destabilises RL)."""
    nonfinite: str = "freeze"
    """On a non-finite loss or parameter in a seed: freeze (keep that seed's last finite learner and go on) or stop (end the run, keep the last good checkpoint)."""
    solver: str = "fast"
    """Physics solver: fast (8 solver / 16 line-search iterations) or faithful (dm_control's own, Newton 100/50)."""
    backend: str = "auto"
    """Physics backend: mjx (JAX on the device), mujoco (MuJoCo C on host threads, dm_control's exact float64 physics), or auto (the faster one for this many seeds on this platform, envs.auto_backend: mujoco on the CPU, and on a GPU up to 1000 seeds)."""
    gating: str = "auto"
    """How warm-up and the non-finite freeze gate each step's act and update: auto (select, except cond for a single seed on the CPU: the faster one measured), cond (branches on an unbatched predicate: skips the update during warm-up, but each branch is a device-to-host sync on a GPU) or select (always computes both, keeps one with a select; no branch). Results agree to float rounding (XLA fuses the two programs differently)."""
    overlap: bool = False
    """Update on the replay buffer as it stood before this step's transition, so a step's host physics (--backend mujoco) runs during the update; with mjx only that order changes (the paper updates after adding)."""
    devices: Optional[int] = None
    """Devices to spread the seeds over (default: all); seeds are padded to a multiple of it with discarded copies."""
    compile_cache: bool = True
    """Keep compiled programs in ~/.cache/boxd-mjx/jax (JAX's persistent cache), so a second run of a config compiles less."""
    progress: bool = True
    """Show a progress bar."""
    progress_every: int = 1_000
    """Steps between progress-bar updates: training runs in pieces this long between evaluations (the same compiled program; results are identical)."""

    # --- derived ------------------------------------------------------------------------------
    @property
    def seed_list(self) -> list[int]:
        return parse_seeds(self.seeds)

    @property
    def schedule_horizon(self) -> int:
        """T of the annealing schedule (Eq. 9): schedule_steps, or steps when it is not given."""
        return self.steps if self.schedule_steps is None else self.schedule_steps

    @property
    def horizon(self) -> int:
        return self.episode_length if self.eval_horizon is None else self.eval_horizon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """The fields that define the computation, JSON-normalised (tuples as lists)."""
        data = json.loads(json.dumps(self.to_dict()))
        return {k: v for k, v in data.items() if k not in NON_IDENTITY_FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"config has unknown fields {unknown}; known: {sorted(names)}")
        values = upgrade(data)
        if "hidden_sizes" in values:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        return cls(**values)

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)


def upgrade(data: dict[str, Any]) -> dict[str, Any]:
    """A config dict (or checkpoint identity) as this version writes it: boxd_fuse was a bool before
    it took auto (True -> "on", False -> "off"), and schedule_steps was absent before it existed (T was
    steps, which None means); so was preset (n and k were always explicit)."""
    values = dict(data)
    values.setdefault("schedule_steps", None)
    values.setdefault("preset", "default")  # before presets, n and k were always given
    if isinstance(values.get("boxd_fuse"), bool):
        values["boxd_fuse"] = "on" if values["boxd_fuse"] else "off"
    return values


# ---------------------------------------------------------------------------------------------
# "auto" resolved for a platform, and the learner's settings
# ---------------------------------------------------------------------------------------------


def _default_platform() -> str:
    import jax  # only here: importing this module starts no JAX backend

    return jax.default_backend()


def resolved_backend(config: TrainConfig, platform: Optional[str] = None) -> str:
    """config.backend, with "auto" resolved for this run's batch (its seeds, all stepped at once)."""
    if config.backend != "auto":
        return config.backend
    import envs

    return envs.auto_backend(len(config.seed_list), platform)


def resolved_gating(config: TrainConfig, platform: Optional[str] = None) -> str:
    """config.gating, with "auto" resolved: select, except cond for one seed on the CPU. Measured
    (docs/performance.md): on the H100 select is faster at every seed count (cheetah-run, 10 seeds:
    3.19 -> 2.18 ms unfused, 2.11 -> 1.83 ms fused; 100 seeds: 8.88 -> 8.44 ms); on the 2-core CPU
    it is 10 % faster at 10 seeds and 7 % slower at 1 (the update it computes during warm-up too
    costs more there than the branch)."""
    if config.gating != "auto":
        return config.gating
    platform = platform or _default_platform()
    return "cond" if platform == "cpu" and len(config.seed_list) == 1 else "select"


def fusable(config: TrainConfig) -> bool:
    """Whether BOXD's two learners have the same shapes, so `boxd_fuse` can stack them: the explore
    learner's n critics equal the base's critic count."""
    return config.algo.startswith("boxd-") and boxd_nk(config)[0] == base_critics(config)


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
    """The base learner's critic count: REDQ's ensemble, or TD3's and SAC's pair."""
    return config.redq_critics if config.algo.endswith("redq") else 2


def resolved_fuse(config: TrainConfig, platform: Optional[str] = None) -> str:
    """config.boxd_fuse, with "auto" resolved: on on a GPU where `fusable`, else off. Measured
    (docs/performance.md): on the H100 the fused pair is faster at 10 seeds (cheetah-run 2.18 ->
    1.83 ms, humanoid-run 2.30 -> 2.03 ms) and level at 100 (+0.8 %, -1.1 %); on the 2-core CPU it
    is slower (+3 % at 1 seed, +20 % at 10)."""
    if config.boxd_fuse != "auto":
        return config.boxd_fuse
    platform = platform or _default_platform()
    return "on" if platform != "cpu" and fusable(config) else "off"


def resolve(config: TrainConfig, platform: Optional[str] = None) -> TrainConfig:
    """`config` with every "auto" of `AUTO_FIELDS` replaced by what it means for this
    platform (default: JAX's default backend) and seed count. A run resolves its config once, when it
    starts, and writes the result to its config.json, so a resume steps the same physics and state."""
    n, k = boxd_nk(config)
    return config.replace(backend=resolved_backend(config, platform), gating=resolved_gating(config, platform),
                          boxd_fuse=resolved_fuse(config, platform), boxd_n=n, boxd_k=k)


def learner_settings(config: TrainConfig) -> dict[str, Any]:
    """The TrainConfig fields the learner registry takes, by its names."""
    from boxd_mjx import learners

    wanted = {
        "hidden_sizes": tuple(config.hidden_sizes),
        "lr": config.lr,
        "gamma": config.gamma,
        "tau": config.tau,
        "exploration_noise": config.exploration_noise,
        "target_noise": config.target_noise,
        "target_noise_clip": config.target_noise_clip,
        "policy_delay": config.policy_delay,
        "init_temperature": config.init_temperature,
        "num_critics": base_critics(config),
        "target_subset": config.redq_subset,
        "n": boxd_nk(config)[0],
        "k": boxd_nk(config)[1],
        "dropout": config.dropout,
        "explore_actor_reduction": config.explore_actor_reduction,
        "explore_target_reduction": config.explore_target_reduction,
        "fuse": resolved_fuse(config) == "on",
    }
    # Each algorithm takes only its own settings (TD3's noises mean nothing to SAC).
    accepted = learners.default_settings(config.algo)
    return {name: value for name, value in wanted.items() if name in accepted}


# ---------------------------------------------------------------------------------------------
# Parsing and validation
# ---------------------------------------------------------------------------------------------

_SEED_PART = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")
MAX_SEED = 2**31 - 1
MAX_BUFFER = 2**31 - 1


MAX_SEEDS = 100_000  # more seeds than any one program can hold; the memory checks refuse far fewer


@functools.lru_cache(maxsize=64)
def _parse_seeds(text: str) -> tuple[int, ...]:
    parts = []
    for part in text.split(","):
        match = _SEED_PART.match(part)
        if not match:
            raise ConfigError(
                f"--seeds {text!r}: cannot read {part!r}; use non-negative integers as '0-9', '0,3,7' or '0-4,8'"
            )
        first = int(match.group(1))
        last = int(match.group(2)) if match.group(2) is not None else first
        if last < first:
            raise ConfigError(f"--seeds {text!r}: range {part.strip()!r} runs backwards; write {last}-{first}")
        if last > MAX_SEED:
            raise ConfigError(f"--seeds {text!r}: seeds must be at most {MAX_SEED}")
        parts.append((first, last))
    count = sum(last - first + 1 for first, last in parts)  # before any list is built
    if count > MAX_SEEDS:
        raise ConfigError(f"--seeds {text!r}: {count:,} seeds; at most {MAX_SEEDS:,} can train in one run")
    seeds = [s for first, last in parts for s in range(first, last + 1)]
    if len(set(seeds)) != len(seeds):
        seen, duplicates = set(), set()
        for s in seeds:
            (duplicates if s in seen else seen).add(s)
        raise ConfigError(f"--seeds {text!r}: seeds {sorted(duplicates)} appear more than once")
    return tuple(seeds)


def parse_seeds(text: str) -> list[int]:
    """'0-9' -> [0..9]; '0,3,7' -> [0, 3, 7]; '0-2,5' -> [0, 1, 2, 5]. Raises ConfigError.

    Linear in the seed count, and bounded: the count is checked before the list is built."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"--seeds {text!r}: empty; give a range like '0-9' or a list like '0,3,7'")
    return list(_parse_seeds(text))


class Registries:
    """The valid names the config is checked against, read from envs and boxd_mjx (or given)."""

    def __init__(self, tasks=None, ported_tasks=None, algos=None, solvers=None, backends=None,
                 schedules=None, explore_reductions=None, explore_target_reductions=None):
        self._given = dict(tasks=tasks, ported_tasks=ported_tasks, algos=algos, solvers=solvers,
                           backends=backends, schedules=schedules, explore_reductions=explore_reductions,
                           explore_target_reductions=explore_target_reductions)

    def get(self, name: str) -> tuple[str, ...]:
        given = self._given[name]
        if given is not None:
            return tuple(given)
        if name in ("tasks", "ported_tasks", "solvers", "backends"):
            import envs

            return tuple({
                "tasks": lambda: envs.ALL_TASKS,
                "ported_tasks": envs.available_tasks,
                "solvers": lambda: envs.SOLVER_SETTINGS,
                "backends": lambda: ("auto", *envs.base.BACKENDS),
            }[name]())
        if name == "algos":
            from boxd_mjx import learners

            return tuple(learners.LEARNERS)
        if name in ("explore_reductions", "explore_target_reductions"):
            from boxd_mjx import boxd

            return tuple(boxd.EXPLORE_ACTOR_REDUCTIONS if name == "explore_reductions" else boxd.EXPLORE_TARGET_REDUCTIONS)
        if name == "schedules":
            from boxd_mjx import schedule

            return tuple(schedule.SCHEDULES)
        raise KeyError(name)


def validate(config: TrainConfig, registries: Registries | None = None, check_learner: bool = True) -> TrainConfig:
    """Checks every field; returns the config unchanged or raises ConfigError.

    Nothing is traced or compiled (`devices` is checked against the backend's device count, which
    starts the backend). The names are checked against `registries`
    (default: the envs and learner registries). With `check_learner`, the learner registry also
    checks its settings (`boxd_mjx.learners.make_learner`)."""
    registries = registries or Registries()

    def fail(field: str, problem: str) -> None:
        value = getattr(config, field)
        raise ConfigError(f"--{field.replace('_', '-')} {value!r}: {problem}")

    def choice(field: str, valid) -> None:
        if getattr(config, field) not in valid:
            fail(field, "not one of: " + ", ".join(valid))

    def integer(field: str, minimum: int, allow_none: bool = False) -> None:
        value = getattr(config, field)
        if value is None and allow_none:
            return
        if isinstance(value, bool) or not isinstance(value, int):
            fail(field, "must be an integer")
        if value < minimum:
            fail(field, f"must be at least {minimum}")

    def real(field: str, low: float, high: float, low_open=False, high_open=False) -> None:
        value = getattr(config, field)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            fail(field, "must be a finite number")
        if (value < low or (low_open and value == low)) or (value > high or (high_open and value == high)):
            fail(field, f"must be in {'(' if low_open else '['}{low}, {high}{')' if high_open else ']'}")

    # what to run
    choice("task", registries.get("tasks"))
    ported = registries.get("ported_tasks")
    if config.task not in ported:
        fail("task", "is not ported to MJX yet; available now: " + ", ".join(ported))
    choice("algo", registries.get("algos"))
    parse_seeds(config.seeds)
    integer("steps", 1)

    # hyperparameters
    integer("warmup", 0)
    if config.warmup >= config.steps:
        fail("warmup", f"must be below --steps ({config.steps}), or no update would ever run")
    integer("buffer_size", 1)
    if config.buffer_size > MAX_BUFFER:
        fail("buffer_size", f"must be at most {MAX_BUFFER:,} (int32 slot indices)")
    integer("batch_size", 1)
    if config.batch_size > config.buffer_size:
        fail("batch_size", f"must be at most --buffer-size ({config.buffer_size:,}): a batch is drawn from the buffer")
    if not isinstance(config.hidden_sizes, tuple) or not config.hidden_sizes or not all(
        isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in config.hidden_sizes
    ):
        fail("hidden_sizes", "must be one or more positive integers, e.g. 256 256")
    real("lr", 0.0, 1.0, low_open=True)
    real("gamma", 0.0, 1.0, high_open=True)
    real("tau", 0.0, 1.0, low_open=True)
    real("exploration_noise", 0.0, math.inf)
    real("target_noise", 0.0, math.inf)
    real("target_noise_clip", 0.0, math.inf)
    integer("policy_delay", 1)
    real("init_temperature", 0.0, math.inf, low_open=True)
    integer("redq_critics", 2)
    integer("redq_subset", 1)
    if config.redq_subset > config.redq_critics:
        fail("redq_subset", f"must be at most --redq-critics ({config.redq_critics})")

    # BOXD
    choice("preset", PRESETS)
    integer("boxd_n", 1, allow_none=True)
    integer("boxd_k", 1, allow_none=True)
    real("dropout", 0.0, 1.0, high_open=True)
    _check_schedule(config.schedule, registries.get("schedules"))
    integer("schedule_steps", 1, allow_none=True)
    if config.schedule_steps is not None and config.schedule_steps > MAX_BUFFER:
        fail("schedule_steps", f"must be at most {MAX_BUFFER:,} (an int32 step count)")
    choice("explore_actor_reduction", registries.get("explore_reductions"))
    choice("explore_target_reduction", registries.get("explore_target_reductions"))

    # evaluation
    integer("eval_every", 1)
    integer("eval_episodes", 1)
    integer("episode_length", 1)
    integer("eval_horizon", 1, allow_none=True)

    # outputs
    integer("checkpoint_every", 1)
    integer("keep_checkpoints", 1)
    integer("progress_every", 1)
    if not isinstance(config.out, str) or not config.out:
        fail("out", "must be a directory path")
    if config.name is not None and (not config.name or "/" in config.name or config.name in (".", "..")):
        fail("name", "must be a plain directory name (no '/')")
    if config.resume is not None and (not isinstance(config.resume, str) or not config.resume):
        fail("resume", "must be a run directory")

    # numerics and hardware
    for flag in ("overlap", "progress", "resume_strict", "compile_cache"):
        if not isinstance(getattr(config, flag), bool):
            fail(flag, "must be True or False")
    choice("matmul_precision", MATMUL_PRECISIONS)
    choice("gating", GATINGS)
    choice("boxd_fuse", FUSES)
    choice("nonfinite", NONFINITE_POLICIES)
    choice("solver", registries.get("solvers"))
    choice("backend", registries.get("backends"))
    if config.devices is not None:  # asks the backend for its device count (compiles nothing)
        from boxd_mjx import sharding

        try:
            sharding.check_device_count(config.devices)
        except sharding.DeviceCountError as error:
            raise ConfigError(str(error)) from None

    if check_learner:
        try:
            from boxd_mjx import learners

            learners.make_learner(config.algo, **learner_settings(config))
        except ValueError as error:
            raise ConfigError(f"--algo {config.algo!r}: {error}") from error
    return config


def _check_schedule(text: Any, valid_names) -> None:
    from boxd_mjx import schedule

    try:
        if not isinstance(text, str):
            raise ValueError("must be a string")
        schedule.parse_schedule(text)
    except ValueError as error:
        raise ConfigError(f"--schedule {text!r}: not a schedule ({error}); valid: {', '.join(valid_names)} "
                          "(fixed:x with x in [0, 1], e.g. fixed:0 always explores)") from None
