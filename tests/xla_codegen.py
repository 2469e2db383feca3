"""How the test session's XLA:CPU generates code.

The suite compiles hundreds of small programs, and compiling is most of its time. Without XLA:CPU's
fusion emitters it takes about a third less, so conftest turns them off for the session through
XLA_FLAGS (`compile_faster`). The programs compute the same math, rounded differently in places. A
test that compares with a recording, or bits across two different programs, compiles as train.py
does: it adds `as_train_py()` to its compiler options. Imports nothing heavy: conftest calls it
before jax starts.
"""
from __future__ import annotations

import os
import subprocess
import sys

FLAG = "xla_cpu_use_fusion_emitters"

# Every test program is compiled without LLVM optimisation: on the CPU this roughly halves the compile
# time of an MJX step and does not slow the short runs the tests make.
JIT_OPTIONS = {"xla_backend_optimization_level": 0}


def compile_faster() -> None:
    """Add `--FLAG=false` to XLA_FLAGS where this jaxlib knows the flag (an unknown flag would abort
    the process: a subprocess tries it first). xdist workers inherit the environment."""
    flags = os.environ.get("XLA_FLAGS", "")
    if FLAG in flags:
        return
    flags = f"{flags} --{FLAG}=false".strip()
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0)"],
                           env={**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}, capture_output=True)
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = flags


def as_train_py() -> dict:
    """Compiler options that turn the emitters back on where the session turned them off."""
    return {FLAG: True} if f"--{FLAG}=false" in os.environ.get("XLA_FLAGS", "") else {}


def jit_options(as_train_py_codegen: bool = False) -> dict:
    """The tests' compiler options; with `as_train_py_codegen`, with the emitters as train.py has them."""
    return {**JIT_OPTIONS, **(as_train_py() if as_train_py_codegen else {})}
