"""Seed-steps/s of training runs that shared one machine, by how many ran at once.

    python benchmarks/concurrency.py RESULTS_DIR [--out FILE.json]

RESULTS_DIR holds the run directories written by `benchmarks/gpu_curves.sh` and its `timeline.txt`
(lines "unix_time run step": each run's last train.csv step, polled every 2 s). Every train.csv row
is one chunk of `eval_every` steps with its own measured `charts/seed_steps_per_s` (training only,
evaluation excluded). A chunk's wall-clock interval runs from the moment its row appeared back by
its training time. A run trains from the start of its first chunk until its last row. Each chunk is
counted under N, the number of runs training during its whole interval; chunks during which N
changed are left out. Per N the table gives each run's median rate and their sum, the aggregate.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import sys


def read_timeline(path: str) -> dict[str, list[tuple[float, int]]]:
    """run -> [(time, step)] in time order."""
    out: dict[str, list[tuple[float, int]]] = {}
    with open(path) as f:
        for line in f:
            parts = line.split()
            if len(parts) == 3 and parts[2].isdigit():
                out.setdefault(parts[1], []).append((float(parts[0]), int(parts[2])))
    return {run: sorted(points) for run, points in out.items()}


def chunks(run_dir: str, timeline: list[tuple[float, int]]) -> list[dict]:
    """One dict per train.csv chunk: step, rate (seed-steps/s), seeds, start and end times."""
    with open(os.path.join(run_dir, "train.csv")) as f:
        rows = list(csv.DictReader(f))
    by_step: dict[int, list[dict]] = {}
    for row in rows:
        by_step.setdefault(int(row["step"]), []).append(row)
    out, previous = [], 0
    for step in sorted(by_step):
        seen = [t for t, s in timeline if s >= step]
        rate = float(by_step[step][0]["charts/seed_steps_per_s"])
        if seen and rate > 0:
            seeds = len(by_step[step])
            train_s = seeds * (step - previous) / rate
            out.append({"step": step, "rate": rate, "seeds": seeds, "end": seen[0], "start": seen[0] - train_s})
        previous = step
    return out


def analyse(results_dir: str) -> dict:
    timeline = read_timeline(os.path.join(results_dir, "timeline.txt"))
    runs = {name: chunks(os.path.join(results_dir, name), points) for name, points in timeline.items()
            if os.path.isfile(os.path.join(results_dir, name, "train.csv"))}
    runs = {name: c for name, c in runs.items() if c}
    spans = {name: (c[0]["start"], c[-1]["end"]) for name, c in runs.items()}

    def training(t: float) -> int:
        return sum(start <= t <= end for start, end in spans.values())

    rates: dict[int, dict[str, list[float]]] = {}
    for name, run_chunks in runs.items():
        for chunk in run_chunks:
            n_start, n_end = training(chunk["start"] + 1e-6), training(chunk["end"] - 1e-6)
            if n_start == n_end:
                rates.setdefault(n_start, {}).setdefault(name, []).append(chunk["rate"])
    table = []
    for n in sorted(rates):
        per_run = {name: statistics.median(v) for name, v in sorted(rates[n].items())}
        table.append({"concurrent": n, "runs_measured": len(per_run), "chunks": sum(map(len, rates[n].values())),
                      "per_run_median": per_run,
                      "aggregate": sum(per_run.values()) if len(per_run) == n else None})
    return {"runs": sorted(runs), "spans": spans, "by_concurrency": table}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("results_dir")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    result = analyse(args.results_dir)
    print(f"{'N':>2} {'chunks':>6} {'aggregate':>10}  per-run median seed-steps/s")
    for row in result["by_concurrency"]:
        agg = "-" if row["aggregate"] is None else f"{row['aggregate']:,.0f}"
        runs = ", ".join(f"{k} {v:,.0f}" for k, v in row["per_run_median"].items())
        print(f"{row['concurrent']:>2} {row['chunks']:>6} {agg:>10}  {runs}")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
