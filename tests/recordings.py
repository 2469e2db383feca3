"""Comparing a run with a recording made on another machine.

A recording's bits belong to the CPU that made it: XLA:CPU hands the networks' matmuls to oneDNN,
which picks its kernel from the CPU at run time, so another CPU rounds them differently (the results
fixture's docstring, tests/results_fixture.py, has the evidence). So a recording holds the arrays
themselves, beside their hashes and a description of the machine, and a run is compared with it:

- integer, boolean and key leaves exactly, and the learners' hyperparameter leaves (set from the
  config, not computed, so the same bits on any CPU);
- each float leaf to LEAF_RTOL: max |got - recorded| <= LEAF_RTOL * max |recorded|;
- eval.csv: the same rows, steps and seeds exactly, each return to EVAL_RTOL * max(|recorded|, 1).

Bitwise comparisons stay where both sides run on one machine (resume against uninterrupted, fused
against unfused, ...); they are in the tests that make both sides.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import os
import platform
import re

import numpy as np

# The largest difference measured between CPUs, over every float leaf of the four fixture runs
# (160 steps, 100 updates), was 3.3e-7 of a leaf's largest value between oneDNN's AVX-512 and AVX2
# kernels, and 4.8e-6 with oneDNN and XLA's own code forced to SSE (no FMA): other CPUs emulated as
# tests/results_fixture.py says. 1e-4 is 20x the worst; SAC's tau changed by 1 % moves the target
# critic by 8.6e-3.
LEAF_RTOL = 1e-4
# Evaluation returns differed between those CPUs by at most 2 float32 ulps (1.5e-7 relative); SAC's
# learning rate changed by 0.1 % moves one by 5.3e-5.
EVAL_RTOL = 1e-5

# Environment variables that choose the matmul kernels (oneDNN's ISA, or Eigen's own kernel).
KERNEL_ENV = ("ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA", "TENSORFLOW_USE_CUSTOM_CONTRACTION_KERNEL")
# CPU features that decide the kernels: x86 vector extensions, ARM's NEON, SVE and SME.
SIMD = re.compile(r"sse4_2|avx\w*|fma|amx\w*|asimd\w*|sve\w*|sme(?!p$)\w*|i8mm|bf16")


def _cpuinfo() -> dict[str, str]:
    """The first processor's fields of /proc/cpuinfo (empty where there is none)."""
    fields = {}
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if not line.strip():
                    break
                name, _, value = line.partition(":")
                fields[name.strip()] = value.strip()
    except OSError:
        pass
    return fields


def machine() -> dict:
    """What decides this machine's rounding: architecture, CPU model and SIMD features, jax and
    jaxlib, and any kernel-choosing environment variable or XLA flag that is set."""
    import jax
    import jaxlib

    import xla_codegen

    info = _cpuinfo()
    model = info.get("model name") or " ".join(
        f"{key} {info[key]}" for key in ("CPU implementer", "CPU part") if key in info) or platform.processor()
    features = (info.get("flags") or info.get("Features") or "").split()
    xla_flags = [flag for flag in os.environ.get("XLA_FLAGS", "").split() if xla_codegen.FLAG not in flag]
    described = {"arch": platform.machine(), "cpu": model or "unknown",
                 "simd": sorted(flag for flag in set(features) if SIMD.fullmatch(flag)),
                 "jax": jax.__version__, "jaxlib": jaxlib.__version__}
    described.update({name: os.environ[name] for name in KERNEL_ENV if name in os.environ})
    if xla_flags:
        described["XLA_FLAGS"] = " ".join(xla_flags)
    return described


def describe(described: dict) -> str:
    extra = ", ".join(f"{key}={value}" for key, value in described.items()
                      if key not in ("arch", "cpu", "simd", "jax", "jaxlib"))
    return (f"{described['arch']}, {described['cpu']}, SIMD {' '.join(described['simd']) or '-'}, "
            f"jax {described['jax']} / jaxlib {described['jaxlib']}" + (f", {extra}" if extra else ""))


def flatten(tree, prefix: str = "") -> dict[str, np.ndarray]:
    """prefix + keypath -> the leaf as a host array."""
    import jax

    flat, _ = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))
    return {prefix + jax.tree_util.keystr(path): np.asarray(x) for path, x in flat}


def hashes(arrays: dict[str, np.ndarray]) -> dict[str, str]:
    from boxd_mjx.training.checkpoint import array_hash

    return {name: array_hash(x) for name, x in arrays.items()}


def save_arrays(path: str, arrays: dict[str, np.ndarray]) -> None:
    np.savez_compressed(path, **arrays)


