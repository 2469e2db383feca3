"""`TrainConfig`: every setting of a training run, with one line of help each (boxd-train's --help).

The config is plain data: it imports nothing from this project but the name lists (`envs.names`,
`boxd_mjx.agents.names`, which import nothing), starts no JAX backend, and checks nothing but its own
spelling. A setting left to the algorithm (`None`) takes the learner registry's default
(`boxd_mjx.agents.registry.algorithm_defaults`); what the values mean and their valid ranges are
checked once, when the config is settled (`boxd_mjx.training.build.settle`). A run writes the settled
config (no `auto`, no `None` the algorithm fills) to its config.json, so a resume computes exactly the same.

A field's help is the string under it. Where a field defaults to None, the help ends with
"(default: ...)", saying what None means; `GROUPS` sorts the fields into --help's sections.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import re
import typing
from typing import Any, Collection, Literal, Optional, get_args

from boxd_mjx.agents.names import ALL_LEARNERS, EXPLORE_ACTOR_REDUCTIONS, EXPLORE_TARGET_REDUCTIONS, PRESETS
from envs.names import ALL_TASKS, BACKEND_NAMES, EPISODE_LENGTHS, SOLVER_NAMES

# Fields whose "auto" is resolved when a run starts, from the platform and the seed count.
AUTO_FIELDS = ("backend", "boxd_fuse")

# Fields that only say where outputs go or how the run is driven: they may differ on resume.
# Everything else defines the computation, and a checkpoint written under other values is refused.
NON_IDENTITY_FIELDS = ("out", "name", "resume", "resume_strict", "devices", "compile_cache", "progress",
                       "progress_every", "tensorboard", "wandb", "checkpoint_minutes")

# Settings that no longer exist, and what replaced them (a config.json that has one still loads).
REMOVED_FIELDS = {
    "gating": "warm-up and the non-finite freeze are always gated by a select (what --gating select did); "
              "drop the flag",
}

# The comparison algorithms' settings (None for every other algorithm).
COMPARISON_FIELDS = ("oac_beta_ub", "oac_delta", "rnd_coef", "bro_resets", "top_bandit")

# The settings with a fixed set of values: --help lists them, the parser refuses others, and
# `CHOICES` (below) is what settling the config enforces. The names come from the registries' name lists.
Task = Literal[ALL_TASKS]
Algo = Literal[ALL_LEARNERS]
Preset = Literal[PRESETS]
Fuse = Literal["auto", "on", "off"]
ActorReduction = Literal[EXPLORE_ACTOR_REDUCTIONS]
TargetReduction = Literal[EXPLORE_TARGET_REDUCTIONS]
MatmulPrecision = Literal["default", "high", "highest"]
NonFinitePolicy = Literal["freeze", "stop", "off"]
Solver = Literal[SOLVER_NAMES]
Backend = Literal[("auto", *BACKEND_NAMES)]

class ConfigError(ValueError):
    """A config value is invalid. The message names the flag, the value and the valid choices;
    `field` is the setting's name where one setting is at fault."""

    def __init__(self, message: str, field: Optional[str] = None):
        super().__init__(message)
        self.field = field


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train one algorithm on one task for many seeds at once, in one compiled program."""

    # --- task and run -------------------------------------------------------------------------
    task: Task = "cheetah-run"
    """Task to train on."""
    algo: Algo = "boxd-td3"
    """Algorithm: a baseline, BOXD over one (boxd-*), or one of the paper's comparison algorithms."""
    seeds: str = "0-9"
    """Seeds to train together: a range '0-9', a list '0,3,7', or both '0-4,8'."""
    steps: int = 100_000
    """Environment steps per seed (the paper: 3,000,000)."""
    episode_length: Optional[int] = None
    """Control steps per episode, the time limit. (default: the task's own: DeepMind Control's 1000,
    gymnasium-robotics' max_episode_steps for the PointMazes)"""

    # --- algorithm: shared hyperparameters ----------------------------------------------------
    warmup: int = 10_000
    """Initial steps with uniform-random actions; updates start after them."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity per seed, in transitions."""
    batch_size: Optional[int] = None
    """Minibatch size of each update, drawn with replacement from the buffer. (default: the algorithm's)"""
    hidden_sizes: Optional[tuple[int, ...]] = None
    """Hidden layer widths of every actor and critic, e.g. 256 256. bro and bro-boxd take one width, repeated, for
    their residual BroNets and keep BRO's blocks (critic 2, actor 1). (default: the algorithm's)"""
    lr: Optional[float] = None
    """Adam learning rate of actors, critics and SAC's temperature. (default: the algorithm's)"""
    gamma: Optional[float] = None
    """Discount factor. (default: the algorithm's)"""
    tau: Optional[float] = None
    """Polyak rate of the target networks. (default: the algorithm's)"""

    # --- algorithm: base-algorithm details ----------------------------------------------------
    exploration_noise: Optional[float] = None
    """TD3: std of the Gaussian noise added to acting actions. (default: the algorithm's)"""
    target_noise: Optional[float] = None
    """TD3: std of the target-policy smoothing noise. (default: the algorithm's)"""
    target_noise_clip: Optional[float] = None
    """TD3: clip of the target-policy smoothing noise. (default: the algorithm's)"""
    policy_delay: Optional[int] = None
    """TD3: actor and target updates every this many critic updates. (default: the algorithm's)"""
    init_temperature: Optional[float] = None
    """SAC, REDQ: initial entropy temperature alpha. (default: the algorithm's)"""
    redq_critics: Optional[int] = None
    """REDQ: ensemble size N. (default: the algorithm's)"""
    redq_subset: Optional[int] = None
    """REDQ: critics M drawn for the target minimum. (default: the algorithm's)"""

    # --- algorithm: comparison algorithms -----------------------------------------------------
    oac_beta_ub: Optional[float] = None
    """OAC: optimism beta_UB of the bound Q_UB = mean + beta_UB * std of the two critics. (default: the algorithm's)"""
    oac_delta: Optional[float] = None
    """OAC: KL radius delta of the exploring action's shift. (default: the algorithm's)"""
    rnd_coef: Optional[float] = None
    """DERL: weight of the normalised RND bonus in the explore learner's reward. (default: the algorithm's)"""
    bro_resets: Optional[bool] = None
    """BRO, TOP, BRO-BOXD: re-initialise every network at BRO's scheduled env steps. (default: the algorithm's)"""
    top_bandit: Optional[bool] = None
    """TOP: beta per episode from TOP's bandit over {-1, 0}; False: BRO's fixed beta 0, what the paper's TOP-like most likely ran. (default: the algorithm's)"""

    # --- BOXD ---------------------------------------------------------------------------------
    preset: Preset = "default"
    """Where --boxd-n and --boxd-k come from when not given: default (n = k = 2) or paper (its Table 2)."""
    boxd_n: Optional[int] = None
    """Critics n of the explore learner. (default: from --preset)"""
    boxd_k: Optional[int] = None
    """Dropout samples k per critic in the explore target. (default: from --preset)"""
    dropout: Optional[float] = None
    """DroQ dropout rate p of the critics. (default: the algorithm's)"""
    schedule: str = "step"
    """Annealing of the acting policy: step (Eq. 9), linear, or fixed:x (fixed:0 always explores)."""
    schedule_steps: Optional[int] = None
    """Horizon T of the annealing schedule. (default: --steps)"""
    explore_actor_reduction: Optional[ActorReduction] = None
    """How the explore actor reduces its n critics: base (TD3 first, SAC min, REDQ mean), mean or max. (default: the algorithm's)"""
    explore_target_reduction: Optional[TargetReduction] = None
    """The explore critics' target over their n critics: max (Eq. 7, the UCB) or mean (no optimism). (default: the algorithm's)"""
    boxd_fuse: Fuse = "auto"
    """Run both learners' updates as one vmapped update; auto: on for a GPU where n fits."""

    # --- evaluation ---------------------------------------------------------------------------
    eval_every: int = 10_000
    """Evaluate (and log) every this many steps; also the length of one compiled chunk."""
    eval_episodes: int = 20
    """Evaluation episodes per seed, with the deterministic task policy."""
    eval_horizon: Optional[int] = None
    """Steps per evaluation episode. (default: --episode-length)"""

    # --- outputs, checkpoints and resume ------------------------------------------------------
    out: str = "runs"
    """Directory under which the run directory is created."""
    name: Optional[str] = None
    """Run directory name under --out. (default: TASK_ALGO_DATE-TIME)"""
    resume: Optional[str] = None
    """Continue the run in this directory from its latest checkpoint, with its config.json. (default: a new run)"""
    resume_strict: bool = False
    """With --resume: refuse a checkpoint that fails its integrity check instead of using an older one."""
    checkpoint_every: int = 50_000
    """Checkpoint at the first evaluation at or after every multiple of this many steps, and at the end."""
    checkpoint_minutes: Optional[float] = None
    """Also checkpoint whenever this many minutes have passed since the last checkpoint (mid-chunk). (default: off)"""
    keep_checkpoints: int = 3
    """Checkpoints kept; older ones are deleted."""
    tensorboard: bool = True
    """Write TensorBoard event files to RUN_DIR/tb (view with: pip install tensorboard; tensorboard --logdir OUT)."""
    wandb: bool = False
    """Log the same scalars to Weights & Biases (pip install wandb; project: WANDB_PROJECT; WANDB_MODE=offline needs no network)."""
    progress: bool = True
    """Show a progress bar."""
    progress_every: int = 1_000
    """At most this many steps between progress-bar updates (results do not depend on it)."""

    # --- hardware and numerics ----------------------------------------------------------------
    devices: Optional[int] = None
    """Devices to spread the seeds over; seeds are padded to a multiple of it. (default: all)"""
    backend: Backend = "auto"
    """Physics backend: mjx (JAX on the device), mujoco (MuJoCo C on host threads), or auto (the faster here)."""
    solver: Solver = "fast"
    """Physics solver: fast (fewer iterations) or faithful (dm_control's own settings)."""
    overlap: bool = False
    """Update on the buffer as it stood before this step's transition, so host physics runs during the update."""
    matmul_precision: MatmulPrecision = "highest"
    """Matmul precision of every learner and env computation."""
    nonfinite: NonFinitePolicy = "freeze"
    """On a non-finite value in a seed: freeze (keep its last finite learner, go on), stop (end the run), or
    off (no check, as the paper's code: non-finite values go on into the seed's scores; faster on a CPU)."""
    compile_cache: bool = True
    """Keep compiled programs in ~/.cache/boxd-mjx/jax, so a second run of a config compiles less."""

    # --- derived ------------------------------------------------------------------------------
    @functools.cached_property
    def seed_list(self) -> tuple[int, ...]:
        """The seeds, parsed once."""
        return parse_seeds(self.seeds)

    @property
    def schedule_horizon(self) -> int:
        """T of the annealing schedule (Eq. 9): schedule_steps, or steps when it is not given."""
        return self.steps if self.schedule_steps is None else self.schedule_steps

    @property
    def time_limit(self) -> int:
        """Control steps per episode: episode_length, or the task's own limit when it is not given."""
        return EPISODE_LENGTHS[self.task] if self.episode_length is None else self.episode_length

    @property
    def horizon(self) -> int:
        """Steps of each evaluation episode: eval_horizon, or the time limit when it is not given."""
        return self.time_limit if self.eval_horizon is None else self.eval_horizon

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def identity(self) -> dict[str, Any]:
        """The fields that define the computation, JSON-normalised (tuples as lists)."""
        data = json.loads(json.dumps(self.to_dict()))
        return {k: v for k, v in data.items() if k not in NON_IDENTITY_FIELDS}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "TrainConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        values = current_spelling(data)  # a field it leaves out keeps its default
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"config has unknown fields {unknown}; known: {sorted(names)}")
        hints = typing.get_type_hints(cls)
        for name, value in values.items():
            check_type(name, value, hints[name])
        if values.get("hidden_sizes") is not None:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        return cls(**values)

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)


