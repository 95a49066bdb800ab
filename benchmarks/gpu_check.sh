#!/usr/bin/env bash
# One prepared check of the CUDA path on a GPU machine, under 8 minutes on one GPU once viola_rl is installed
# (the step limits add up to 460 s):
#   1. the GPU's name; viola_rl installed from this checkout if it is not importable (pip, no other network)
#   2. the paper preset's training throughput (benchmarks/train_throughput.py --cuda-only: B 16 and 64, bf16)
#   3. closed-loop latency, batch 1 (benchmarks/inference_latency.py --presets paper --device cuda)
#   4. a short Sorting-shaped training (cpu preset, 400 steps, --device cuda) as a 1-rank torchrun job (NCCL)
#   5. CPU vs GPU forward pass of the paper-size actor, fp32 and bf16 (benchmarks/gpu_check.py forward)
#   6. the `gpu`-marked tests of the training path
# Results: $OUT if set, else results/gpu_check/ (steps.tsv, one JSON per step, gpu_check.json, logs).
#     bash benchmarks/gpu_check.sh
set -u
cd "$(dirname "$0")/.."
OUT_DIR="${OUT:-results/gpu_check}"
mkdir -p "$OUT_DIR"
OUT_DIR="$(cd "$OUT_DIR" && pwd)"
PY="${PYTHON:-python}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
: > "$OUT_DIR/steps.tsv"

step() {  # step NAME TIMEOUT_S COMMAND...: run, log, record exit code and seconds
  local name="$1" limit="$2"
  shift 2
  local t0=$SECONDS
  echo "=== $name (limit ${limit}s)"
  timeout "$limit" "$@" > "$OUT_DIR/$name.log" 2>&1
  local rc=$?
  printf '%s\t%s\t%s\n' "$name" "$rc" "$((SECONDS - t0))" >> "$OUT_DIR/steps.tsv"
  tail -n 4 "$OUT_DIR/$name.log"
  [ "$rc" -eq 0 ] || echo "!!! $name failed (exit $rc): see $OUT_DIR/$name.log"
  return 0
}

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null \
  || echo "nvidia-smi not found"
if ! "$PY" -c "import viola_rl" 2>/dev/null; then
  echo "viola_rl is not importable: pip install -e . -c constraints.txt"
  if ! "$PY" -m pip install -q -e . -c constraints.txt > "$OUT_DIR/install.log" 2>&1; then
    echo "pip could not install viola_rl (no package index reachable?): see $OUT_DIR/install.log"
    tail -n 5 "$OUT_DIR/install.log"
    exit 1
  fi
fi
"$PY" -c "import torch; assert torch.cuda.is_available(), 'torch sees no CUDA device'; \
print('GPU:', torch.cuda.get_device_name(0), '| torch', torch.__version__, '| CUDA', torch.version.cuda)" \
  || exit 1

step train_throughput 80 "$PY" benchmarks/train_throughput.py --cuda-only --iters 10 \
  --out "$OUT_DIR/train_throughput"
FRAMES=sim  # the simulator's frames where MuJoCo renders here, else random frames of the same shapes
"$PY" -c "import viola_envs; viola_envs.make_task('sorting', image_size=128).reset(seed=0)" \
  > /dev/null 2>&1 || FRAMES=random
step inference_latency 80 "$PY" benchmarks/inference_latency.py --presets paper --device cuda \
  --frames "$FRAMES" --steps 100 --out "$OUT_DIR"

step training_data 30 "$PY" benchmarks/gpu_check.py data --out "$OUT_DIR/sorting_synthetic.hdf5"
t0=$SECONDS
step sorting_training 120 "$PY" -m torch.distributed.run --standalone --nproc_per_node 1 -m viola_rl train \
  --dataset "$OUT_DIR/sorting_synthetic.hdf5" --task sorting --preset cpu --total-steps 400 --device cuda \
  --log-dir "$OUT_DIR/runs" --exp-name sorting --logger csv --no-progress --set checkpoint_every=200
"$PY" benchmarks/gpu_check.py training --run "$OUT_DIR/runs/sorting" --out "$OUT_DIR/sorting_training.json" \
  --wall "$((SECONDS - t0))" > /dev/null 2>&1 || echo "no training report"

step forward_equality 60 "$PY" benchmarks/gpu_check.py forward --out "$OUT_DIR/forward_equality.json"
step gpu_tests 90 "$PY" -m pytest -q -m gpu tests/distributed/test_ddp.py \
  tests/agents/test_trainer.py

"$PY" benchmarks/gpu_check.py summary --dir "$OUT_DIR"
echo "results in $OUT_DIR (gpu_check.json)"
