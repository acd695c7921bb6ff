#!/usr/bin/env bash
# Training speed, mcr against a PyTorch reference of the same head in the same run: feature
# caching frames/s, then head training steps/s for both and their ratio (> 1: mcr is faster).
# Extra arguments go to `mcr bench train` (e.g. --backbone resnet18 --threads 1).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
"$MCR" bench train --json "$out/mcr.json" "$@"
read -r dim threads batch < <("$PY" -c "import json; m=json.load(open('$out/mcr.json')); print({'resnet18':512,'resnet34':512,'resnet50':2048}[m['backbone']], m['threads'], m['batch'])")
"$PY" "$ROOT/scripts/bench_train_reference.py" --feature-dim "$dim" --threads "$threads" --batch "$batch" > "$out/ref.json"
"$PY" - "$out/mcr.json" "$out/ref.json" <<'PY'
import json, sys
m, r = (json.load(open(p)) for p in sys.argv[1:3])
print(f"PyTorch reference head training: {r['steps_per_s']:.1f} steps/s; mcr / PyTorch = {m['steps_per_s'] / r['steps_per_s']:.2f}x")
PY
