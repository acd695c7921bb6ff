#!/usr/bin/env bash
# The README's first command: set everything up, then run the main job on the embedded default,
# the MuJoCo stand-in in place of the robot: the paper's loop for Lift.
#
#   1. the scripted expert records 30 demos in the stand-in    (mcr collect)
#   2. the head is trained on frozen-encoder features           (mcr train)
#   3. 10 rollouts from start conditions no demo used           (mcr eval) → the success table
#
# The encoder is MCR's when policies/encoders/mcr_resnet50.safetensors exists (see README: The
# MCR weights); otherwise a randomly initialised, frozen ResNet-50, which the output names as
# the fallback it is. Everything lands in runs/lift/ (git-ignored). MCR_DEMOS, MCR_TRIALS and
# MCR_EPOCHS change the sizes.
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

say "1/3 collecting $DEMOS scripted lift demos in the stand-in → $RUN/demos"
rm -rf "$RUN/demos"/*.mcap "$RUN/policy"
"$MCR" collect --task lift --episodes "$DEMOS" --out "$RUN/demos"

if [ -f "$MCR_WEIGHTS" ]; then
  say "2/3 training the head on MCR features ($MCR_WEIGHTS)"
  encoder=(--encoder "$MCR_WEIGHTS")
else
  say "2/3 training the head; NO MCR WEIGHTS in policies/encoders/, so the encoder is the FALLBACK: a randomly initialised, frozen ResNet-50 (expect far lower success than the paper's)"
  encoder=(--random-encoder resnet50)
fi
"$MCR" train --demos "$RUN/demos" "${encoder[@]}" --out "$RUN/policy" --epochs "$EPOCHS" --threads 2

say "3/3 $TRIALS rollouts in the stand-in from held-out start conditions (seeds 0..$((TRIALS - 1)); the demos used 1000..)"
"$MCR" eval --task lift --policy "$RUN/policy" --trials "$TRIALS" --seed 0 --threads 2
say "done in $(( $(date +%s) - started )) s; demos, policy bundle, training report (loss.png) and per-trial logs are in $RUN"
