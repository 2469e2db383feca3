#!/usr/bin/env bash
# Issues 2 and 6's measurements on the GPU machine. Each tool lowers all its programs, compiles them
# at once on a thread pool (compilation is most of a GPU run's time), then times them one by one.
#   bench      python -m benchmarks.bench   BENCH_TASKS x BENCH_BACKENDS x SEEDS, boxd-td3, OVERLAP (both)
#   precision  python -m benchmarks.bench   cheetah-run, mujoco, SEEDS, matmul precision PRECISIONS
#   algos      python -m benchmarks.bench   cheetah-run, mujoco, 10 seeds, every algorithm (ALGOS, default all)
#   pipeline   benchmarks/paper_pipeline.py  dm_control on CPU + jitted update on GPU, 1 and 10 processes
#   envs       python -m benchmarks.envs_bench       ENV_TASKS, MJX fast + faithful and host MuJoCo C, ENV_BATCHES
#   column     benchmarks/env_column.py   the env column's layers (callback, physics, obs, act) and a profile
#   threads    python -m benchmarks.envs_bench       host MuJoCo C only, per BOXD_HOST_THREADS in HOST_THREADS (1 2 4 16)
#   sharding   benchmarks/sharding_cost.py  the sharded chunk against plain jit on one GPU
# Parts run in the order bench, algos, pipeline, envs, column, precision, threads, sharding, each under its own `timeout`:
# min(its T_*, what is left of DEADLINE), so a slow one cannot eat the others; each tool rewrites its JSON
# after every row, so a piece cut short still returns what it measured. All JSON and the log go
# under "$OUT"; a compact summary table is printed last.
#
# From the project root, with .device/ filled (../shared/device/pack.sh), through the device tool:
#   run(command="PARTS='bench pipeline' bash benchmarks/gpu_suite.sh", carry=[".device"], timeout_s=600)
# Knobs: PARTS (default "bench pipeline"; then "algos envs column precision threads"); COLUMN_CASES (task:batches); T_BENCH T_ALGOS T_PREC T_PIPE T_ENVS T_SHARD
# (seconds); ITERS (iterations per timed chunk; ALGO_ITERS for algos); BENCH_TASKS BENCH_BACKENDS SEEDS OVERLAP FUSE COMPILE_WORKERS PRECISIONS;
# PIPE_TASKS PIPE_STEPS; ENV_TASKS ENV_BATCHES ENV_STEPS; T_THREADS HOST_THREADS.
set -u
: "${OUT:=/tmp/gpu_suite_out}"
mkdir -p "$OUT"
LOG="$OUT/gpu_suite.log"
T_BENCH=${T_BENCH:-330}
T_PREC=${T_PREC:-200}
T_ALGOS=${T_ALGOS:-330}
T_PIPE=${T_PIPE:-200}
T_ENVS=${T_ENVS:-400}
T_SHARD=${T_SHARD:-90}
T_THREADS=${T_THREADS:-120}
T_COLUMN=${T_COLUMN:-200}
ITERS=${ITERS:-100}
PARTS=${PARTS:-"bench pipeline"}
DEADLINE=${DEADLINE:-570}  # seconds for the whole suite: each part gets min(its T_*, what is left)
START=$(date +%s)
has() { case " $PARTS " in *" $1 "*) return 0;; esac; return 1; }
# lim T: the time limit for the next part, or 0 (skip it) when under 40 s are left
lim() { local left=$(( DEADLINE - ($(date +%s) - START) )); (( left < 40 )) && { echo 0; return; }; echo $(( left < $1 ? left : $1 )); }

