"""The notebooks run: every code cell of each, in order, in one namespace, on its QUICK settings
(the notebook's own tiny config, chosen by BOXD_NOTEBOOK_QUICK=1), as Colab would run them.

The full run trains twice and benchmarks once (three programs, minutes of compiling on 2 CPU
cores), so it is slow; CI checks that every cell parses and that both of the notebook's configs are
valid, and runs `boxd_mjx.run` and `benchmarks.bench` themselves in test_trainer_e2e and
test_bench_smoke."""
import functools
import json
import pathlib

import numpy as np
import pytest

from boxd_mjx.training import build
from boxd_mjx.training import trainer

NOTEBOOKS = pathlib.Path(__file__).resolve().parents[1] / "notebooks"


def code_cells(path):
    notebook = json.loads(path.read_text())
    assert notebook["nbformat"] == 4 and notebook["cells"], path
    for cell in notebook["cells"]:
        assert cell["cell_type"] in ("markdown", "code") and "source" in cell and "id" in cell
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, "commit notebooks without outputs"
            yield "".join(cell["source"])


def test_every_notebook_is_tested():
    assert sorted(p.name for p in NOTEBOOKS.glob("*.ipynb")) == ["quickstart.ipynb"]


@pytest.mark.parametrize("quick", ["1", "0"], ids=["quick", "full"])
def test_quickstart_cells_parse_and_its_configs_are_valid(tmp_path, monkeypatch, quick):
    monkeypatch.setenv("BOXD_NOTEBOOK_QUICK", quick)
    monkeypatch.setenv("BOXD_NOTEBOOK_OUT", str(tmp_path))
    sources = list(code_cells(NOTEBOOKS / "quickstart.ipynb"))
    for source in sources:
        compile(source, "quickstart.ipynb", "exec")
    namespace: dict = {}
    for source in sources[:2]:  # the set-up and the config, which compile nothing
        exec(compile(source, "quickstart.ipynb", "exec"), namespace)  # noqa: S102 - our own notebook
    assert namespace["QUICK"] == (quick == "1")
    assert namespace["ALGOS"] == ("boxd-td3", "td3")
    for algo in namespace["ALGOS"]:
        build.settle(namespace["base"].replace(algo=algo))  # every check, nothing compiled


@pytest.mark.slow
def test_quickstart_runs_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setenv("BOXD_NOTEBOOK_QUICK", "1")
    monkeypatch.setenv("BOXD_NOTEBOOK_OUT", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    # As the e2e tests do: compile without LLVM optimisation (the programs are the same).
    monkeypatch.setattr(trainer, "make_train", functools.partial(trainer.make_train,
                                                                 compiler_options={"xla_backend_optimization_level": 0}))
    namespace: dict = {}
    for source in code_cells(NOTEBOOKS / "quickstart.ipynb"):
        exec(compile(source, "quickstart.ipynb", "exec"), namespace)  # noqa: S102 - our own notebook

    assert set(namespace["curves"]) == {"boxd-td3", "td3"}
    for steps, mean, std in namespace["curves"].values():
        assert list(steps) == [200, 400] and np.all(np.isfinite(mean)) and np.all(std >= 0)
    for algo, result in namespace["results"].items():
        config = json.loads((pathlib.Path(result.run_dir) / "config.json").read_text())
        assert config["algo"] == algo and config["backend"] == "mujoco"  # auto on the CPU
    assert (tmp_path / "iqm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert np.all((namespace["share"] >= 0) & (namespace["share"] <= 1))
    (row,) = namespace["timing"]["rows"]
    assert "error" not in row and row["iter_ms"] > 0
    assert json.loads((tmp_path / "bench.json").read_text())["rows"][0]["seeds"] == 2


def test_the_papers_protocol_is_given_with_its_preset():
    """Wherever the notebook and the README give the paper's protocol (a 3M-step run), the command
    has --preset paper: BOXD's (n, k) of the paper's Table 2."""
    root = NOTEBOOKS.parent
    notebook = json.loads((NOTEBOOKS / "quickstart.ipynb").read_text())
    lines = [line for cell in notebook["cells"] for line in "".join(cell["source"]).splitlines()]
    readme = (root / "README.md").read_text()
    section = readme[readme.index("## Reproduce the paper"):readme.index("## Outputs")]
    lines += section.replace("\\\n", " ").splitlines()  # a command continued over lines is one
    commands = [line for line in lines if "boxd-" in line and "--steps 3000000" in line]
    assert len(commands) >= 3 and all("--preset paper" in line for line in commands), commands
