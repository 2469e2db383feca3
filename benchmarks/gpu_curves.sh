#!/usr/bin/env bash
# Learning runs on the GPU machine that outlive one device call: start them, poll them, collect them.
#   bash benchmarks/gpu_curves.sh start     # launch RUNS (task:algo ...) one by one, STAGGER s apart, in new sessions
#   TASKS='hopper-hop hopper-stand' ALGOS='td3 boxd-td3' bash benchmarks/gpu_curves.sh start-packed
#                                           # every (task, algo) run in one boxd-experiment, packed into programs
#   bash benchmarks/gpu_curves.sh poll      # a short table of each run's step and last eval IQM, copied to $OUT
#   bash benchmarks/gpu_curves.sh collect   # one tar.gz a run of its small files (no checkpoints) into $OUT
#   bash benchmarks/gpu_curves.sh stop      # kill every run (each keeps the files of its last evaluation)
#   bash benchmarks/gpu_curves.sh ingest FILES DEST   # here, on the CPU: unpack the collected tarballs into
#                                           # DEST, replay each run's policies in dm_control, plot, tabulate concurrency
# Each run is `train.py --seeds SEEDS --steps STEPS --schedule-steps SCHEDULE --preset paper` under runs/gpu/<task>_<algo>.
# A poller appends "unix_time run step" to runs/gpu/timeline.txt every 2 s (the step of each run's last
# train.csv row), so the seed-steps/s of each run can be read against how many ran beside it.
# From the project root, with .device/ filled by pack.sh (brax and tyro added), through the device tool:
#   run(command="bash benchmarks/gpu_curves.sh start", carry=[".device"])
set -u
: "${OUT:=/tmp/gpu_curves_out}"
ROOT=runs/gpu
RUNS=${RUNS:-"cheetah-run:boxd-td3 cheetah-run:td3 hopper-hop:boxd-td3 hopper-hop:td3"}
SEEDS=${SEEDS:-0-9}
STEPS=${STEPS:-3000000}
SCHEDULE=${SCHEDULE:-3000000}
STAGGER=${STAGGER:-75}
EXTRA=${EXTRA:-}
mkdir -p "$OUT" "$ROOT"

