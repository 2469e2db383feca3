"""The training command line, `boxd-train` (in a checkout also `python train.py`): one algorithm on one
task for many seeds at once, in one compiled program.

    boxd-train                                      # boxd-td3 on cheetah-run, seeds 0-9
    boxd-train --task hopper-hop --algo boxd-sac --steps 3000000 --preset paper   # the paper's run
    boxd-train --resume runs/cheetah-run_boxd-td3_20261214-101500              # continue a run
    boxd-train --seeds 0-39 --devices 4         # seeds split over 4 GPUs (default: all of them)
    boxd-train --config run.json --seeds 0-4    # settings from a file (JSON or YAML), flags override
    boxd-train --algo sac --print-config        # the settings a run would use, and exit
    boxd-train --help                           # every setting by section, with its valid values

All the work is in `boxd_mjx.training.trainer.run`; this module only turns the command line into a
`boxd_mjx.training.config.TrainConfig` (with tyro) and reports where the outputs went.
Exit codes: 0 done, 2 a bad setting, an unusable run directory, a damaged file of it or a failed
write (a full disk), 3 non-finite (every seed frozen, or --nonfinite stop), 130 / 143 stopped by
SIGINT / SIGTERM (with a checkpoint of the step reached once training has started).
"""
from __future__ import annotations

import dataclasses
import json
import os
import sys
import warnings
from typing import Any, Literal, Optional, Sequence, Union, get_args, get_origin

PAPER_COMMAND = "boxd-train --task TASK --algo ALGO --seeds 0-9 --steps 3000000 --preset paper"

DESCRIPTION = (
    "Train one algorithm on one task for many seeds at once, in one compiled program.\n\n"
    f"The paper's protocol: {PAPER_COMMAND} (10,000 random steps, evaluation every 10,000 steps with 20 "
    "episodes, IQM over seeds). A run writes OUT/NAME/: config.json, eval.csv, train.csv, summary.json, "
    "curve.png, tb/, checkpoints/ and policy/."
)

# Metavars clearer than the type's own (--schedule's lists the schedules' names).
METAVARS = {"seeds": "SEEDS", "hidden_sizes": "INT [INT ...]", "out": "DIR", "name": "NAME", "resume": "RUN_DIR"}


def _field_help(cls: type) -> dict[str, str]:
    """Each field's help: the string under it in the class body (what tyro itself reads)."""
    import ast
    import inspect
    import textwrap

    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    return {node.target.id: " ".join(after.value.value.split()) for node, after in zip(body, body[1:])
            if isinstance(node, ast.AnnAssign) and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)}


def _metavar(hint: Any) -> str:
    """The metavar of an Optional field's value type. None, its default, is left out of it (the
    parser still accepts it)."""
    if get_origin(hint) is Literal:
        return "{" + ",".join(str(v) for v in get_args(hint)) + "}"
    return {bool: "{True,False}", int: "INT", float: "FLOAT", str: "STR"}.get(hint, "VALUE")


