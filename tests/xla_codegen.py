"""How the test session's XLA:CPU generates code.

The suite compiles hundreds of small programs, and compiling is most of its time. Without XLA:CPU's
fusion emitters it takes about a third less, so conftest turns them off for the session through
XLA_FLAGS (`compile_faster`). The programs compute the same math, rounded differently in places. A
test that compares bits with a recording, or across two different programs, compiles as train.py
does: it adds `as_train_py()` to its compiler options. Imports nothing heavy: conftest calls it
before jax starts.
"""
from __future__ import annotations

import os
import subprocess
import sys

FLAG = "xla_cpu_use_fusion_emitters"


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
