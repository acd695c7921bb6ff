#!/usr/bin/env bash
# The README's first command: set everything up, then run the main job on the embedded default.
#
# At this stage of mcr the main job is the policy benchmark on generated encoder weights (it
# names them as such); with converted MCR weights in policies/encoders/ it uses those.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
args=()
[ -f "$ROOT/policies/encoders/mcr_resnet50.safetensors" ] && args=(--encoder "$ROOT/policies/encoders/mcr_resnet50.safetensors")
exec "$ROOT/target/release/mcr" bench policy "${args[@]}"
