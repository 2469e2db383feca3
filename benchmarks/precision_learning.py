"""Does a lower matmul precision learn the same? The learning-equivalence check for `--matmul-precision`.

    python -m benchmarks.precision_learning runs/prec/highest runs/prec/high

Each argument is a directory of runs (an experiment's output, or run directories); runs are matched
by (task, algo). The first is the reference: every run there must have trained at `highest`
(true float32) and every run of the second at another precision. At each evaluation step both
have, the candidate's IQM over seeds must lie within the reference's IQM-std of the reference's
IQM (the paper's shaded band). The verdict, per (task, algo) and in all, is printed as a table and
written as JSON (`--out`); the exit code is 0 when every step is within, 1 otherwise, 2 for bad
input.

Two sets of 10 seeds from one distribution often differ by more than that band, so the tool also
gives the criterion's noise floor: under the hypothesis that precision changes nothing, a seed's two
runs are exchangeable, and swapping them seed by seed (all 2^n swaps up to 12 seeds, else 4,096 drawn)
gives how many steps fall outside by chance. The p-value is the share of swaps with at least as many
steps outside as observed; the share with none outside is the chance that a candidate learning
exactly as the reference does would pass.

It needs the runs' eval.csv and config.json only, so it also reads runs copied back from a GPU
machine. Training the runs on a GPU: `PARTS=precision bash benchmarks/gpu_targets.sh`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Sequence

import numpy as np

from boxd_mjx.tools import plot
from boxd_mjx.training import files
from boxd_mjx.training.scoring import iqm, iqm_std


class InputError(ValueError):
    """The run directories cannot be compared (named in the message)."""


def _precisions(entry: dict) -> set[str]:
    return {str(files.read_json(os.path.join(d, "config.json"), "restore it")["matmul_precision"])
            for d in entry["dirs"]}


EXACT_SWAP_SEEDS = 12  # up to 2^12 swap patterns are enumerated; more seeds draw SAMPLED_SWAPS of them
SAMPLED_SWAPS = 4096


def _outside(reference: np.ndarray, candidate: np.ndarray) -> int:
    """Steps ([steps, seeds] each) at which the candidate's IQM is outside the reference's IQM-std."""
    return sum(abs(iqm(c) - iqm(r)) > iqm_std(r) for r, c in zip(reference, candidate))


def swap_null(reference: np.ndarray, candidate: np.ndarray) -> dict:
    """The paired label-swap distribution of the steps-outside count, for [steps, seeds] scores."""
    seeds = reference.shape[1]
    if seeds <= EXACT_SWAP_SEEDS:
        masks = (np.arange(2 ** seeds)[:, None] >> np.arange(seeds)) & 1
    else:
        masks = np.random.default_rng(0).integers(0, 2, (SAMPLED_SWAPS, seeds))
    observed = _outside(reference, candidate)
    counts = np.array([_outside(np.where(m, candidate, reference), np.where(m, reference, candidate))
                       for m in masks.astype(bool)])
    return {"observed_outside": int(observed), "null_mean_outside": float(counts.mean()),
            "p_value": float((counts >= observed).mean()), "chance_within": float((counts == 0).mean()),
            "swaps": len(masks), "exact": seeds <= EXACT_SWAP_SEEDS}


def compare(reference_dir: str, candidate_dir: str) -> dict:
    """Per (task, algo) and step: both IQMs, the reference's IQM-std and whether the candidate is within."""
    try:
        reference, candidate = plot.load_runs([reference_dir]), plot.load_runs([candidate_dir])
    except plot.PlotError as error:
        raise InputError(str(error)) from None
    pairs = sorted(set(reference) & set(candidate))
    if not pairs:
        raise InputError(f"no (task, algo) in both: {sorted(reference)} against {sorted(candidate)}")
    ref_curves, cand_curves = plot.task_curves(reference), plot.task_curves(candidate)
    out = {"reference": reference_dir, "candidate": candidate_dir, "pairs": [], "within": True}
    for task, algo in pairs:
        ref_prec, cand_prec = _precisions(reference[(task, algo)]), _precisions(candidate[(task, algo)])
        if ref_prec != {"highest"}:
            raise InputError(f"{task} {algo}: the reference runs trained at {sorted(ref_prec)}, not 'highest'")
        if "highest" in cand_prec or len(cand_prec) != 1:
            raise InputError(f"{task} {algo}: the candidate runs trained at {sorted(cand_prec)}: "
                             "one precision other than 'highest' expected")
        r, c = ref_curves[task][algo], cand_curves[task][algo]
        if r["seeds"] != c["seeds"]:
            raise InputError(f"{task} {algo}: seeds {r['seeds']} against {c['seeds']}: the same seeds expected")
        steps = sorted(set(r["steps"]) & set(c["steps"]))
        if not steps:
            raise InputError(f"{task} {algo}: no evaluation step in both")
        rows = []
        for step in steps:
            i, j = r["steps"].index(step), c["steps"].index(step)
            gap = c["iqm"][j] - r["iqm"][i]
            rows.append({"step": step, "reference_iqm": r["iqm"][i], "reference_iqm_std": r["iqm_std"][i],
                         "candidate_iqm": c["iqm"][j], "gap": gap, "within": abs(gap) <= r["iqm_std"][i]})
        within = all(row["within"] for row in rows)
        scores = [np.array([[entry["returns"][seed][step] for seed in r["seeds"]] for step in steps])
                  for entry in (reference[(task, algo)], candidate[(task, algo)])]
        out["pairs"].append({"task": task, "algo": algo, "candidate_precision": cand_prec.pop(),
                             "seeds": r["seeds"], "steps": rows, "within": within,
                             "noise_floor": swap_null(*scores)})
        out["within"] = out["within"] and within
    return out


