#!/usr/bin/env bash
# Policy-step latency, mcr against a PyTorch reference doing the same work, in one run on the
# same machine: prints both tables and the ratio of medians (reference / mcr; > 1 means mcr is
# faster), each mcr precision against PyTorch's at the same precision (bf16 against fp32, which
# is what PyTorch users run on CPUs). Extra arguments go to `mcr bench policy` (e.g. --encoder
# FILE, --runs 200, --precision fp32,int8); MCR_BACKBONE picks the backbone of both.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
BACKBONE=${MCR_BACKBONE:-resnet50}
"$MCR" bench policy --device cpu --backbone "$BACKBONE" --json "$out/mcr.json" "$@"
precisions=$("$PY" -c 'import json,sys; print(",".join(sorted({"int8" if r["precision"] == "int8" else "fp32" for r in json.load(open(sys.argv[1]))["results"]})))' "$out/mcr.json")
echo
echo "PyTorch $("$PY" -c 'import torch; print(torch.__version__)') reference ($precisions; same frame size, batch 1):"
"$PY" "$ROOT/scripts/bench_policy_reference.py" --backbone "$BACKBONE" --precision "$precisions" > "$out/ref.json"
"$PY" - "$out/mcr.json" "$out/ref.json" <<'PY'
import json, sys
mcr, ref = (json.load(open(p)) for p in sys.argv[1:3])
print(f"medians; ratio = PyTorch / mcr at the same precision (> 1: mcr is faster)")
print(f"{'mcr':>9} {'threads':>7}  {'stage':<10} {'mcr':>9} {'pytorch':>9} {'ratio':>7}")
for m in mcr["results"]:
    same = "int8" if m["precision"] == "int8" else "fp32"
    r = next((r for r in ref["results"] if r["threads"] == m["threads"] and r["precision"] == same), None)
    if r is None:
        continue
    for stage in ["preprocess", "encoder", "head", "total"]:
        a, b = m[stage]["median_ms"], r[stage]["median_ms"]
        print(f"{m['precision']:>9} {m['threads']:>7}  {stage:<10} {a:>7.2f}ms {b:>7.2f}ms {b / a:>6.2f}x")
by = {(m["precision"], m["threads"]): m for m in mcr["results"]}
for (precision, threads), m in by.items():
    fp32 = by.get(("fp32", threads))
    if precision != "fp32" and fp32:
        a, b = m["encoder"]["median_ms"], fp32["encoder"]["median_ms"]
        print(f"mcr {precision} encoder median at {threads} thread(s): {a:.2f} ms = {a / b:.2f} x mcr fp32's {b:.2f} ms")
PY
