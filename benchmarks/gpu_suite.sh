#!/usr/bin/env bash
# Issue 6's measurements on the GPU machine, in ONE device call of about 8 minutes:
#   1. python -m envs.bench        cheetah-run humanoid-run, solvers fast+faithful, batches 1 10 100 1000
#   2. python -m boxd_mjx.bench    cheetah-run, humanoid-run; boxd-td3; backends mjx mujoco; seeds 10 100
#   3. benchmarks/paper_pipeline.py  dm_control on CPU + jitted update on GPU, 1 and 10 processes
# Every piece has its own `timeout`, so a slow one cannot eat the others; boxd_mjx.bench rewrites its
# JSON after every case, so a piece cut short still returns what it measured. All JSON and the log
# go under "$OUT"; a compact summary table is printed last.
#
# From the project root, with .device/ filled (../shared/device/pack.sh), through the device tool:
#   run(command="bash benchmarks/gpu_suite.sh", carry=[".device"], timeout_s=600)
# Budget knobs (seconds): T_ENVS T_BENCH T_PIPE T_SHARD; ITERS (iterations per timed chunk);
# BENCH_CASES, SEEDS, OVERLAP (off|on|both: boxd_mjx.bench), ENV_TASKS, ENV_BATCHES (envs.bench).
# PARTS picks the pieces (default all four, which no longer fit one 10-minute call):
#   PARTS="bench"  then  PARTS="envs pipeline sharding"
set -u
: "${OUT:=/tmp/gpu_suite_out}"
mkdir -p "$OUT"
LOG="$OUT/gpu_suite.log"
T_ENVS=${T_ENVS:-65}
T_BENCH=${T_BENCH:-125}
T_PIPE=${T_PIPE:-90}
ITERS=${ITERS:-100}
T_SHARD=${T_SHARD:-90}
PARTS=${PARTS:-"envs bench pipeline sharding"}
has() { case " $PARTS " in *" $1 "*) return 0;; esac; return 1; }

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

  # BENCH_CASES: "task:backend,backend[:T]" words; T is that task's time limit (default T_BENCH).
  has bench && for case in ${BENCH_CASES:-cheetah-run:mujoco,mjx humanoid-run:mujoco,mjx}; do
    IFS=: read -r task backends limit <<<"$case"
    echo "== boxd_mjx.bench $task (${backends})"
    timeout -k 5 "${limit:-$T_BENCH}" python3 -m boxd_mjx.bench --tasks "$task" --algo boxd-td3 \
      --backends ${backends//,/ } --seeds ${SEEDS:-10 100} --iters "$ITERS" --reps 3 --buffer-size 100000 \
      --overlap "${OVERLAP:-off}" \
      --out "$OUT/bench_${task}_${backends//,/-}.json" || echo "boxd_mjx.bench $task rc=$?"
  done

  if has pipeline; then
    echo "== paper_pipeline"
    timeout -k 5 "$T_PIPE" python3 benchmarks/paper_pipeline.py --tasks ${PIPE_TASKS:-cheetah-run humanoid-run} \
      --procs 1 10 --warmup 50 --steps 300 --out "$OUT/paper_pipeline.json" || echo "paper_pipeline rc=$?"
  fi

  has envs && for task in ${ENV_TASKS:-cheetah-run humanoid-run}; do  # one process (and JSON file) per task
    echo "== envs.bench $task"
    timeout -k 5 "$T_ENVS" python3 -m envs.bench --tasks "$task" --solvers fast faithful \
      --batches ${ENV_BATCHES:-1 10 100 1000} --steps 50 --dm-steps 300 --out "$OUT" --tag "$task" || echo "envs.bench $task rc=$?"
  done

  if has sharding; then  # the sharded chunk against plain jit(chunk_fn) on one GPU
    echo "== boxd_mjx.sharding"
    timeout -k 5 "$T_SHARD" python3 -m boxd_mjx.sharding --task cheetah-run --algo boxd-td3 --seeds 0-9 \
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
    rows = data.get("rows") or data.get("results") or []
    print(f"-- {os.path.basename(path)}  [{data.get('device', '?')}]")
    for r in rows if isinstance(rows, list) else []:
        if "error" in r:
            print(f"   {r.get('task')} {r.get('backend', '')} {r.get('seeds', r.get('procs', ''))}: ERROR {r['error'][:100]}")
        elif "iter_ms" in r:
            tf = r.get("update_tflops")
            print(f"   {r['task']:<13} {r['backend']:<6} seeds {r['seeds']:>4}: iter {r['iter_ms']:.3f} ms, "
                  f"{r['seed_steps_per_s']:,.0f} seed-steps/s, env {r['env_ms']:.3f} ms, upd {r['update_ms']:.3f} ms, "
                  f"compile {r['compile_s']:.0f} s, " + (f"{tf:.2f} TFLOP/s" if tf else "-"))
        elif "seed_steps_per_s" in r and "procs" in r:
            print(f"   {r['task']:<13} paper pipeline {r['procs']:>3} procs: {r['ms_per_step_median']:.2f} ms/step, "
                  f"{r['seed_steps_per_s']:,.0f} seed-steps/s")
        else:
            keys = {k: r[k] for k in list(r)[:8]}
            print("  ", json.dumps(keys, default=str)[:200])
PY