# --help's sections: name -> (what the section holds, its fields). Every field is in exactly one.
GROUPS: dict[str, tuple[str, tuple[str, ...]]] = {
    "task and run": ("What to train, and for how long.", ("task", "algo", "seeds", "steps", "episode_length")),
    "algorithm": ("The learner's hyperparameters; one left out takes the algorithm's own (--print-config shows it).", (
        "warmup", "buffer_size", "batch_size", "hidden_sizes", "lr", "gamma", "tau", "exploration_noise",
        "target_noise", "target_noise_clip", "policy_delay", "init_temperature", "redq_critics", "redq_subset",
        "oac_beta_ub", "oac_delta", "rnd_coef", "bro_resets", "top_bandit")),
    "boxd": ("BOXD's explore learner and the annealing of the acting policy.", (
        "preset", "boxd_n", "boxd_k", "dropout", "schedule", "schedule_steps", "explore_actor_reduction",
        "explore_target_reduction", "boxd_fuse")),
    "evaluation": ("Evaluation of the task policy.", ("eval_every", "eval_episodes", "eval_horizon")),
    "outputs": ("The run directory, checkpoints, resume and progress.", (
        "out", "name", "resume", "resume_strict", "checkpoint_every", "checkpoint_minutes", "keep_checkpoints",
        "tensorboard", "wandb", "progress", "progress_every")),
    "hardware": ("Devices, physics and numerics.", (
        "devices", "backend", "solver", "overlap", "matmul_precision", "nonfinite", "compile_cache")),
}


