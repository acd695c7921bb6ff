#!/usr/bin/env bash
# Pre-training speed: `mcr pretrain`'s seconds per step beside a PyTorch step of the same recipe
# (scripts/bench_pretrain_reference.py: ResNet-18 trained, 16 samples x 5 frames at 224², the
# three objectives, Adam, the same threads), in one run, with the ratios (< 1: mcr is faster).
#
#   scripts/bench-pretrain.sh [THREADS]     libtorch threads for both (default 2)
#
# Both figures are the mean of 5 steps after one warm-up step in the same process (mcr's from its
# own per-step times in curves.json, on 16 stand-in episodes that mcr dataset records once into
# runs/bench-pretrain/data; PyTorch's on random inputs, in its default layout and channels-last).
# Nothing else should run: on two cores a second libtorch process with its own threads slows
# both far more than its share (scripts/bench-pretrain.sh 1 beside another job measures that).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
THREADS=${1:-2}
WORK="$ROOT/runs/bench-pretrain"
DATA="$WORK/data"
if [ "$(ls "$DATA"/*.mcap 2>/dev/null | wc -l)" -ne 16 ]; then
  rm -rf "$DATA"
  "$MCR" dataset --episodes 16 --first-seed 20000 --out "$DATA" >/dev/null
fi
OUT="$WORK/encoder-$THREADS.safetensors"
rm -rf "$OUT" "${OUT%.safetensors}.pretrain"
"$MCR" pretrain --data "$DATA" --backbone resnet18 --out "$OUT" --steps 6 --batch 16 --lr 3e-4 \
  --seed 0 --checkpoint-every 1000 --threads "$THREADS" >/dev/null 2>&1
"$PY" "$ROOT/scripts/bench_pretrain_reference.py" --threads "$THREADS" --batch 16 --steps 5 > "$WORK/reference.jsonl"
"$PY" - "${OUT%.safetensors}.pretrain/curves.json" "$THREADS" "$WORK/reference.jsonl" <<'PY'
import json, sys
curves = json.load(open(sys.argv[1]))
steps, batches = curves["step_seconds"][1:], curves["batch_seconds"][1:]
mcr = sum(steps) / len(steps)
batch = sum(batches) / len(batches)
print(f"mcr pretrain (ResNet-18, 16 x 5 frames, {sys.argv[2]} threads): {mcr:.2f} s a step, "
      f"{batch:.2f} s of it building the batch from the episodes (steps {min(steps):.2f}-{max(steps):.2f} s; "
      f"warm-up step {curves['step_seconds'][0]:.2f} s)")
for line in open(sys.argv[3]):
    r = json.loads(line)
    t = r["seconds_per_step"]
    print(f"PyTorch, {r['layout']}, on ready tensors: {t:.2f} s a step; mcr / PyTorch = {mcr / t:.2f} "
          f"(without mcr's batch building {(mcr - batch) / t:.2f})")
PY
