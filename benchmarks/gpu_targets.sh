#!/usr/bin/env bash
# The packing and update targets of docs/performance.md, measured in one device call, each JSON into $OUT:
#   run(command="bash benchmarks/gpu_targets.sh", carry=[".device"])
# PARTS picks the parts (default: hopper cheetah humanoid). A part can take most of a 10-minute call, so
# run one or two a call; MODES sets the pack_bench modes of hopper and humanoid (default: packed processes).
#   hopper     the 4 hopper runs (hop, stand x td3, boxd-td3; 10 seeds each) packed, against 4 processes
#   cheetah    the 10-seed td3 and boxd-td3 iteration on cheetah-run (host physics)
#   humanoid   the humanoid trio x td3 and boxd-td3 packed, against 6 processes
#   pipeline   the paper's pipeline on hopper-hop, td3 and boxd-td3, 1 and 8 processes of a seed each
#   graphs     cheetah's boxd-td3 row with XLA's command buffers (CUDA graphs) over loops too: run it in
#              the same call as cheetah, its baseline
#   profile    the 10-seed boxd-td3 (fused) and td3 updates alone on cheetah-run, with a trace: the device's
#              kernels per update and their summed time (benchmarks/update_profile.py --profile)
#   gemm       the profile's boxd-td3 update under other XLA GPU gemm settings (Triton gemms off, cuBLASLt on,
#              exhaustive tiling search): the kernels' summed time of each, beside the default's
#   callback   a host callback's round trip in a compiled loop, pure_callback against buffer_callback
#              (benchmarks/callback_ab.py), then the 10-seed td3 and boxd-td3 iterations on cheetah-run
#              with each, in turn (buffer, the default, copies through the CUDA runtime on a GPU)
#   pallas     the DroQ critics' target pass (2 learners x 2 members x 2 masks a seed) as two Pallas kernels
#              against XLA's kernels of the trainer's code, at 1 and 10 seeds (benchmarks/pallas_droq.py)
#   precision  starts in the background 10-seed boxd-td3 on cheetah-run and walker-run to 100k steps at
#              `highest` and at `high`; precision-check waits for them, compares their learning
#              (benchmarks/precision_learning.py) and copies both to $OUT
set -u
: "${OUT:=/tmp/gpu_targets_out}"
PARTS=${PARTS:-"hopper cheetah humanoid"}
MODES=${MODES:-"packed processes"}
mkdir -p "$OUT" runs
if [ ! -d /tmp/site ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/site .device/*.whl \
    || { echo "wheel install failed"; exit 1; }
fi
export PYTHONPATH=$PWD:/tmp/site MUJOCO_GL=disabled XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/machine.txt"
for part in $PARTS; do
  echo "== $part $(date +%T)"
  case $part in
    hopper) timeout "${T_HOPPER:-480}" python3 -m benchmarks.pack_bench --tasks hopper-hop hopper-stand \
              --algos td3 boxd-td3 --seeds 10 --iters 200 --reps 3 --eval-episodes 20 --modes $MODES \
              --out "$OUT/pack_bench_hopper_${MODES// /_}.json" ;;
    cheetah) timeout "${T_CHEETAH:-300}" python3 -m benchmarks.bench --tasks cheetah-run --algo td3 boxd-td3 \
              --backends mujoco --seeds 10 --iters 200 --reps 3 --out "$OUT/bench_cheetah.json" ;;
    humanoid) timeout "${T_HUMANOID:-480}" python3 -m benchmarks.pack_bench --tasks humanoid-run humanoid-stand \
              humanoid-walk --algos td3 boxd-td3 --seeds 10 --iters 200 --reps 3 --eval-episodes 20 \
              --modes $MODES --out "$OUT/pack_bench_humanoid_${MODES// /_}.json" ;;
    pipeline) for algo in td3 boxd-td3; do
                timeout "${T_PIPELINE:-120}" python3 -m benchmarks.paper_pipeline --tasks hopper-hop --algo $algo \
                  --procs 1 8 --warmup 50 --steps 300 --out "$OUT/paper_pipeline_$algo.json"
              done ;;
    graphs) XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE --xla_gpu_graph_min_graph_size=1" \
              timeout "${T_GRAPHS:-200}" python3 -m benchmarks.bench --tasks cheetah-run --algo boxd-td3 --seeds 10 \
              --backends mujoco --iters 200 --reps 3 --out "$OUT/bench_cheetah_graphs.json" ;;
    profile) timeout "${T_PROFILE:-150}" python3 benchmarks/update_profile.py --algo boxd-td3 --seeds 10 --fuse on \
              --options trainer --reps 20 --profile --out "$OUT/update_profile_boxd-td3.json"
             timeout "${T_PROFILE:-150}" python3 benchmarks/update_profile.py --algo td3 --seeds 10 \
              --options trainer --reps 20 --profile --out "$OUT/update_profile_td3.json" ;;
    gemm) for flags in "default:" "triton-off:--xla_gpu_enable_triton_gemm=false" \
                       "cublaslt:--xla_gpu_enable_cublaslt=true" "exhaustive:--xla_gpu_exhaustive_tiling_search=true"; do
            XLA_FLAGS="${flags#*:}" timeout "${T_PROFILE:-150}" python3 benchmarks/update_profile.py --algo boxd-td3 \
              --seeds 10 --fuse on --options trainer --reps 20 --profile --out "$OUT/update_profile_gemm_${flags%%:*}.json" 2>&1 \
              | grep -v WARN | tail -n 3
          done ;;
    pallas) timeout "${T_PALLAS:-300}" python3 benchmarks/pallas_droq.py --seeds 1 10 --precision highest high \
              --block-rows 32 64 --num-warps 4 8 --profile --out "$OUT/pallas_droq.json" ;;
    callback) timeout 120 python3 -m benchmarks.callback_ab --out "$OUT/callback_ab.json"
              timeout "${T_CALLBACK:-420}" python3 -m benchmarks.bench --tasks cheetah-run --algo td3 boxd-td3 \
                --seeds 10 --backends mujoco --iters 200 --reps 4 --host-callback pure buffer --in-turn \
                --out "$OUT/bench_cheetah_host_callback.json" ;;
    precision) for p in highest high; do
                setsid python3 -m boxd_mjx.tools.experiment --tasks cheetah-run walker-run --algos boxd-td3 \
                  --seeds 0-9 --steps 100000 --concurrent 2 --out runs/precision/$p -- --matmul-precision $p \
                  --no-progress > runs/precision_$p.log 2>&1 < /dev/null &
              done; sleep 20; tail -n 3 runs/precision_*.log ;;
    precision-check) end=$((SECONDS + ${T_PRECISION:-500}))
              while pgrep -f "boxd_mjx.tools.experiment" > /dev/null && [ $SECONDS -lt $end ]; do sleep 10; done
              tail -n 2 runs/precision_*.log
              python3 -m benchmarks.precision_learning runs/precision/highest runs/precision/high \
                --out "$OUT/precision_learning.json"
              tar -czf "$OUT/precision_runs.tar.gz" --exclude checkpoints --exclude policy runs/precision runs/precision_*.log ;;
  esac
done
echo "== done $(date +%T)"
