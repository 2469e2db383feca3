"""Hyperparameter grids: `--grid lr=1e-4,3e-4 dropout=0.01,0.1 schedule=step,linear,fixed:0.5`.

Each `SETTING=V1,V2,...` names a `TrainConfig` field and its values; the grid is their product, one
run per point, each in its own run directory named by its point (`lr-1e-4_dropout-0.01_schedule-step`).
Any setting may be gridded: points that differ only in hyperparameter leaves, the schedule or the
task (within one domain) are rows of one compiled program, and points that change the program's
shape (network sizes, n, k, the step budget) become groups or programs of their own
(`pack.plan`). Values are read by the field's type; tuples (network sizes) as `256x256`.
"""
from __future__ import annotations

import dataclasses
import itertools
import re
import typing
from typing import Any, Sequence

from boxd_mjx.training.config import ConfigError, TrainConfig

# Settings a grid may not vary: where its runs go and how they start.
NOT_GRIDDED = frozenset({"out", "name", "resume"})


def _field_types() -> dict[str, Any]:
    return typing.get_type_hints(TrainConfig)


def _parse_value(field: str, hint: Any, text: str) -> Any:
    """`text` as a value of a field of type `hint` (Optional, Literal, bool, int, float, str, tuple)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) is typing.Union and type(None) in args:
        if text.lower() == "none":
            return None
        (hint,) = [a for a in args if a is not type(None)]
    origin = typing.get_origin(hint)
    try:
        if origin is typing.Literal or hint is str:
            return text
        if hint is bool:
            if text.lower() not in ("true", "false"):
                raise ValueError("True or False")
            return text.lower() == "true"
        if hint is int:
            return int(text.replace("_", ""))
        if hint is float:
            return float(text)
        if origin is tuple:
            return tuple(int(part) for part in text.lower().split("x"))
    except ValueError:
        pass
    kind = {bool: "True or False", int: "an integer", float: "a number"}.get(hint, "sizes like 256x256")
    raise ConfigError(f"--grid {field}={text}: {text!r} is not {kind}")


def parse(specs: Sequence[str]) -> list[tuple[str, tuple[Any, ...]]]:
    """[(field, values), ...] of `SETTING=V1,V2,...` specs; ConfigError naming a bad one."""
    types, grid, seen = _field_types(), [], set()
    for spec in specs:
        field, sep, values = str(spec).partition("=")
        field = field.strip().removeprefix("--").replace("-", "_")
        if not sep or not values.strip():
            raise ConfigError(f"--grid {spec!r}: write SETTING=VALUE1,VALUE2,... (e.g. lr=1e-4,3e-4)")
        if field not in types or field in NOT_GRIDDED:
            valid = ", ".join(sorted(set(types) - NOT_GRIDDED))
            raise ConfigError(f"--grid {spec!r}: {field!r} is not a setting a grid can vary; settings: {valid}")
        if field in seen:
            raise ConfigError(f"--grid {spec!r}: {field} is given twice; list all its values in one SETTING=...")
        seen.add(field)
        texts = [v.strip() for v in values.split(",")]
        parsed = tuple(_parse_value(field, types[field], t) for t in texts)
        if len(set(map(repr, parsed))) != len(parsed):
            raise ConfigError(f"--grid {spec!r}: a value appears twice")
        grid.append((field, parsed))
    return grid


def label(point: dict[str, Any]) -> str:
    """A point's run-directory name, e.g. 'lr-0.0001_schedule-fixed-0.5'."""
    def text(value):
        if isinstance(value, tuple):
            return "x".join(map(str, value))
        return str(value)

    return "_".join(re.sub(r"[^\w.\-]", "-", f"{field}-{text(value)}") for field, value in point.items())


@dataclasses.dataclass(frozen=True)
class Point:
    label: str
    settings: dict
    config: TrainConfig


def expand(config: TrainConfig, grid: Sequence[tuple[str, tuple[Any, ...]]]) -> list[Point]:
    """`config` at every point of `grid` (their product, in the order given)."""
    fields = [field for field, _ in grid]
    points = []
    for values in itertools.product(*(values for _, values in grid)):
        settings = dict(zip(fields, values))
        points.append(Point(label=label(settings), settings=settings, config=config.replace(**settings)))
    return points