def table(result: dict) -> str:
    lines = ["| task | algo | precision | step | IQM highest (IQM-std) | IQM candidate | within |",
             "|---|---|---|---|---|---|---|"]
    for pair in result["pairs"]:
        for row in pair["steps"]:
            lines.append(f"| {pair['task']} | {pair['algo']} | {pair['candidate_precision']} | {row['step']:,} | "
                         f"{row['reference_iqm']:.1f} ({row['reference_iqm_std']:.1f}) | {row['candidate_iqm']:.1f} | "
                         f"{'yes' if row['within'] else 'no'} |")
    lines += ["", "| task | algo | steps outside | expected by chance (seed swaps) | p-value | swaps within at every step |",
              "|---|---|---|---|---|---|"]
    for pair in result["pairs"]:
        floor = pair["noise_floor"]
        lines.append(f"| {pair['task']} | {pair['algo']} | {floor['observed_outside']} of {len(pair['steps'])} | "
                     f"{floor['null_mean_outside']:.2f} | {floor['p_value']:.3f} | {floor['chance_within']:.1%} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("reference", help="runs trained at --matmul-precision highest")
    p.add_argument("candidate", help="the same runs (tasks, algorithms, seeds) at another precision")
    p.add_argument("--out", default=None, help="JSON path (default: CANDIDATE/precision_learning.json)")
    args = p.parse_args(argv)
    try:
        result = compare(args.reference, args.candidate)
    except InputError as error:
        print(f"precision_learning: {error}", file=sys.stderr)
        return 2
    print(table(result))
    verdict = "within" if result["within"] else "NOT within"
    print(f"the candidate's IQM is {verdict} the reference's IQM-std at every step" if result["within"]
          else f"the candidate's IQM is {verdict} the reference's IQM-std at some step")
    path = args.out or os.path.join(args.candidate, "precision_learning.json")
    with open(path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {path}")
    return 0 if result["within"] else 1


if __name__ == "__main__":
    sys.exit(main())