setup() {
  if [ ! -d /tmp/site ]; then
    python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/*.whl \
      || { echo "wheel install failed"; exit 1; }
  fi
  export PYTHONPATH=$PWD:/tmp/site MUJOCO_GL=disabled JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache
  export XLA_PYTHON_CLIENT_PREALLOCATE=false BOXD_HOST_THREADS=${BOXD_HOST_THREADS:-4} PYTHONUNBUFFERED=1
}

case "${1:-poll}" in
  start)
    setup
    { nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__)"; } > "$ROOT/machine.txt" 2>&1
    cat "$ROOT/machine.txt"
    setsid bash -c "while true; do for d in $ROOT/*/; do n=\$(basename \$d); s=\$(tail -n 1 \$d/train.csv 2>/dev/null | cut -d, -f1); echo \"\$(date +%s.%N) \$n \${s:-0}\"; done >> $ROOT/timeline.txt; sleep 2; done" >/dev/null 2>&1 < /dev/null &
    setsid bash -c "
      first=1
      for spec in $RUNS; do
        task=\${spec%%:*}; algo=\${spec##*:}; name=\${task}_\${algo}
        [ \$first = 1 ] || sleep $STAGGER; first=0
        echo \"\$(date +%s.%N) start \$name\" >> $ROOT/starts.txt
        python3 train.py --task \$task --algo \$algo --seeds $SEEDS --steps $STEPS --schedule-steps $SCHEDULE --preset paper \
          --checkpoint-every $STEPS --no-progress --out $ROOT --name \$name $EXTRA > $ROOT/\$name.log 2>&1 &
      done
      wait" >/dev/null 2>&1 < /dev/null &
    sleep 5; cat "$ROOT"/*.log 2>/dev/null | tail -5
    ;;
  start-packed)
    # One boxd-experiment of every (task, algo) run in TASKS x ALGOS: the runs that can share a compiled
    # program train as one (e.g. hopper-hop and hopper-stand x TD3 and BOXD-TD3: one program), each
    # still in its own run directory under runs/gpu/.
    setup
    { nvidia-smi --query-gpu=name,memory.total --format=csv,noheader; nproc; python3 -c "import jax, mujoco; print('jax', jax.__version__, 'mujoco', mujoco.__version__)"; } > "$ROOT/machine.txt" 2>&1
    cat "$ROOT/machine.txt"
    setsid bash -c "while true; do for d in $ROOT/*/; do [ -f \$d/train.csv ] || continue; n=\$(basename \$d); s=\$(tail -n 1 \$d/train.csv 2>/dev/null | cut -d, -f1); echo \"\$(date +%s.%N) \$n \${s:-0}\"; done >> $ROOT/timeline.txt; sleep 2; done" >/dev/null 2>&1 < /dev/null &
    echo "$(date +%s.%N) start experiment" >> "$ROOT/starts.txt"
    setsid python3 -m boxd_mjx.tools.experiment --tasks ${TASKS:?TASKS} --algos ${ALGOS:?ALGOS} --seeds $SEEDS \
      --steps $STEPS --out $ROOT -- --schedule-steps $SCHEDULE --preset paper --checkpoint-every $STEPS $EXTRA \
      > $ROOT/experiment.log 2>&1 < /dev/null &
    sleep 5; tail -5 "$ROOT/experiment.log"
    ;;
  poll)
    for d in "$ROOT"/*/; do
      [ -f "$d/config.json" ] || continue  # a run directory (not the experiment's programs/)
      n=$(basename "$d")
      python3 - "$d" "$n" <<'PY'
import csv, sys, statistics
d, n = sys.argv[1:3]
try:
    rows = list(csv.DictReader(open(d + "eval.csv")))
except OSError:
    print(f"{n:28s} no eval yet"); sys.exit()
steps = sorted({int(r["step"]) for r in rows})
last = [float(r["return"]) for r in rows if int(r["step"]) == steps[-1]] if steps else []
q = sorted(last); k = len(q) // 4
iqm = statistics.mean(q[k:len(q) - k]) if q else float("nan")
print(f"{n:28s} step {steps[-1] if steps else 0:>8,} IQM {iqm:7.1f} evals {len(steps)}")
PY
    done | tee "$OUT/poll.txt"
    tail -n 3 "$ROOT"/*.log > "$OUT/logs_tail.txt" 2>&1
    ;;
  collect)
    for d in "$ROOT"/*/; do
      [ -f "$d/config.json" ] || continue  # a run directory (not the experiment's programs/)
      n=$(basename "$d")
      logs=$(cd "$ROOT" && ls "$n.log" experiment.log *runs.log 2>/dev/null)
      tar -czf "$OUT/$n.tar.gz" -C "$ROOT" --exclude checkpoints "$n" $logs
    done
    tar -czf "$OUT/timeline.tar.gz" -C "$ROOT" timeline.txt starts.txt machine.txt
    ls -la "$OUT"
    ;;
  stop)
    # A hard stop: the runs' files stay as their last evaluation wrote them. (SIGINT would first write
    # a checkpoint with the replay buffer, gigabytes that never leave the machine.)
    pkill -9 -f "python3 train.py"; pkill -9 -f "boxd_mjx.tools.experiment"; pkill -f "date +%s.%N"; true
    ;;
  ingest)
    files=${2:?usage: ingest FILES_DIR DEST}; dest=${3:?usage: ingest FILES_DIR DEST}
    mkdir -p "$dest"
    for t in "$files"/*.tar.gz; do tar -xzf "$t" -C "$dest"; done
    find "$dest" -name .lock -delete  # the live run's writer lock, meaningless in a copy
    # Two replays at a time: dm_control's physics is one thread per process.
    find "$dest" -mindepth 1 -maxdepth 1 -type d -exec test -d {}/policy \; -print0 \
      | xargs -0 -P 2 -n 1 sh -c 'python -m boxd_mjx.tools.rescore "$1" --episodes 20 > "$1/evaluate.txt" 2>&1' sh
    grep -hv "^WARNING" "$dest"/*/evaluate.txt
    python -m boxd_mjx.tools.plot "$dest" --reference docs/results/reference/published_points.json
    python benchmarks/concurrency.py "$dest" --out "$dest/concurrency.json"
    ;;
esac