def load_arrays(path: str, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays of `path` whose names start with `prefix`, the prefix taken off."""
    with np.load(path) as f:
        return {name[len(prefix):]: f[name] for name in f.files if name.startswith(prefix)}


def is_setting(name: str) -> bool:
    """A learner's hyperparameter leaf (`...config.hparams...`)."""
    return ".config.hparams." in name


@dataclasses.dataclass
class Comparison:
    problems: list[str]
    leaves: int = 0
    bitwise: int = 0  # leaves bitwise equal to the recording
    largest: float = 0.0  # the largest relative difference of a float leaf, within tolerance or not
    largest_at: str = ""


def compare_leaves(got: dict[str, np.ndarray], want: dict[str, np.ndarray], rtol: float = LEAF_RTOL) -> Comparison:
    """Every recorded leaf against the run's (see the module docstring for the rule)."""
    result = Comparison([f"{name}: missing from the run" for name in sorted(set(want) - set(got))]
                        + [f"{name}: not in the recording" for name in sorted(set(got) - set(want))])
    beyond = []  # (relative difference, problem) of the float leaves beyond the tolerance
    for name in sorted(set(want) & set(got)):
        a, b = np.asarray(got[name]), np.asarray(want[name])
        result.leaves += 1
        if a.dtype != b.dtype or a.shape != b.shape:
            result.problems.append(f"{name}: {a.dtype}{list(a.shape)} in the run, {b.dtype}{list(b.shape)} recorded")
            continue
        if np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"):
            result.bitwise += 1
            continue
        if a.dtype.kind not in "fc" or is_setting(name):
            result.problems.append(f"{name}: {int(np.sum(a != b))} of {a.size} values differ (compared exactly)")
            continue
        scale = float(np.max(np.abs(b)))
        difference = float(np.max(np.abs(a.astype(np.float64) - b.astype(np.float64))))
        relative = difference / scale if scale > 0 and np.isfinite(difference) else float("inf")  # NaN: inf
        if relative > result.largest:
            result.largest, result.largest_at = relative, name
        if relative > rtol:
            beyond.append((relative, f"{name}: max |difference| {difference:.2e} = {relative:.1e} of the leaf's "
                                     f"largest |value| {scale:.2e} (tolerance {rtol:.0e})"))
    result.problems += [problem for _, problem in sorted(beyond, key=lambda item: -item[0])]  # largest first
    return result


def _rows(text: str) -> list[dict]:
    return list(csv.DictReader(io.StringIO(text)))


def compare_eval_csv(got: str, want: str, rtol: float = EVAL_RTOL) -> list[str]:
    """eval.csv against the recorded one: the same columns and rows, every column but `return`
    exactly, each return to rtol * max(|recorded|, 1)."""
    got_rows, want_rows = _rows(got), _rows(want)
    if got.splitlines()[:1] != want.splitlines()[:1] or len(got_rows) != len(want_rows):
        return [f"eval.csv has {len(got_rows)} rows with columns {got.splitlines()[:1]}; "
                f"recorded: {len(want_rows)} rows with columns {want.splitlines()[:1]}"]
    problems = []
    for number, (g, w) in enumerate(zip(got_rows, want_rows), start=2):
        exact = {k: v for k, v in w.items() if k != "return"}
        if {k: g[k] for k in exact} != exact:
            problems.append(f"eval.csv line {number}: {g} against recorded {w}")
        elif abs(float(g["return"]) - float(w["return"])) > rtol * max(abs(float(w["return"])), 1.0):
            problems.append(f"eval.csv line {number} (step {w['step']}, seed {w['seed']}): return {g['return']}, "
                            f"recorded {w['return']} (tolerance {rtol:.0e} relative)")
    return problems


def message(what: str, problems: list[str], comparison: Comparison | None, recorded_on: dict) -> str:
    """The failure message: what differs, by how much, and both machines."""
    here = machine()
    lines = [f"{what} differs from its recording beyond the tolerance:"] + [f"  {p}" for p in problems[:12]]
    if len(problems) > 12:
        lines.append(f"  ... and {len(problems) - 12} more")
    if comparison is not None:
        lines.append(f"  ({comparison.bitwise} of {comparison.leaves} leaves bitwise equal; the largest relative "
                     f"difference {comparison.largest:.1e}, at {comparison.largest_at or '-'})")
    differing = sorted(key for key in set(here) | set(recorded_on) if here.get(key) != recorded_on.get(key))
    lines += [f"recorded on:  {describe(recorded_on)}", f"this machine: {describe(here)}",
              "this machine is described as the recording's, so it should have given the recorded bits"
              if not differing else f"this machine differs from the recording's ({', '.join(differing)}): its matmuls"
              f" may round differently, but measured differences between CPUs stay far below the tolerance"]
    return "\n".join(lines)
