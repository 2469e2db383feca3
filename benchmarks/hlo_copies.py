"""Copies in the trainer's compiled chunk, with and without overlap: how many `copy` ops, how many
bytes, and which computations hold the most (a conditional's branches are named true/false).

A copy in the loop body runs every step; on the GPU each is a device copy. This compiles for the
local backend, so on the CPU its HLO is a proxy for the GPU's: fusion differs, conditionals and
their copies do not.

    python benchmarks/hlo_copies.py --task cheetah-run --seeds 0-9 --out benchmarks/results/<file>.json
"""
from __future__ import annotations

import argparse
import collections
import json
import re

import jax
import jax.numpy as jnp

from boxd_mjx.training import program as program_lib
from boxd_mjx.training.config import TrainConfig

_BYTES = {"f32": 4, "s32": 4, "u32": 4, "pred": 1, "f64": 8, "s64": 8, "u8": 1, "bf16": 2}
_HEADER = re.compile(r"^(?:ENTRY )?%?([\w.\-]+) .*\{\s*$")
_COPY = re.compile(r"\s*(?:ROOT )?%?[\w.\-]+ = (\w+)\[([\d,]*)\][^ ]* copy\(")
_BRANCHES = re.compile(r"branch_computations=\{%([\w.\-]+), %([\w.\-]+)\}")


def copies(hlo: str, top: int = 6) -> dict:
    computation, nbytes, count, branch = None, collections.Counter(), collections.Counter(), {}
    for line in hlo.splitlines():
        header = _HEADER.match(line)
        if header and "=" not in line.split("(")[0]:
            computation = header.group(1)
        if " conditional(" in line and (m := _BRANCHES.search(line)):
            branch[m.group(1)], branch[m.group(2)] = "false", "true"  # lax.cond: (false, true)
        if m := _COPY.match(line):
            size = 1
            for dim in filter(None, m.group(2).split(",")):
                size *= int(dim)
            nbytes[computation] += size * _BYTES.get(m.group(1), 4)
            count[computation] += 1
    return {
        "conditionals": hlo.count(" conditional("),
        "copies": sum(count.values()),
        "copy_bytes": sum(nbytes.values()),
        "top": [{"computation": c, "bytes": b, "copies": count[c], "cond_branch": branch.get(c)}
                for c, b in nbytes.most_common(top)],
    }


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="cheetah-run")
    p.add_argument("--algo", default="boxd-td3")
    p.add_argument("--seeds", default="0-9")
    p.add_argument("--backend", default="mujoco")
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    result = {"device": str(jax.devices()[0]), "jax": jax.__version__, "args": vars(args), "overlap": {}}
    for overlap in (False, True):
        config = TrainConfig(task=args.task, algo=args.algo, seeds=args.seeds, steps=10**7, warmup=0,
                             buffer_size=args.buffer_size, backend=args.backend, progress=False, overlap=overlap)
        program = program_lib.make_train(config)
        hlo = program.run_chunk.lower(program.abstract_state(), jax.ShapeDtypeStruct((), jnp.int32)).compile().as_text()
        result["overlap"][str(overlap).lower()] = row = copies(hlo)
        print(f"overlap {'on ' if overlap else 'off'} conditionals {row['conditionals']}, copies {row['copies']}, "
              f"{row['copy_bytes'] / 2**20:.1f} MiB; largest: " +
              "; ".join(f"{t['computation']} ({t['cond_branch'] or 'body'}) {t['bytes'] / 2**20:.1f} MiB in {t['copies']}"
                        for t in row["top"][:3]), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
