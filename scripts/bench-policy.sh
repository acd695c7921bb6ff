#!/usr/bin/env bash
# Policy-step latency, mcr against a PyTorch-eager reference doing the same work, in one run on
# the same machine: prints both tables and the ratio of medians (reference / mcr; > 1 means
# mcr is faster). Extra arguments go to `mcr bench policy` (e.g. --encoder FILE, --runs 200).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
"$MCR" bench policy --device cpu --json "$out/mcr.json" "$@"
echo
echo "PyTorch $("$PY" -c 'import torch; print(torch.__version__)') eager reference (same frame size, batch 1):"
"$PY" "$ROOT/scripts/bench_policy_reference.py" > "$out/ref.json"
"$PY" - "$out/mcr.json" "$out/ref.json" <<'PY'
import json, sys
mcr, ref = (json.load(open(p)) for p in sys.argv[1:3])
print(f"medians; ratio = PyTorch fp32 eager / mcr (> 1: mcr is faster)")
print(f"{'mcr':>9} {'threads':>7}  {'stage':<10} {'mcr':>9} {'pytorch':>9} {'ratio':>7}")
for m in mcr["results"]:
    r = next((r for r in ref["results"] if r["threads"] == m["threads"]), None)
    if r is None:
        continue
    for stage in ["preprocess", "encoder", "head", "total"]:
        a, b = m[stage]["median_ms"], r[stage]["median_ms"]
        print(f"{m['precision']:>9} {m['threads']:>7}  {stage:<10} {a:>7.2f}ms {b:>7.2f}ms {b / a:>6.2f}x")
PY