def _command(default):
    """The command line's dataclass for `default` (a TrainConfig): one nested section per
    `config.GROUPS` entry, whose flags keep their flat names (--task, not --run.task), and the
    --config and --print-config flags. Each flag's default is `default`'s value."""
    import typing

    import tyro

    from boxd_mjx.training.config import GROUPS, TrainConfig
    from boxd_mjx.agents.names import SCHEDULES

    metavars = {**METAVARS, "schedule": "{" + ",".join(SCHEDULES) + "}"}
    hints = typing.get_type_hints(TrainConfig)
    helps = _field_help(TrainConfig)
    grouped = [name for _, names in GROUPS.values() for name in names]
    if sorted(grouped) != sorted(hints):  # a new field must be given a section of --help
        raise RuntimeError(f"config.GROUPS must hold every TrainConfig field once: {sorted(set(hints) ^ set(grouped))}")
    sections = []
    for title, (about, names) in GROUPS.items():
        fields = []
        for name in names:
            text, _, meaning = helps[name].partition(" (default: ")
            value, hint = getattr(default, name), hints[name]
            options = {"help": text}
            if value is None and meaning:  # say what None means, once
                options["help_behavior_hint"] = f"(default: {meaning}"
            if name in metavars:
                options["metavar"] = metavars[name]
            elif get_origin(hint) is Union and type(None) in get_args(hint):
                options["metavar"] = _metavar(next(a for a in get_args(hint) if a is not type(None)))
            fields.append((name, typing.Annotated[hint, tyro.conf.arg(**options)], dataclasses.field(default=value)))
        section = dataclasses.make_dataclass(title.title().replace(" ", ""), fields, frozen=True)
        sections.append((title.replace(" ", "_"), typing.Annotated[section, tyro.conf.OmitArgPrefixes,
                                                                  tyro.conf.arg(name=title, help=about)],
                         dataclasses.field(default=section())))
    extra = [
        ("config", typing.Annotated[Optional[str], tyro.conf.arg(
            metavar="FILE", help_behavior_hint="",
            help="Take settings from this JSON or YAML file (any run's config.json is one); flags beside it "
                 "override it.")], dataclasses.field(default=None)),
        ("print_config", typing.Annotated[bool, tyro.conf.FlagCreatePairsOff, tyro.conf.arg(
            help_behavior_hint="",
            help="Print the settings this command settles to and exit: every algorithm default and auto filled in; "
                 "null where a setting does not apply to this algorithm, is off, or follows another "
                 "(schedule_steps: --steps; eval_horizon: --episode-length; name: TASK_ALGO_DATE-TIME).")],
         dataclasses.field(default=False)),
        ("grid", typing.Annotated[tuple[str, ...], tyro.conf.arg(
            metavar="SETTING=V1,V2", help_behavior_hint="",
            help="A run per point of the product of these settings' values, e.g. --grid lr=1e-4,3e-4 "
                 "schedule=step,linear: each in OUT/NAME/<point>/, packed into as few compiled programs as "
                 "they allow. The same command again resumes the unfinished points.")],
         dataclasses.field(default=())),
    ]
    return dataclasses.make_dataclass("TrainCommand", extra + sections, frozen=True)