if [ -d .device ] && ls .device/*.whl >/dev/null 2>&1; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/*.whl \
    || { echo "wheel install failed" | tee -a "$LOG"; exit 1; }
  export PYTHONPATH=$PWD:/tmp/site
else
  export PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
fi
export MUJOCO_GL=disabled
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache

{
  echo "== $(date -Is) $(nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null) / $(nproc) CPUs"
  python3 -c "import jax, mujoco; print('jax', jax.__version__, jax.devices(), 'mujoco', mujoco.__version__)"

  if has bench && (( $(lim "$T_BENCH") > 0 )); then
    echo "== boxd_mjx.bench (limit $(lim "$T_BENCH") s)"
    timeout -k 5 "$(lim "$T_BENCH")" python -m benchmarks.bench --tasks ${BENCH_TASKS:-cheetah-run humanoid-run} --algo boxd-td3 \
      --backends ${BENCH_BACKENDS:-mujoco mjx} --seeds ${SEEDS:-10 100} --iters "$ITERS" --reps 3 --buffer-size 100000 \
      --overlap "${OVERLAP:-both}" --fuse ${FUSE:-auto} ${COMPILE_WORKERS:+--compile-workers $COMPILE_WORKERS} --out "$OUT/bench.json" || echo "boxd_mjx.bench rc=$?"
  fi

  if has algos && (( $(lim "$T_ALGOS") > 0 )); then  # 12 algorithms x 3-4 programs: compile on most CPUs
    echo "== boxd_mjx.bench algorithms (limit $(lim "$T_ALGOS") s)"
    timeout -k 5 "$(lim "$T_ALGOS")" python -m benchmarks.bench --tasks cheetah-run --algo ${ALGOS:-all} --backends mujoco \
      --seeds 10 --iters "${ALGO_ITERS:-50}" --reps 3 --buffer-size 100000 --compile-workers "${COMPILE_WORKERS:-14}" \
      --out "$OUT/bench_algorithms.json" || echo "boxd_mjx.bench algorithms rc=$?"
  fi

  if has pipeline && (( $(lim "$T_PIPE") > 0 )); then
    echo "== paper_pipeline (limit $(lim "$T_PIPE") s)"
    timeout -k 5 "$(lim "$T_PIPE")" python3 benchmarks/paper_pipeline.py --tasks ${PIPE_TASKS:-cheetah-run humanoid-run} \
      --procs 1 10 --warmup 50 --steps ${PIPE_STEPS:-300} --out "$OUT/paper_pipeline.json" || echo "paper_pipeline rc=$?"
  fi

  if has envs && (( $(lim "$T_ENVS") > 0 )); then
    echo "== envs.bench (limit $(lim "$T_ENVS") s)"
    timeout -k 5 "$(lim "$T_ENVS")" python3 -m benchmarks.envs_bench --tasks ${ENV_TASKS:-cheetah-run humanoid-run} --backends mjx mujoco \
      --solvers fast faithful --batches ${ENV_BATCHES:-1 10 100 1000} --steps ${ENV_STEPS:-50} --dm-steps 300 --out "$OUT" \
      || echo "envs.bench rc=$?"
  fi

  if has column && (( $(lim "$T_COLUMN") > 0 )); then  # leave-one-out of the host-backend env column
    echo "== env_column (limit $(lim "$T_COLUMN") s)"
    trainer_profile=--profile-trainer  # the first case also traces the trainer's whole iteration
    for spec in ${COLUMN_CASES:-"cheetah-run:10" "humanoid-run:10"}; do
      (( $(lim 40) > 0 )) || break
      batches=${spec#*:}
      timeout -k 5 "$(lim "$T_COLUMN")" python3 benchmarks/env_column.py --task "${spec%%:*}" --batches ${batches//,/ } \
        --threads ${HOST_THREADS:-1 2 4 16} --profile $trainer_profile --out "$OUT/env_column_${spec%%:*}.json" \
        || echo "env_column $spec rc=$?"
      trainer_profile=
    done
  fi

  if has precision && (( $(lim "$T_PREC") > 0 )); then
    echo "== boxd_mjx.bench precision (limit $(lim "$T_PREC") s)"
    timeout -k 5 "$(lim "$T_PREC")" python -m benchmarks.bench --tasks cheetah-run --algo boxd-td3 --backends mujoco \
      --seeds ${SEEDS:-10 100} --iters "$ITERS" --reps 3 --buffer-size 100000 --precision ${PRECISIONS:-high default} \
      --out "$OUT/bench_precision.json" || echo "boxd_mjx.bench precision rc=$?"
  fi

  if has threads && (( $(lim "$T_THREADS") > 0 )); then  # the host step through its callback per thread count
    for t in ${HOST_THREADS:-1 2 4 16}; do
      (( $(lim 60) > 0 )) || break
      echo "== envs.bench host physics, BOXD_HOST_THREADS=$t"
      BOXD_HOST_THREADS=$t timeout -k 5 "$(lim 60)" python3 -m benchmarks.envs_bench --tasks ${ENV_TASKS:-cheetah-run humanoid-run} \
        --backends mujoco --batches 10 100 1000 --steps 100 --no-dm-control --out "$OUT/threads_$t" \
        || echo "envs.bench threads=$t rc=$?"
    done
    # one file for all thread counts: at most 8 files come back from a device call
    python3 - "$OUT" <<'PY'
import glob, json, os, shutil, sys
out = sys.argv[1]
runs = [json.load(open(p)) for p in sorted(glob.glob(os.path.join(out, "threads_*", "*.json")))]
if runs:
    json.dump({"host_threads_runs": runs}, open(os.path.join(out, "envs_bench_host_threads.json"), "w"), indent=2)
for d in glob.glob(os.path.join(out, "threads_*")):
    shutil.rmtree(d)
PY
  fi

  if has sharding && (( $(lim "$T_SHARD") > 0 )); then  # the sharded chunk against plain jit(chunk_fn) on one GPU
    echo "== sharding_cost (limit $(lim "$T_SHARD") s)"
    timeout -k 5 "$(lim "$T_SHARD")" python3 benchmarks/sharding_cost.py --task cheetah-run --algo boxd-td3 --seeds 0-9 \
      --iters 200 --reps 5 --buffer-size 100000 > "$OUT/sharding_1gpu.json" || echo "sharding rc=$?"
    cat "$OUT/sharding_1gpu.json"
  fi
} 2>&1 | grep -v -i "glfw\|settotalmass\|Failed to import warp\|Failed to import mujoco_warp" | tee -a "$LOG"

echo
echo "================ SUMMARY ($OUT) ================"
python3 - "$OUT" <<'PY'
import glob, json, os, sys
out = sys.argv[1]
for path in sorted(glob.glob(os.path.join(out, "*.json"))):
    try:
        data = json.load(open(path))
    except Exception as e:  # noqa: BLE001
        print(os.path.basename(path), "unreadable:", e); continue
    if "host_threads_runs" in data:
        for run in data["host_threads_runs"]:
            print(f"-- host threads {run['meta'].get('host_threads')}")
            for r in run["mjx"]:
                print(f"   {r['task']:<16} batch {r['batch']:>5}: {r.get('ms_per_iteration', float('nan')):.3f} ms")
        continue
    if "host_fn" in data:  # env_column.py
        print(f"-- {os.path.basename(path)}  [{data['meta']['device']}] {data['meta']['task']}")
        for r in data["rows"]:
            print("   batch", r["batch"], " ".join(f"{k[:-3]} {v:.3f}" for k, v in r.items() if k.endswith("_ms")))
        for r in data["host_fn"]:
            print(f"   batch {r['batch']} {r.get('path', 'loop')} threads {r['threads']}"
                  f"{' (auto)' if r.get('auto', r.get('adaptive')) else ''}: host fn {r['host_fn_ms']:.3f} ms")
        continue
    rows = data.get("rows") or data.get("results") or data.get("mjx") or []
    meta = data.get("meta", {})
    print(f"-- {os.path.basename(path)}  [{data.get('device_kind') or meta.get('device', {}).get('device_kind', '?')}]"
          f"  compile {data.get('compile') or meta.get('compile')}")
    for task, dm in (data.get("dm_control") or {}).items():
        print(f"   {task:<16} dm_control 1 core: {1e3 / dm['steps_per_s']:.3f} ms/step")
    for r in rows if isinstance(rows, list) else []:
        if "error" in r:
            print(f"   {r.get('task')} {r.get('backend', '')} {r.get('seeds', r.get('procs', ''))}: ERROR {r['error'][:100]}")
        elif "iter_ms" in r:
            tf = r.get("update_tflops")
            print(f"   {r['task']:<13} {r.get('algo', ''):<9} {r['backend']:<6} {r.get('matmul_precision', ''):<7} "
                  f"ovl {'on ' if r.get('overlap') else 'off'} fuse {'on ' if r.get('fuse') else 'off'} seeds {r['seeds']:>4}: iter {r['iter_ms']:.3f} ms, "
                  f"{r['seed_steps_per_s']:,.0f} seed-steps/s, env {r.get('env_ms') or 0:.3f} ms, "
                  f"upd {r.get('update_ms') or 0:.3f} ms, "
                  f"compile {r['compile_s']:.0f} s, " + (f"{tf:.2f} TFLOP/s" if tf else "-"))
        elif "ms_per_iteration" in r:
            print(f"   {r['task']:<16} {r['solver']:<14} batch {r['batch']:>5}: {r['ms_per_iteration']:.3f} ms, "
                  f"compile {r['compile_s']:.0f} s")
        elif "seed_steps_per_s" in r and "procs" in r:
            print(f"   {r['task']:<13} paper pipeline {r['procs']:>3} procs: {r['ms_per_step_median']:.2f} ms/step, "
                  f"{r['seed_steps_per_s']:,.0f} seed-steps/s")
        else:
            keys = {k: r[k] for k in list(r)[:8]}
            print("  ", json.dumps(keys, default=str)[:200])
PY
