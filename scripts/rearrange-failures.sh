#!/usr/bin/env bash
# Where a rearrange policy's failures go wrong: its held-out trials sorted by kind (mcr eval
# writes the kind of each failed trial into trials.jsonl: never reaches the handle, closes off
# the bar, never closes, slips while lifting, never lifts, drops in carry, misses the spot, does
# not let go, times out), then one rerun recording per kind, of that kind's first trial, to look
# at (`rerun FILE.rrd`).
#
#   scripts/rearrange-failures.sh POLICY [OUT]     OUT defaults to runs/rearrange-failures
#
#   MCR_TRIALS=30   held-out trials (seeds 0 … N-1, as scripts/paper-table.sh uses)
#   MCR_THREADS=2   libtorch threads
# Reuses the trials of an earlier run when they hold MCR_TRIALS trials with failure kinds:
# POLICY/eval/trials.jsonl (mcr eval's default) or POLICY/../eval/trials.jsonl (where
# scripts/paper-table.sh puts them); otherwise runs them into OUT.
set -euo pipefail
[ $# -ge 1 ] || { sed -n '2,14p' "${BASH_SOURCE[0]}"; exit 2; }
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] || { echo "no $MCR; run scripts/setup.sh first" >&2; exit 1; }
POLICY=$1 OUT=${2:-$ROOT/runs/rearrange-failures}
TRIALS=${MCR_TRIALS:-30} THREADS=${MCR_THREADS:-2}
mkdir -p "$OUT"
sorted() { [ -f "$1" ] && [ "$(wc -l < "$1")" -eq "$TRIALS" ] && grep -q '"failure"' "$1"; }
trials="$POLICY/eval/trials.jsonl"
sorted "$trials" || trials="$(dirname "$POLICY")/eval/trials.jsonl"
if ! sorted "$trials"; then
  echo "[failures] $TRIALS rearrange rollouts from seeds 0-$((TRIALS - 1))" >&2
  "$MCR" eval --task rearrange --policy "$POLICY" --trials "$TRIALS" --seed 0 --threads "$THREADS" \
    --precision fp32 --out "$OUT/eval" >/dev/null
  trials="$OUT/eval/trials.jsonl"
fi
# kind<TAB>first seed<TAB>count, one line a kind, most frequent first.
"$PY" - "$trials" > "$OUT/kinds.tsv" <<'PY'
import collections, json, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
kinds = collections.OrderedDict()
for r in rows:
    if not r["success"]:
        kinds.setdefault(r.get("failure", "unsorted"), []).append(r["seed"])
print(f"# {sum(r['success'] for r in rows)} / {len(rows)} succeeded", file=sys.stderr)
for kind, seeds in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
    print(f"{kind}\t{seeds[0]}\t{len(seeds)}\t{' '.join(map(str, seeds))}")
    print(f"#   {kind}: {len(seeds)} (seeds {', '.join(map(str, seeds))})", file=sys.stderr)
PY
while IFS=$'\t' read -r kind seed count seeds; do
  file="$OUT/${kind// /-}.rrd"
  echo "[failures] $kind: $count trial(s), seeds $seeds; recording seed $seed -> $file" >&2
  "$MCR" eval --task rearrange --policy "$POLICY" --trials 1 --seed "$seed" --threads "$THREADS" \
    --precision fp32 --out "$OUT/view-$seed" --rerun "save=$file" >/dev/null </dev/null
  again=$("$PY" -c 'import json,sys; r=json.loads(open(sys.argv[1]).readline()); print(r.get("failure", "success" if r["success"] else "unsorted"))' "$OUT/view-$seed/trials.jsonl")
  [ "$again" = "$kind" ] || echo "[failures]   (seed $seed replayed as \"$again\": the rollout is not repeatable here)" >&2
done < "$OUT/kinds.tsv"
echo "[failures] kinds and seeds: $OUT/kinds.tsv; recordings: $OUT/*.rrd" >&2