def _flag_value(argv: Sequence[str], flag: str) -> Optional[str]:
    """The value of `flag` in argv, if any (read before tyro, to take a config's values as defaults)."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith(flag + "="):
            return arg.split("=", 1)[1]
    return None


def load_config_file(path: str):
    """A TrainConfig from a JSON or YAML file of TrainConfig fields (any run's config.json is one).
    Fields it leaves out keep their defaults. A config file starts a new run: `resume` is dropped, and
    so is the `name` of the run whose config.json it is (that directory is taken); its `out` is kept,
    so the new run sits beside the one it came from (`--out` and `--name` choose otherwise)."""
    from boxd_mjx.training.config import ConfigError, TrainConfig

    try:
        with open(path) as f:
            text = f.read()
    except OSError as error:
        raise ConfigError(f"--config {path!r}: cannot read it ({error.strerror})") from None
    try:
        if path.endswith((".yaml", ".yml")):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as error:  # the parsers' own error types differ
        raise ConfigError(f"--config {path!r}: not valid {'YAML' if path.endswith(('.yaml', '.yml')) else 'JSON'} "
                          f"({error})") from None
    if not isinstance(data, dict):
        raise ConfigError(f"--config {path!r}: must hold a mapping of settings, e.g. {{\"task\": \"hopper-hop\"}}")
    data.pop("resume", None)
    if data.get("name") is not None and data["name"] == os.path.basename(os.path.dirname(os.path.abspath(path))):
        data.pop("name")  # the config.json of the run named so
    try:
        return TrainConfig.from_dict(data)
    except ConfigError as error:
        raise ConfigError(f"--config {path!r}: {error}", field=error.field) from None


def parse_args(argv: Optional[Sequence[str]] = None):
    """The TrainConfig a command line gives: its flags over --config FILE's settings, or over the
    defaults. With --resume RUN_DIR, the flags it names (`given_flags`) are what the run may change;
    the run's own config.json supplies the rest when the config is settled (`resume.settle`)."""
    return parse_command(argv)[0]


def parse_command(argv: Optional[Sequence[str]] = None):
    """(the TrainConfig a command line gives, as `parse_args`; its --grid specs)."""
    import tyro

    from boxd_mjx.training.config import ConfigError, TrainConfig

    argv = list(sys.argv[1:] if argv is None else argv)
    default = TrainConfig()
    config_file = _flag_value(argv, "--config")
    if config_file is not None and _flag_value(argv, "--resume") is not None:
        raise ConfigError("--config with --resume: a resume takes its run's own config.json; give only the "
                          "flags that change how it runs")
    if config_file is not None:  # the file's values become the defaults; flags still override them
        default = load_config_file(config_file)
    with warnings.catch_warnings():  # a file's value outside a setting's choices is named when the config settles
        warnings.filterwarnings("ignore", message="The field `", category=UserWarning)
        command = tyro.cli(_command(default), args=argv, description=DESCRIPTION,
                           prog=os.path.basename(sys.argv[0]))  # boxd-train, or train.py in a checkout
    values = {}
    for field in dataclasses.fields(command):  # the sections' values, flat again (--config is read above)
        section = getattr(command, field.name)
        if dataclasses.is_dataclass(section):
            values.update({f.name: getattr(section, f.name) for f in dataclasses.fields(section)})
    if command.grid and values.get("resume") is not None:
        raise ConfigError("--grid with --resume: run the grid's own command again to continue its points")
    return TrainConfig(**values), tuple(command.grid)


def given_flags(argv: Sequence[str]) -> frozenset[str]:
    """The settings a command line names (--steps 5, --steps=5, --no-progress): a flag's name is
    its setting's."""
    from boxd_mjx.training.config import TrainConfig

    fields = {field.name for field in dataclasses.fields(TrainConfig)}
    named = set()
    for arg in argv:
        if arg.startswith("--"):
            name = arg[2:].split("=", 1)[0].replace("-", "_")
            named.add(name[3:] if name.startswith("no_") and name[3:] in fields else name)
    return frozenset(named & fields)


def settled_config(argv: Sequence[str]):
    """The settled config a command line runs: a new run's, or with --resume the run's own with the
    flags it names (what --print-config prints)."""
    from boxd_mjx.training import build, resume

    config = parse_args(argv)
    return build.settle(config) if config.resume is None else resume.settle(config, given_flags(argv))


COMPILE_CACHE_DIR = os.path.expanduser("~/.cache/boxd-mjx/jax")


def enable_compile_cache(directory: str = COMPILE_CACHE_DIR) -> None:
    """JAX's persistent compilation cache in `directory` (programs that call back to host physics
    are compiled every time: JAX does not cache them)."""
    import jax

    if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):  # a cache the user chose wins
        jax.config.update("jax_compilation_cache_dir", directory)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def every_seed_frozen(summary: dict) -> bool:
    """True when every seed of a finished run went non-finite: nothing learned, so exit 3."""
    failed = summary.get("failed_seeds") or {}
    return bool(failed) and {str(s) for s in summary["seeds"]} <= set(failed)


def main(argv: Optional[Sequence[str]] = None) -> int:
    # Training renders nothing: without this, dm_control tries GLFW and warns that no display exists.
    os.environ.setdefault("MUJOCO_GL", "disabled")
    from boxd_mjx.training import pacing  # plain Python

    # From the start, SIGINT and SIGTERM ask for a stop (the run then takes them over): a message and
    # an exit code, never a traceback or a silent kill.
    stop = pacing.StopSignals(waiting_for="set-up, before training starts", exit_at_once=True)
    stop.on_stop_now = pacing.stopped_at_once_before_the_run
    try:
        return _main(argv, stop)
    except pacing.Interrupted as stopped:
        return report_failure(stopped)
    finally:
        stop.restore()


def refusals() -> tuple[type[BaseException], ...]:
    """What a command reports in one line with exit code 2: bad input, a run directory that is
    damaged, busy, linked or unwritable, a full disk, buffers that do not fit."""
    from boxd_mjx.training import checkpoint, config, files, rundir

    return (config.ConfigError, checkpoint.CheckpointError, rundir.RunLockedError, rundir.UnsafePathError,
            rundir.RunDirError, files.RunFileError, files.WriteError, MemoryError)


def failures() -> tuple[type[BaseException], ...]:
    """What ends a training command with one message and `report_failure`'s exit code: a refusal,
    non-finite values, a stop."""
    from boxd_mjx.training import pacing, trainer

    return (*refusals(), trainer.NonFiniteError, pacing.Interrupted)