_KINDS = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _kind(hint: Any) -> tuple[Any, bool]:
    """(the value type of a field's hint, whether None is allowed)."""
    if typing.get_origin(hint) is typing.Union and type(None) in get_args(hint):
        (inner,) = [arg for arg in get_args(hint) if arg is not type(None)]
        return inner, True
    return hint, False


def _is(value: Any, hint: Any) -> bool:
    if typing.get_origin(hint) is Literal:
        return any(type(value) is type(choice) for choice in get_args(hint))  # which one: `check_choice`
    if typing.get_origin(hint) is tuple:  # tuple[int, ...]
        return isinstance(value, (list, tuple)) and all(_is(v, get_args(hint)[0]) for v in value)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def check_type(name: str, value: Any, hint: Any) -> None:
    """ConfigError (naming the field) unless `value` is of the field's type: a config read from a
    file is checked before anything uses it."""
    inner, optional = _kind(hint)
    if (value is None and optional) or _is(value, inner):
        return
    if typing.get_origin(inner) is tuple:
        kind = "a list of integers, e.g. [256, 256]"
    elif typing.get_origin(inner) is Literal:
        kind = "one of: " + ", ".join(map(str, get_args(inner)))
    else:
        kind = _KINDS.get(inner, getattr(inner, "__name__", str(inner)))
    hint_text = ' (seeds are written as text: "0-4", "5" or "0,3,7")' if name == "seeds" else ""
    raise ConfigError(f"{name}: {json.dumps(value)} is not {kind}{' or null' if optional else ''}{hint_text}",
                      field=name)


