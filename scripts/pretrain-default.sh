#!/usr/bin/env bash
# Rebuilds the embedded default encoder, policies/encoders/standin-mcr-resnet18.safetensors, the
# way it was made (README: "The stand-in's own MCR encoder"):
#
#   1. mcr dataset: 300 episodes of the stand-in (seeds 20000-20299: 100 per scene, each with its
#      own look; clean expert, noisy expert and play)                          → runs/pretrain-data
#   2. mcr pretrain: ResNet-18, MCR's three objectives, 1,000 steps of 16 × 5 frames, lr 3e-4
#                                                                  → runs/pretrain/mcr-resnet18.*
#   3. the encoder copied into policies/encoders/, with its provenance beside it (.toml)
#
# Each stage is skipped or resumed when its output is already there; a run interrupted in stage 2
# continues from its last checkpoint. About 10 minutes for stage 1 and 45-80 minutes for stage 2
# on a 2-core CPU with AVX-512 BF16 (far less on a GPU: mcr pretrain uses CUDA when present).
# MCR_STEPS and MCR_THREADS override the step count and libtorch's threads.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
MCR="$ROOT/target/release/mcr"
DATA="$ROOT/runs/pretrain-data"
RUN="$ROOT/runs/pretrain/mcr-resnet18.safetensors"
DEST="$ROOT/policies/encoders/standin-mcr-resnet18.safetensors"
STEPS=${MCR_STEPS:-1000}
cd "$ROOT"
started=$(date +%s)

if [ "$(ls "$DATA"/*.mcap 2>/dev/null | wc -l)" -ne 300 ]; then
  rm -rf "$DATA"
  "$MCR" dataset --episodes 300 --first-seed 20000 --out "$DATA"
fi
resume=(); [ -f "$ROOT/runs/pretrain/mcr-resnet18.pretrain/curves.json" ] && resume=(--resume)
"$MCR" pretrain --data "$DATA" --backbone resnet18 --out "$RUN" --steps "$STEPS" --batch 16 --lr 3e-4 \
  --objectives dyn,act,tcl --seed 0 --threads "${MCR_THREADS:-0}" "${resume[@]}"
cp "$RUN" "$DEST"
"$ROOT/.venv/bin/python" "$ROOT/scripts/encoder_provenance.py" "$RUN" "$DEST" "$(git rev-parse HEAD)"
