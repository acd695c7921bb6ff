#!/usr/bin/env bash
# The README's first command: set everything up, then run the main job on the embedded default,
# the MuJoCo stand-in in place of the robot: the paper's loop for Lift.
#
#   1. the scripted expert records 30 demos in the stand-in    (mcr collect)
#   2. the head is trained on frozen-encoder features           (mcr train)
#   3. 10 rollouts from start conditions no demo used           (mcr eval) → the success table
#
# The encoder is MCR's when policies/encoders/mcr_resnet50.safetensors exists (see README: The
# MCR weights): the paper's setup, over the task's full start ranges. Otherwise a randomly
# initialised, frozen ResNet-50, which the output names as the fallback it is. Random features
# say too little about where the bag is to generalise over the full ranges from 30 demos
# (0 / 10), so the fallback resets the scene within a quarter of them (--spread 0.25) and trains
# at lr 1e-3, since the paper's 1e-4 leaves the head underfit after 1,500 steps. Everything
# lands in runs/lift/ (git-ignored). MCR_DEMOS, MCR_TRIALS, MCR_EPOCHS, MCR_SPREAD and MCR_LR
# override the sizes and those two choices.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
MCR="$ROOT/target/release/mcr"
RUN="$ROOT/runs/lift"
DEMOS=${MCR_DEMOS:-30}
TRIALS=${MCR_TRIALS:-10}
EPOCHS=${MCR_EPOCHS:-300}
MCR_WEIGHTS="$ROOT/policies/encoders/mcr_resnet50.safetensors"
cd "$ROOT"
say() { printf '\n[main job] %s\n' "$*"; }
started=$(date +%s)

if [ -f "$MCR_WEIGHTS" ]; then
  encoder=(--encoder "$MCR_WEIGHTS")
  SPREAD=${MCR_SPREAD:-1}
  LR=${MCR_LR:-1e-4}
  about="MCR features ($MCR_WEIGHTS)"
else
  encoder=(--random-encoder resnet50)
  SPREAD=${MCR_SPREAD:-0.25}
  LR=${MCR_LR:-1e-3}
  about="NO MCR WEIGHTS in policies/encoders/, so the encoder is the FALLBACK: a randomly initialised, frozen ResNet-50, with the scene reset within $SPREAD of the task's start ranges (expect lower success than the paper's)"
fi

say "1/3 collecting $DEMOS scripted lift demos in the stand-in (start spread $SPREAD) → $RUN/demos"
rm -rf "$RUN/demos"/*.mcap "$RUN/policy"
"$MCR" collect --task lift --episodes "$DEMOS" --spread "$SPREAD" --out "$RUN/demos"

say "2/3 training the head (lr $LR): $about"
"$MCR" train --demos "$RUN/demos" "${encoder[@]}" --out "$RUN/policy" --epochs "$EPOCHS" --lr "$LR" --threads 2

say "3/3 $TRIALS rollouts in the stand-in from held-out start conditions (seeds 0..$((TRIALS - 1)); the demos used 1000..)"
"$MCR" eval --task lift --policy "$RUN/policy" --trials "$TRIALS" --seed 0 --spread "$SPREAD" --threads 2
say "done in $(( $(date +%s) - started )) s; demos, policy bundle, training report (loss.png) and per-trial logs are in $RUN"