def _choices(hint: Any) -> Optional[tuple]:
    """The values of a Literal, or of an Optional Literal (with None among them); else None."""
    if typing.get_origin(hint) is Literal:
        return get_args(hint)
    if typing.get_origin(hint) is typing.Union and type(None) in get_args(hint):
        (inner,) = [arg for arg in get_args(hint) if arg is not type(None)]
        return (*get_args(inner), None) if typing.get_origin(inner) is Literal else None
    return None


# field -> its valid values, for every setting with a fixed set of them (from the types above).
CHOICES: dict[str, tuple] = {name: values for name, hint in typing.get_type_hints(TrainConfig).items()
                             if (values := _choices(hint)) is not None}


def check_choice(field: str, value: Any) -> None:
    """ConfigError unless `value` is one of field's CHOICES."""
    if value not in CHOICES[field]:
        valid = ", ".join(v for v in CHOICES[field] if v is not None)
        raise ConfigError(f"--{field.replace('_', '-')} {value!r}: not one of: {valid}")


def check_choices(config: TrainConfig, skip: Collection[str] = ()) -> TrainConfig:
    """`config`, if every setting with a fixed set of values holds one of them; else ConfigError. The
    settings in `skip` are left to whoever owns them (the learner registry checks its own)."""
    for field in CHOICES:
        if field not in skip:
            check_choice(field, getattr(config, field))
    return config


