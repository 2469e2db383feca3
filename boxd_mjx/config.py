"""`TrainConfig`: every setting of a training run, with one line of help each (train.py's --help).

The config is plain data: it imports nothing from this project, starts no JAX backend, and checks
nothing but its own spelling. What the values mean, their valid ranges and the defaults left to the
learner (`None`) are decided in one place, `boxd_mjx.build`. A run writes the resolved config (no
`auto`, no `None` the learner fills) to its config.json, so a resume computes exactly the same.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import re
from typing import Any, Literal, Optional, get_args

# Fields whose "auto" is resolved when a run starts, from the platform and the seed count.
AUTO_FIELDS = ("backend", "boxd_fuse")

# Fields that only say where outputs go or how the run is driven: they may differ on resume.
# Everything else defines the computation, and a checkpoint written under other values is refused.
NON_IDENTITY_FIELDS = ("out", "name", "resume", "resume_strict", "devices", "compile_cache", "progress",
                       "progress_every", "tensorboard", "checkpoint_minutes")

# Settings that no longer exist, and what replaced them (a config.json that has one still loads).
REMOVED_FIELDS = {
    "gating": "warm-up and the non-finite freeze are always gated by a select (what --gating select did); "
              "drop the flag",
}

# The comparison algorithms' settings (None for every other algorithm).
COMPARISON_FIELDS = ("oac_beta_ub", "oac_delta", "rnd_coef", "bro_resets")

# The minibatch size of an algorithm whose source does not fix its own (learners.TRAINER_DEFAULTS).
DEFAULT_BATCH_SIZE = 256

# BOXD's (n, k) per preset. "paper" is the paper's Table 2 (Appendix C), by task and base algorithm;
# a task or base it does not list takes the default, n = k = 2 (the paper's Fig. 8 setting).
# The choices of the trainer's own settings (`--help` lists them; build.check enforces them).
Preset = Literal["default", "paper"]
Fuse = Literal["auto", "on", "off"]
MatmulPrecision = Literal["default", "high", "highest"]
NonFinitePolicy = Literal["freeze", "stop"]
PRESETS, FUSES = get_args(Preset), get_args(Fuse)
MATMUL_PRECISIONS, NONFINITE_POLICIES = get_args(MatmulPrecision), get_args(NonFinitePolicy)
DEFAULT_BOXD_NK = (2, 2)
PAPER_BOXD_NK = {
    ("hopper-hop", "td3"): (10, 2), ("hopper-hop", "sac"): (10, 2),
    ("humanoid-run", "sac"): (2, 3),
    ("humanoid-stand", "td3"): (2, 4), ("humanoid-stand", "sac"): (2, 3),
    ("humanoid-walk", "sac"): (2, 4),
    ("quadruped-run", "td3"): (2, 10), ("quadruped-run", "sac"): (2, 3),
    ("quadruped-walk", "sac"): (2, 3),
}


class ConfigError(ValueError):
    """A config value is invalid. The message names the flag, the value and the valid choices."""


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Train one algorithm on one task for many seeds at once, in one compiled program."""

    # --- what to run --------------------------------------------------------------------------
    task: str = "cheetah-run"
    """DeepMind Control task, e.g. cheetah-run (the list is printed above)."""
    algo: str = "boxd-td3"
    """Algorithm: a base learner, its BOXD version, or a comparison algorithm (the list is printed above)."""
    seeds: str = "0-9"
    """Seeds to train together: a range '0-9', a list '0,3,7', or both '0-4,8'."""
    steps: int = 100_000
    """Environment steps per seed (the paper: 3,000,000)."""

    # --- shared hyperparameters (None: the algorithm's own default, listed above) -------------
    warmup: int = 10_000
    """Initial steps with uniform-random actions; learner updates start after them."""
    buffer_size: int = 1_000_000
    """Replay buffer capacity per seed (transitions)."""
    batch_size: Optional[int] = None
    """Minibatch size of each update, drawn uniformly with replacement from the filled buffer (default: the algorithm's)."""
    hidden_sizes: Optional[tuple[int, ...]] = None
    """Hidden layer widths of every actor and critic."""
    lr: Optional[float] = None
    """Adam learning rate of actors, critics (and SAC's temperature)."""
    gamma: Optional[float] = None
    """Discount factor."""
    tau: Optional[float] = None
    """Polyak rate of the target networks."""

    # --- base-algorithm details ---------------------------------------------------------------
    exploration_noise: Optional[float] = None
    """TD3: std of the Gaussian noise added to acting actions."""
    target_noise: Optional[float] = None
    """TD3: std of the target-policy smoothing noise."""
    target_noise_clip: Optional[float] = None
    """TD3: clip of the target-policy smoothing noise."""
    policy_delay: Optional[int] = None
    """TD3: actor and target updates every this many critic updates."""
    init_temperature: Optional[float] = None
    """SAC/REDQ: initial entropy temperature alpha."""
    redq_critics: Optional[int] = None
    """REDQ: ensemble size N."""
    redq_subset: Optional[int] = None
    """REDQ: critics M drawn for the target minimum."""

    # --- comparison algorithms ----------------------------------------------------------------
    oac_beta_ub: Optional[float] = None
    """OAC: optimism beta_UB of the upper bound Q_UB = mean + beta_UB * std of the two critics."""
    oac_delta: Optional[float] = None
    """OAC: the KL radius delta of the exploring action's shift."""
    rnd_coef: Optional[float] = None
    """DERL: weight of the normalised RND bonus in the explore learner's reward."""
    bro_resets: Optional[bool] = None
    """BRO, TOP, BRO-BOXD: re-initialise every network at BRO's scheduled env steps."""

    # --- BOXD ---------------------------------------------------------------------------------
    preset: Preset = "default"
    """BOXD: where --boxd-n and --boxd-k come from when not given: default (n = k = 2) or paper (its Table 2)."""
    boxd_n: Optional[int] = None
    """BOXD: critics n of the explore learner; None: from --preset."""
    boxd_k: Optional[int] = None
    """BOXD: dropout samples k per critic in the explore target; None: from --preset."""
    dropout: Optional[float] = None
    """BOXD: DroQ dropout rate p of the critics."""
    schedule: str = "step"
    """BOXD: annealing of the acting policy: step (Eq. 9), linear, or fixed:<s> (fixed:0 = always explore)."""
    schedule_steps: Optional[int] = None
    """BOXD: the horizon T of the annealing schedule; None: --steps."""
    explore_actor_reduction: Optional[str] = None
    """BOXD: how the explore actor reduces its n critics: base (TD3 first, SAC min, REDQ mean), mean or max."""
    explore_target_reduction: Optional[str] = None
    """BOXD: the explore critics' target over their n critics: max (Eq. 7, the UCB) or mean (no optimism)."""
    boxd_fuse: Fuse = "auto"
    """BOXD: run both learners' updates as one vmapped update (on, off, or auto: on for a GPU where n fits)."""

    # --- evaluation ---------------------------------------------------------------------------
    eval_every: int = 10_000
    """Evaluate (and log) every this many steps; also the length of one compiled chunk."""
    eval_episodes: int = 20
    """Evaluation episodes per seed, deterministic task policy."""
    episode_length: int = 1000
    """Control steps per episode (time limit; DMC uses 1000)."""
    eval_horizon: Optional[int] = None
    """Steps per evaluation episode; None: --episode-length."""

    # --- outputs and resume -------------------------------------------------------------------
    out: str = "runs"
    """Directory under which the run directory is created."""
    name: Optional[str] = None
    """Run directory name under --out; None: <task>_<algo>_<date>-<time>."""
    resume: Optional[str] = None
    """Continue the run in this directory from its latest checkpoint (its config.json is the config)."""
    resume_strict: bool = False
    """With --resume: refuse a checkpoint that fails its integrity check instead of using an older one."""
    checkpoint_every: int = 50_000
    """Checkpoint at the first evaluation at or after every multiple of this many steps, and at the end."""
    checkpoint_minutes: Optional[float] = None
    """Also checkpoint whenever this many minutes passed since the last checkpoint (mid-chunk; e.g. 15 on a CPU)."""
    keep_checkpoints: int = 3
    """Checkpoints kept; older ones are deleted."""
    tensorboard: bool = True
    """Write TensorBoard event files to RUN_DIR/tb (view with: tensorboard --logdir OUT)."""

    # --- numerics and hardware ----------------------------------------------------------------
    matmul_precision: MatmulPrecision = "highest"
    """Matmul precision of every learner and env computation: default, high or highest."""
    nonfinite: NonFinitePolicy = "freeze"
    """On a non-finite value in a seed: freeze (keep its last finite learner, go on) or stop (end the run)."""
    solver: str = "fast"
    """Physics solver: fast (fewer iterations) or faithful (dm_control's own settings)."""
    backend: str = "auto"
    """Physics backend: mjx (JAX on the device), mujoco (MuJoCo C on host threads), or auto (the faster here)."""
    overlap: bool = False
    """Update on the buffer as it stood before this step's transition, so host physics runs during the update."""
    devices: Optional[int] = None
    """Devices to spread the seeds over (None: all); seeds are padded to a multiple of it."""
    compile_cache: bool = True
    """Keep compiled programs in ~/.cache/boxd-mjx/jax, so a second run of a config compiles less."""
    progress: bool = True
    """Show a progress bar."""
    progress_every: int = 1_000
    """At most this many steps between progress-bar updates (results do not depend on it)."""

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
        values = upgrade(data)
        unknown = sorted(set(values) - names)
        if unknown:
            raise ConfigError(f"config has unknown fields {unknown}; known: {sorted(names)}")
        if values.get("hidden_sizes") is not None:
            values["hidden_sizes"] = tuple(values["hidden_sizes"])
        return cls(**values)

    def replace(self, **changes: Any) -> "TrainConfig":
        return dataclasses.replace(self, **changes)


def upgrade(data: dict[str, Any]) -> dict[str, Any]:
    """A config dict (or checkpoint identity) as this version writes it. Older versions wrote
    boxd_fuse as a bool, had no schedule_steps (T was steps), preset (n and k were given) or
    comparison-algorithm settings, and recorded a gating field, which no longer exists."""
    values = {k: v for k, v in data.items() if k not in REMOVED_FIELDS}
    values.setdefault("schedule_steps", None)
    values.setdefault("preset", "default")
    values.setdefault("batch_size", DEFAULT_BATCH_SIZE)  # older runs always ran SPEC's 256
    for name in COMPARISON_FIELDS:  # older runs had none of the comparison algorithms' settings
        values.setdefault(name, None)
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
