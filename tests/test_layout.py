"""The package's layout: its floors (tools on training, training on agents), no import of the checkout's
train.py, and the console scripts pyproject.toml installs, each resolving to a main that answers --help."""
import ast
import importlib
import os
import pathlib
import subprocess
import sys
import tomllib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
# What each part of the library may import of the project: a floor stands on the floors below it.
FLOORS = {"agents": {"agents"}, "training": {"agents", "training", "envs"},
          "tools": {"agents", "training", "tools", "envs"}}


def project_imports(path: pathlib.Path) -> set[str]:
    """The project modules a file imports anywhere in it (function-level imports included)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found |= {f"{node.module}.{alias.name}" for alias in node.names} | {node.module}
    return {name for name in found if name.split(".")[0] in ("boxd_mjx", "envs", "train")}


def test_each_floor_imports_only_the_floors_below_it():
    for part, allowed in FLOORS.items():
        for path in sorted((ROOT / "boxd_mjx" / part).glob("*.py")):
            for name in project_imports(path):
                top = name.split(".")
                where = "envs" if top[0] == "envs" else top[1] if len(top) > 1 else "boxd_mjx"
                assert where in allowed, f"{path.relative_to(ROOT)} imports {name}, above its floor"
    for path in sorted((ROOT / "envs").glob("*.py")):  # the env ports stand alone
        assert not {n for n in project_imports(path) if not n.startswith("envs")}, path


def test_the_library_never_imports_the_checkout_script():
    for path in sorted((ROOT / "boxd_mjx").rglob("*.py")):
        assert "train" not in project_imports(path), path
    assert (ROOT / "train.py").read_text().count("\n") < 12  # a few lines calling the package's command line


def test_every_tool_has_a_console_script():
    assert SCRIPTS == {name: f"boxd_mjx.tools.{module}:main" for name, module in (
        ("boxd-train", "train"), ("boxd-experiment", "experiment"), ("boxd-rescore", "rescore"),
        ("boxd-render", "render"), ("boxd-plot", "plot"))}


@pytest.mark.parametrize("script", sorted(SCRIPTS))
def test_a_console_script_resolves_and_answers_help(script):
    """As the installed wrapper calls it: `sys.exit(main())` with the script's name as argv[0]."""
    module, function = SCRIPTS[script].split(":")
    assert callable(getattr(importlib.import_module(module), function))
    code = f"import sys; sys.argv = [{script!r}, '--help']; from {module} import {function}; sys.exit({function}())"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         env={**os.environ, "COLUMNS": "120"})
    assert out.returncode == 0, out.stderr
    assert f"usage: {script}" in out.stdout, out.stdout[:300]