def upgrade(data: dict[str, Any]) -> dict[str, Any]:
    """A config record (config.json, a checkpoint's identity) as this version writes it, to compare
    with one: `current_spelling`, and the fields older versions did not record yet as those runs had
    them (no schedule_steps: T was steps; no preset: n and k were given; none of the comparison
    algorithms' settings; a record without a batch size: the algorithm's own)."""
    values = current_spelling(data)
    values.setdefault("schedule_steps", None)
    values.setdefault("preset", "default")
    if "batch_size" not in values:  # the learner registry's, loaded only for such a record
        from boxd_mjx.agents.registry import TRAINER_DEFAULTS

        values["batch_size"] = TRAINER_DEFAULTS.get(values.get("algo", TrainConfig.algo), {}).get("batch_size")
    for name in COMPARISON_FIELDS:
        values.setdefault(name, None)
    return values


def current_spelling(data: dict[str, Any]) -> dict[str, Any]:
    """Config values as this version spells them: older versions wrote boxd_fuse as a bool, and a
    gating field, which no longer exists. A field left out keeps its default."""
    values = {k: v for k, v in data.items() if k not in REMOVED_FIELDS}
    if isinstance(values.get("boxd_fuse"), bool):
        values["boxd_fuse"] = "on" if values["boxd_fuse"] else "off"
    return values


def removed_flag(argv) -> Optional[str]:
    """The error for a removed setting among command-line flags, or None."""
    for arg in argv:
        name = arg.removeprefix("--").split("=", 1)[0].replace("-", "_")
        if arg.startswith("--") and name in REMOVED_FIELDS:
            return f"--{name.replace('_', '-')} is no longer a setting: {REMOVED_FIELDS[name]}"
    return None


# ---------------------------------------------------------------------------------------------
# Seeds
# ---------------------------------------------------------------------------------------------

_SEED_PART = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")
MAX_SEED = 2**31 - 1
MAX_SEEDS = 100_000  # more seeds than any one program can hold; the memory checks refuse far fewer


@functools.lru_cache(maxsize=64)
def parse_seeds(text: str) -> tuple[int, ...]:
    """'0-9' -> (0, ..., 9); '0,3,7' -> (0, 3, 7); '0-2,5' -> (0, 1, 2, 5). Raises ConfigError.

    Linear in the seed count, and bounded: the count is checked before the tuple is built."""
    if not isinstance(text, str) or not text.strip():
        raise ConfigError(f"--seeds {text!r}: empty; give a range like '0-9' or a list like '0,3,7'")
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
    count = sum(last - first + 1 for first, last in parts)  # before any tuple is built
    if count > MAX_SEEDS:
        raise ConfigError(f"--seeds {text!r}: {count:,} seeds; at most {MAX_SEEDS:,} can train in one run")
    seeds = tuple(s for first, last in parts for s in range(first, last + 1))
    if len(set(seeds)) != len(seeds):
        seen, duplicates = set(), set()
        for s in seeds:
            (duplicates if s in seen else seen).add(s)
        raise ConfigError(f"--seeds {text!r}: seeds {sorted(duplicates)} appear more than once")
    return seeds