def report_failure(error: BaseException, after_stop: str = "") -> int:
    """Prints `error` (one of `failures()`) on stderr and returns the exit code docs/cli.md gives it:
    2 for a refusal, 3 for non-finite values, the stop's own (130 / 143) with `after_stop` added."""
    from boxd_mjx.training import pacing

    if isinstance(error, pacing.Interrupted):
        print(f"\n{error}{after_stop}", file=sys.stderr)
        return error.exit_code
    from boxd_mjx.training import trainer

    print(f"error: {error}", file=sys.stderr)
    return 3 if isinstance(error, trainer.NonFiniteError) else 2


def _main(argv: Optional[Sequence[str]], stop) -> int:
    from boxd_mjx.training import config  # plain data: --help and a bad flag load nothing heavy

    argv = list(sys.argv[1:] if argv is None else argv)
    removed = config.removed_flag(argv)
    if removed:
        print(f"error: {removed}", file=sys.stderr)
        return 2
    try:
        cfg, grid = parse_command(argv)
    except config.ConfigError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if grid and "--print-config" not in argv:
        return train_grid(cfg, grid)
    from boxd_mjx.training import pacing, trainer

    try:
        if "--print-config" in argv:
            print(json.dumps(settled_config(argv).to_dict(), indent=2, sort_keys=True))
            return 0
        if cfg.compile_cache:
            enable_compile_cache()
        if stop.requested:
            print(f"\nstopped by {stop.name} before the run started: nothing was written", file=sys.stderr)
            return 128 + stop.signum
        try:
            result = trainer.run(cfg, given=given_flags(argv) if cfg.resume is not None else None)
        finally:  # the run has said what it kept: one more signal just ends the process
            stop.on_stop_now = pacing.stopped_at_once
    except failures() as error:
        return report_failure(error)
    if every_seed_frozen(result.summary):
        print(f"error: every seed went non-finite and was frozen ({result.summary['failed_seeds']}); the run's "
              f"outputs are in {os.path.abspath(result.run_dir)}", file=sys.stderr)
        return 3
    final, settled = result.summary["final"], result.summary.get("config", {})
    iqm = "n/a" if final["iqm"] is None else f"{final['iqm']:.1f} +- {final['iqm_std']:.1f}"
    print(f"final eval IQM over {len(result.summary['seeds'])} seeds at step {final['step']:,}: {iqm}")
    print(f"outputs: {os.path.abspath(result.run_dir)}")
    for name in ("config.json", "eval.csv", "train.csv", "summary.json", "curve.png", "policy/", "checkpoints/",
                 *(["tb/"] if settled.get("tensorboard") else []), *(["wandb/"] if settled.get("wandb") else [])):
        print(f"  {name}")
    if result.summary.get("status") != "finished":
        print(f"resume with: boxd-train --resume {result.run_dir}")
    return 0


def train_grid(cfg, grid: Sequence[str]) -> int:
    """--grid: every point a run in OUT/NAME/<point>/, the points packed into programs and trained
    one program after another in this process; unfinished points of an earlier call resume."""
    from boxd_mjx.tools import experiment
    from boxd_mjx.training import files, trainer

    out = os.path.join(cfg.out, cfg.name or f"{cfg.task}_{cfg.algo}_grid")
    try:
        files.make_dir(out, link_ok=True)
        runs = experiment.grid_runs(cfg.replace(out=out), grid)
        for run in runs:
            if run.state == "finished":
                print(f"{run.name}: finished already, skipped")
        programs = experiment.plan_programs(runs, pack=True)
        if cfg.compile_cache:
            enable_compile_cache()
        for runs_of_program in programs:
            names = ", ".join(run.name for run in runs_of_program)
            print(f"training {len(runs_of_program)} grid point{'s' if len(runs_of_program) != 1 else ''} in one "
                  f"program: {names}")
            configs = [run.config for run in runs_of_program]
            results = trainer.run_pack(configs) if len(configs) > 1 else [trainer.run(configs[0])]
            for run, result in zip(runs_of_program, results):
                final = result.summary["final"]
                iqm = "n/a" if final["iqm"] is None else f"{final['iqm']:.1f} +- {final['iqm_std']:.1f}"
                print(f"{run.name}: final eval IQM {iqm} at step {final['step']:,}")
    except failures() as error:
        return report_failure(error, after_stop="; the same command again continues every point")
    except OSError as error:
        print(f"error: --out {cfg.out!r}: {error.strerror or error}", file=sys.stderr)
        return 2
    print(f"outputs: {os.path.abspath(out)}/<point>/ (config.json, eval.csv, train.csv, summary.json, policy/, ...)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
