"""Markdown tables from benchmark JSON, for docs/performance.md and envs/README.md.

    python benchmarks/tables.py benchmarks/results/<files>.json ...

Each file is recognised by its shape: `python -m benchmarks.bench` (rows with `iter_ms`),
`benchmarks/paper_pipeline.py` (rows with `procs`) or `python -m benchmarks.envs_bench` (`mjx` rows). When
both a trainer bench and a paper-pipeline file are given, a last table compares seed-steps/s: ours
at each seed count and matmul precision (the fastest such row) over the pipeline's fastest row
of at most that many processes, measured on the same card. A trainer bench of several algorithms
also gets a table of each algorithm's cost relative to boxd-td3's row of the same case.
"""
from __future__ import annotations

import json
import os
import sys
from typing import Sequence

_HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(_HERE))

from benchmarks.bench import on_off  # noqa: E402  (after the path: run as a script from a checkout)


def _ms(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def _gating(data: dict, row: dict) -> str:
    """How a row's step gated warm-up and freezing: recorded since the choice existed; before it, the
    step branched (cond); since the redesign of 2026-12-17 it always selects (and says so)."""
    return row.get("gating") or ("select" if (data.get("date") or "") >= "2026-12-17" else "cond")


def trainer_table(data: dict) -> str:
    lines = [f"{data.get('device_kind') or data.get('device')}, jax {data['versions'].get('jax')}, "
             f"{data.get('cpu_count')} host CPUs, {data['date']}; compile: {data.get('compile')}", "",
             "| task | backend | precision | overlap | gating | fused | XLA options | seeds | iteration ms | seed-steps/s | env ms | update ms "
             "| GFLOP/update | TFLOP/s | compile s | program MB |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        overlap = "on" if r.get("overlap") else "off"
        head = (f"| {r['task']} | {r['backend']} | {r.get('matmul_precision', '')} | {overlap} "
                f"| {_gating(data, r)} | {on_off(r.get('fuse'))} "
                f"| {_options(r.get('compiler_options'))} | {r['seeds']} ")
        if "error" in r:
            lines.append(head + f"| error: {r['error'][:80]} |" + " |" * 7)  # 8 value columns after seeds
            continue
        gflop = f"{r['update_flops'] / 1e9:.1f}" if r.get("update_flops") else "-"
        tflops = f"{r['update_tflops']:.1f}" if r.get("update_tflops") else "-"
        mb = f"{r['device_bytes'] / 2**20:,.0f}" if r.get("device_bytes") else "-"
        lines.append(head + f"| {r['iter_ms']:.3f} | {r['seed_steps_per_s']:,.0f} | {_ms(r.get('env_ms'))} "
                     f"| {_ms(r.get('update_ms'))} | {gflop} | {tflops} | {r['compile_s']:.0f} | {mb} |")
    return "\n".join(lines)


def algorithms_table(data: dict, reference: str = "boxd-td3") -> str:
    """Each algorithm's iteration, update and update FLOPs beside `reference`'s row of the same task,
    backend, seed count, precision and overlap (its first such row)."""
    case = lambda r: (r["task"], r["backend"], r["seeds"], r.get("matmul_precision"), bool(r.get("overlap")))
    refs: dict[tuple, dict] = {}
    for r in data["rows"]:
        if r.get("algo") == reference and "error" not in r:
            refs.setdefault(case(r), r)
    ratio = lambda r, ref, key: (f"{r[key] / ref[key]:.2f}" if ref and r.get(key) and ref.get(key) else "-")
    lines = [f"| task | seeds | algorithm | batch | critics | iteration ms | env ms | update ms | seed-steps/s "
             f"| GFLOP/update | update GFLOP/s | iteration / {reference} | update / {reference} | FLOPs / {reference} |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in data["rows"]:
        head = f"| {r['task']} | {r['seeds']} | {r.get('algo', '?')} "
        if "error" in r:
            lines.append(head + f"| error: {r['error'][:80]} |" + " |" * 11)
            continue
        ref = refs.get(case(r))
        gflop = f"{r['update_flops'] / 1e9:.1f}" if r.get("update_flops") else "-"
        rate = f"{r['update_tflops'] * 1e3:,.1f}" if r.get("update_tflops") else "-"
        lines.append(head + f"| {r.get('batch_size') or '-'} | {_critics(r.get('learner_settings') or {})} "
                     f"| {r['iter_ms']:.1f} | {_ms(r.get('env_ms'))} | {_ms(r.get('update_ms'))} "
                     f"| {r['seed_steps_per_s']:,.1f} | {gflop} | {rate} | {ratio(r, ref, 'iter_ms')} "
                     f"| {ratio(r, ref, 'update_ms')} | {ratio(r, ref, 'update_flops')} |")
    return "\n".join(lines)


def _critics(settings: dict) -> str:
    """A learner's critic ensemble from its resolved settings: count x hidden sizes (BroNet: width x blocks),
    and BOXD's n explore critics."""
    if not settings:
        return "-"
    if "critic_width" in settings:
        sizes = f"BroNet {settings['critic_width']} x {settings['critic_blocks']} blocks"
    else:
        sizes = "-".join(str(h) for h in (settings.get("critic_hidden_sizes") or settings["hidden_sizes"]))
    # The registry's names (results recorded before they were the flags' read as they were written).
    text = f"{settings.get('redq_critics', settings.get('num_critics'))} x {sizes}"
    if "num_quantiles" in settings:
        text += f", {settings['num_quantiles']} quantiles"
    explore = settings.get("boxd_n", settings.get("n"))
    if explore is not None:
        text += f"; explore {explore}"
    return text


def _options(options: dict | None) -> str:
    return ", ".join(f"`{k}={v}`" for k, v in options.items()) if options else "-"


def pipeline_table(data: dict) -> str:
    lines = [f"{data.get('device')}, {data.get('cpu_count')} host CPUs, {data['date']}", "",
             "| task | processes | ms per step (median process) | seed-steps/s (sum) |", "|---|---|---|---|"]
    for r in data["rows"]:
        if "error" in r:
            lines.append(f"| {r['task']} | {r['procs']} | error: {r['error'][:80]} | |")
        else:
            lines.append(f"| {r['task']} | {r['procs']} | {r['ms_per_step_median']:.2f} "
                         f"| {r['seed_steps_per_s']:,.0f} |")
    return "\n".join(lines)


def envs_table(data: dict) -> str:
    from benchmarks.envs_bench import format_table

    meta = data["meta"]
    batches = sorted({r["batch"] for r in data["mjx"]})
    dev = meta["device"]
    return (f"{dev.get('device_kind')} ({dev.get('cpu_count')} host CPUs), {meta['date']}, "
            f"compile: {meta.get('compile')}\n\n" + format_table(data["mjx"], data["dm_control"], batches))


def speedup_table(trainer: Sequence[dict], pipelines: Sequence[dict]) -> str:
    """Ours over the paper pipeline, per task, seed count and our matmul precision.

    Ours is the fastest row of its (task, seeds, precision). The pipeline runs one seed per process, so
    it is matched with its fastest row of at most that many processes (10 processes serve 100 seeds
    too: the card's host has 16 CPUs, and the pipeline's own best is what it is compared with).
    """
    pipes: dict[str, list[dict]] = {}
    for data in pipelines:
        for r in data["rows"]:
            if "error" not in r:
                pipes.setdefault(r["task"], []).append(r)
    best_ours: dict[tuple, dict] = {}
    for data in trainer:
        for r in data["rows"]:
            key = (r["task"], r["seeds"], r.get("matmul_precision", ""))
            if "error" not in r and r["seed_steps_per_s"] > best_ours.get(key, {}).get("seed_steps_per_s", 0):
                best_ours[key] = {**r, "gating": _gating(data, r)}
    lines = ["| task | seeds | precision | ours: seed-steps/s (row) | paper pipeline: seed-steps/s (processes) "
             "| ours / paper |", "|---|---|---|---|---|---|"]
    for (task, seeds, precision), r in sorted(best_ours.items()):
        fitting = [p for p in pipes.get(task, []) if p["procs"] <= seeds]
        if not fitting:
            continue
        pipe = max(fitting, key=lambda p: p["seed_steps_per_s"])
        row = (f"{r['backend']}, overlap {'on' if r.get('overlap') else 'off'}, "
               f"gating {r['gating']}, fused {on_off(r.get('fuse'))}")
        lines.append(f"| {task} | {seeds} | {precision} | {r['seed_steps_per_s']:,.0f} ({row}) | "
                     f"{pipe['seed_steps_per_s']:,.0f} ({pipe['procs']}) | "
                     f"{r['seed_steps_per_s'] / pipe['seed_steps_per_s']:.1f}x |")
    return "\n".join(lines)


def main(paths: Sequence[str]) -> str:
    out, trainer, pipelines = [], [], []
    for path in paths:
        with open(path) as f:
            data = json.load(f)
        out.append(f"### {os.path.basename(path)}\n")
        if "mjx" in data:
            out.append(envs_table(data))
        elif data.get("rows") and "procs" in data["rows"][0]:
            pipelines.append(data)
            out.append(pipeline_table(data))
        else:
            trainer.append(data)
            out.append(trainer_table(data))
            if len({r.get("algo") for r in data["rows"]}) > 1:
                out += ["", algorithms_table(data)]
        out.append("")
    if trainer and pipelines:
        out += ["### ours against the paper pipeline\n", speedup_table(trainer, pipelines), ""]
    text = "\n".join(out)
    print(text)
    return text


if __name__ == "__main__":
    main(sys.argv[1:])
