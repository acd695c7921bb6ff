#!/usr/bin/env bash
# Rebuilds the embedded default encoder, policies/encoders/standin-mcr-resnet18.safetensors, the
# way it was made (docs/results.md: "The stand-in's own MCR encoder"): scripts/pretrain-encoder.sh with
# MCR's three objectives (300 stand-in episodes, ResNet-18, 1,000 steps of 16 × 5 frames, lr
# 3e-4, seed 0 → runs/pretrain/mcr-resnet18.*), then the encoder and its provenance copied into
# policies/encoders/. Stopped, it resumes from its last checkpoint; see that script for times.
# MCR_STEPS and MCR_THREADS override the step count and libtorch's threads.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
RUN="$ROOT/runs/pretrain/mcr-resnet18.safetensors"
DEST="$ROOT/policies/encoders/standin-mcr-resnet18.safetensors"
"$ROOT/scripts/pretrain-encoder.sh" mcr dyn,act,tcl
cp "$RUN" "$DEST"
"$ROOT/.venv/bin/python" "$ROOT/scripts/encoder_provenance.py" "$RUN" "$DEST" "$(git -C "$ROOT" rev-parse --short HEAD)"
