#!/usr/bin/env bash
# Pre-training speed: `mcr pretrain`'s seconds per step beside a PyTorch step of the same recipe
# (scripts/bench_pretrain_reference.py: ResNet-18 trained, 16 samples x 5 frames at 224², the
# three objectives, Adam, the same threads), in one run, with the ratios (< 1: mcr is faster).
#
#   scripts/bench-pretrain.sh [THREADS]     libtorch threads for both (default 2)
#
# Every figure is the mean of 10 steps after 3 warm-up steps in the same process (mcr's from its
# own per-step times in curves.json, on 16 stand-in episodes that mcr dataset records once into
# runs/bench-pretrain/data; PyTorch's on random inputs, in its default layout and channels-last,
# and again with the malloc settings mcr pretrain restarts itself with, src/cmd/mod.rs).
# Nothing else should run: on two cores a second libtorch process with its own threads slows
# both far more than its share (scripts/bench-pretrain.sh 1 beside another job measures that).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
THREADS=${1:-2}
WARMUP=3 STEPS=10
MALLOC="glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647"
WORK="$ROOT/runs/bench-pretrain"
DATA="$WORK/data"
if [ "$(ls "$DATA"/*.mcap 2>/dev/null | wc -l)" -ne 16 ]; then
  rm -rf "$DATA"
  "$MCR" dataset --episodes 16 --first-seed 20000 --out "$DATA" >/dev/null
fi
# mcr in fp32, and in bf16 where the CPU has it natively (what --precision auto then picks), each
# beside PyTorch's channels-last step in the same number format.
precisions=(fp32); forms=channels_last
grep -qE 'avx512_bf16|amx_bf16' /proc/cpuinfo && { precisions+=(bf16); forms+=,channels_last_bf16; }
curves=()
for precision in "${precisions[@]}"; do
  OUT="$WORK/encoder-$THREADS-$precision.safetensors"
  rm -rf "$OUT" "${OUT%.safetensors}.pretrain"
  "$MCR" pretrain --data "$DATA" --backbone resnet18 --out "$OUT" --steps $((WARMUP + STEPS)) --batch 16 --lr 3e-4 \
    --seed 0 --checkpoint-every 1000 --threads "$THREADS" --precision "$precision" >/dev/null 2>&1
  curves+=("$precision=${OUT%.safetensors}.pretrain/curves.json")
done
reference() { "$PY" "$ROOT/scripts/bench_pretrain_reference.py" --threads "$THREADS" --batch 16 --warmup $WARMUP --steps $STEPS "$@"; }
reference --forms "nchw,$forms" > "$WORK/reference.jsonl"
GLIBC_TUNABLES=$MALLOC reference --forms "$forms" > "$WORK/reference-malloc.jsonl"
"$PY" - "$THREADS" "$WARMUP" "$WORK/reference.jsonl" "$WORK/reference-malloc.jsonl" "${curves[@]}" <<'PY'
import json, sys
threads, warmup = sys.argv[1], int(sys.argv[2])
stock = {r["layout"]: r["seconds_per_step"] for r in map(json.loads, open(sys.argv[3]))}
tuned = {r["layout"]: r["seconds_per_step"] for r in map(json.loads, open(sys.argv[4]))}
for layout, t in stock.items():
    print(f"PyTorch, {layout}, on ready tensors: {t:.2f} s a step" +
          (f"; with mcr's malloc settings {tuned[layout]:.2f} s" if layout in tuned else ""))
# Each mcr precision against PyTorch's channels-last step in the same number format.
same = {"fp32": "channels_last", "bf16": "channels_last_bf16"}
for arg in sys.argv[5:]:
    precision, path = arg.split("=", 1)
    curves = json.load(open(path))
    steps, batches = curves["step_seconds"][warmup:], curves["batch_seconds"][warmup:]
    mcr, batch = sum(steps) / len(steps), sum(batches) / len(batches)
    layout = same[precision]
    print(f"mcr pretrain {precision} (ResNet-18, 16 x 5 frames, {threads} threads): {mcr:.2f} s a step, "
          f"{batch:.2f} s of it waiting for the batch (steps {min(steps):.2f}-{max(steps):.2f} s); "
          f"mcr / PyTorch {layout} = {mcr / stock[layout]:.2f} (both with mcr's malloc settings "
          f"{mcr / tuned[layout]:.2f}), mcr / PyTorch nchw = {mcr / stock['nchw']:.2f}")
PY
