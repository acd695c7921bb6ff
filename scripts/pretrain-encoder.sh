#!/usr/bin/env bash
# Pre-trains one stand-in encoder the way the embedded default was made (docs/results.md: "The stand-in's
# own MCR encoder"), with the objectives given; the embedded default and the paper table's
# ablations all come from here, so they share the initialisation, data, batch and steps:
#
#   scripts/pretrain-encoder.sh NAME OBJECTIVES    e.g. tcl-act tcl,act
#
#   1. mcr dataset: 300 episodes of the stand-in (seeds 20000-20299: 100 per scene, each with its
#      own look; clean expert, noisy expert and play), shared by every run  → runs/pretrain-data
#   2. mcr pretrain: ResNet-18, 1,000 steps of 16 × 5 frames, lr 3e-4, seed 0
#                                                       → runs/pretrain/NAME-resnet18.safetensors
#   3. its provenance beside it (runs/pretrain/NAME-resnet18.provenance.toml)
#
# Each stage is skipped or resumed when its output is already there: a run stopped in stage 1
# records only the episodes it had not finished, one stopped in stage 2 continues exactly from its
# last checkpoint (every 25 steps: on a 2-core CPU in fp32 a step takes
# seconds, and a session's end should cost little). About 5-10 minutes for stage 1 and
# 45-120 minutes for stage 2 on a 2-core CPU (far less on a GPU: mcr pretrain uses CUDA when
# present). MCR_STEPS and MCR_THREADS override the step count and libtorch's threads;
# MCR_PRECISION the number format (auto by default, as the shipped encoder was made: bf16
# compute where the CPU has it natively, else fp32; the provenance records which).
set -euo pipefail
[ $# -eq 2 ] || { sed -n '2,19p' "${BASH_SOURCE[0]}"; exit 2; }
NAME=$1 OBJECTIVES=$2
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
[ -x "$MCR" ] || { echo "no $MCR; run scripts/setup.sh first" >&2; exit 1; }
DATA="$ROOT/runs/pretrain-data"
RUN="$ROOT/runs/pretrain/$NAME-resnet18.safetensors"
STEPS=${MCR_STEPS:-1000}
cd "$ROOT"

# Two runs may share the data: the first to get the lock records it, the other waits.
mkdir -p "$ROOT/runs"
(
  flock 9
  if [ "$(ls "$DATA"/*.mcap 2>/dev/null | wc -l)" -ne 300 ]; then
    resume=(); [ -f "$DATA/dataset.json" ] && resume=(--resume)
    "$MCR" dataset --episodes 300 --first-seed 20000 --out "$DATA" "${resume[@]}"
  fi
) 9>"$ROOT/runs/.pretrain-data.lock"
resume=(); [ -f "${RUN%.safetensors}.pretrain/curves.json" ] && resume=(--resume)
"$MCR" pretrain --data "$DATA" --backbone resnet18 --out "$RUN" --steps "$STEPS" --batch 16 --lr 3e-4 \
  --objectives "$OBJECTIVES" --seed 0 --checkpoint-every 25 --threads "${MCR_THREADS:-0}" \
  --precision "${MCR_PRECISION:-auto}" "${resume[@]}"
"$ROOT/.venv/bin/python" "$ROOT/scripts/encoder_provenance.py" "$RUN" "$RUN" "$(git rev-parse --short HEAD)" >/dev/null
echo "[pretrain] $NAME: $RUN (provenance beside it)" >&2
