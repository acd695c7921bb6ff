#!/usr/bin/env bash
# The README's first command: set everything up, then run the main job on the embedded default,
# the MuJoCo stand-in in place of the robot: the paper's loop for Lift, over the task's full start
# ranges.
#
#   1. the scripted expert records 30 demos in the stand-in    (mcr collect)
#   2. the head is trained on frozen-encoder features           (mcr train)
#   3. 10 rollouts from start conditions no demo used           (mcr eval) → the success table
#
# The encoder is, in order of preference:
#   - the authors' MCR ResNet-50, when converted into policies/encoders/mcr_resnet50.safetensors
#     (docs/results.md: The MCR weights); head lr 1e-4 as in the paper;
#   - otherwise the stand-in's own MCR encoder, policies/encoders/standin-mcr-resnet18.safetensors:
#     a ResNet-18 that mcr pretrain made with the paper's objectives from robot data recorded in
#     the stand-in (docs/results.md: The stand-in's own MCR encoder); head lr 1e-3, since 300 epochs of 30
#     demos are only 1,500 steps.
# Everything lands in runs/lift/ (git-ignored). MCR_DEMOS, MCR_TRIALS, MCR_EPOCHS, MCR_LR and
# MCR_ENCODER (an encoder file, or random:resnet18 for the random-init baseline) override them.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
MCR="$ROOT/target/release/mcr"
RUN="$ROOT/runs/lift"
DEMOS=${MCR_DEMOS:-30}
TRIALS=${MCR_TRIALS:-10}
EPOCHS=${MCR_EPOCHS:-300}
MCR_WEIGHTS="$ROOT/policies/encoders/mcr_resnet50.safetensors"
STANDIN="$ROOT/policies/encoders/standin-mcr-resnet18.safetensors"
cd "$ROOT"
say() { printf '\n[main job] %s\n' "$*"; }
started=$(date +%s)

if [ -n "${MCR_ENCODER:-}" ]; then
  ENCODER=$MCR_ENCODER; LR=${MCR_LR:-1e-3}; about="the encoder you chose ($MCR_ENCODER)"
elif [ -f "$MCR_WEIGHTS" ]; then
  ENCODER=$MCR_WEIGHTS; LR=${MCR_LR:-1e-4}; about="the authors' MCR ResNet-50 ($MCR_WEIGHTS)"
else
  ENCODER=$STANDIN; LR=${MCR_LR:-1e-3}
  about="the stand-in's own MCR encoder ($STANDIN: pre-trained by mcr pretrain on robot data from the same simulated cell, not DROID; the authors' weights are not in policies/encoders/)"
fi
case $ENCODER in
  random:*) encoder=(--random-encoder "${ENCODER#random:}") ;;
  *) [ -f "$ENCODER" ] || { echo "no encoder at $ENCODER; scripts/pretrain-default.sh rebuilds the stand-in's" >&2; exit 1; }
     encoder=(--encoder "$ENCODER") ;;
esac

say "1/3 collecting $DEMOS scripted lift demos in the stand-in (full start ranges) → $RUN/demos"
rm -rf "$RUN/demos"/*.mcap "$RUN/policy"
"$MCR" collect --task lift --episodes "$DEMOS" --out "$RUN/demos"

say "2/3 training the head (lr $LR) on $about"
"$MCR" train --demos "$RUN/demos" "${encoder[@]}" --out "$RUN/policy" --epochs "$EPOCHS" --lr "$LR" --threads 2

say "3/3 $TRIALS rollouts in the stand-in from held-out start conditions (seeds 0..$((TRIALS - 1)); the demos used 1000..)"
"$MCR" eval --task lift --policy "$RUN/policy" --trials "$TRIALS" --seed 0 --threads 2
say "done in $(( $(date +%s) - started )) s; demos, policy bundle, training report (loss.png) and per-trial logs are in $RUN"
