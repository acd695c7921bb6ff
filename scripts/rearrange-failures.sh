#!/usr/bin/env bash
# Where a rearrange policy's failures go wrong: its held-out trials sorted by kind (mcr eval
# writes the kind of each failed trial into trials.jsonl: never reaches the handle, closes off
# the bar, never closes, slips while lifting, never lifts, drops in carry, misses the spot, does
# not let go, times out), with the median tool turn each kind commanded in the 3 s after the
# gripper first closed (the demos turn before the grasp, never after); then one rerun recording
# per kind, of that kind's first trial, to look at (`rerun FILE.rrd`); then where the pots that
# were set down on the stove ended against their spots (placement.json): the spot of each seed
# is where the scripted expert, replayed on the same seed (mcr collect, once, into OUT/expert),
# lets go of the pot. For the pots within 6 cm of their spots, per axis: the slope of pot
# against spot (1: the policy tracks the spot; 0: it sets every pot down at the same place),
# the mean offset and the scatter beyond the slope.
#
#   scripts/rearrange-failures.sh POLICY [OUT]     OUT defaults to runs/rearrange-failures
#
#   MCR_TRIALS=30   held-out trials (seeds 0 … N-1, as scripts/paper-table.sh uses)
#   MCR_THREADS=2   libtorch threads
# Reuses the trials of an earlier run when they hold MCR_TRIALS trials with failure kinds:
# POLICY/eval/trials.jsonl (mcr eval's default) or POLICY/../eval/trials.jsonl (where
# scripts/paper-table.sh puts them); otherwise runs them into OUT.
set -euo pipefail
[ $# -ge 1 ] || { sed -n '2,20p' "${BASH_SOURCE[0]}"; exit 2; }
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
import collections, json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
kinds = collections.OrderedDict()
for r in rows:
    if not r["success"]:
        kinds.setdefault(r.get("failure", "unsorted"), []).append(r["seed"])
by_seed = {r["seed"]: r for r in rows}
def turned(seeds):
    # The tool turn each trial commanded in the 3 s after its first close (older logs lack it).
    t = [by_seed[s].get("turn_after_close_rad") for s in seeds]
    t = [x for x in t if x is not None]
    return f", turned after closing: median {statistics.median(t):.2f} rad" if t else ""
ok = [r["seed"] for r in rows if r["success"]]
print(f"# {len(ok)} / {len(rows)} succeeded{turned(ok)}", file=sys.stderr)
for kind, seeds in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
    print(f"{kind}\t{seeds[0]}\t{len(seeds)}\t{' '.join(map(str, seeds))}")
    print(f"#   {kind}: {len(seeds)} (seeds {', '.join(map(str, seeds))}){turned(seeds)}", file=sys.stderr)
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

# The expert's episodes on the trials' seeds: its flange at the end, straight above the pot it set
# down on the spot (to within the 3 mm its set-down aims for) and let go, marks each seed's spot.
# Seeds 0 up to the highest trial's, so reused trials from other seeds find their episodes too.
n=$("$PY" -c 'import json,sys; print(1 + max(json.loads(l)["seed"] for l in open(sys.argv[1]) if l.strip()))' "$trials")
if [ "$(ls "$OUT"/expert/*.mcap 2>/dev/null | wc -l)" -ne "$n" ]; then
  rm -rf "$OUT/expert"
  "$MCR" collect --task rearrange --episodes "$n" --first-seed 0 --out "$OUT/expert" >/dev/null
fi
"$PY" - "$trials" "$OUT/expert" "$OUT/placement.json" <<'PY'
import json, math, sys
from pathlib import Path
import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

trials = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
NEAR_M = 0.06
STANDING_Z_M = 0.02 + 0.035
rows = []
for t in trials:
    episode = Path(sys.argv[2]) / f"rearrange_{t['seed']:05d}.mcap"
    with open(episode, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        *_, (_, _, _, last) = reader.iter_decoded_messages(topics=["/mcr/ee_pose"])
    spot = (last.pose.position.x, last.pose.position.y)
    x, y, z = t["final_object_position_m"]
    off = math.hypot(x - spot[0], y - spot[1])
    # On the stove: the pot's centre at its half height (0.035 m) above the stove's top (0.02 m,
    # src/sim/task/rearrange.rs), near the spot.
    on_stove = abs(z - STANDING_Z_M) < 0.005 and off < 0.15
    rows.append({"seed": t["seed"], "success": t["success"], "failure": t.get("failure"),
                 "spot_m": spot, "pot_m": [x, y], "off_spot_m": off, "on_stove": on_stove})
down = [r for r in rows if r["on_stove"]]
# The fit takes the near set-downs only: two pots put down at the stove's far edge would set
# the slope by themselves.
near = [r for r in down if r["off_spot_m"] < NEAR_M]
fit = {}
if len(near) >= 3:
    spots, pots = np.array([r["spot_m"] for r in near]), np.array([r["pot_m"] for r in near])
    for k, axis in enumerate("xy"):
        s, p = spots[:, k] - spots[:, k].mean(), pots[:, k] - pots[:, k].mean()
        slope = float((s * p).sum() / (s * s).sum())
        fit[axis] = {"slope": slope, "r": float(np.corrcoef(s, p)[0, 1]),
                     "bias_m": float((pots[:, k] - spots[:, k]).mean()),
                     "spot_sd_m": float(s.std()), "residual_sd_m": float((p - slope * s).std())}
json.dump({"trials": rows, "set_down_on_stove": len(down), "near_m": NEAR_M, "near": len(near), "fit": fit},
          open(sys.argv[3], "w"), indent=1)
print(f"# {len(down)} pots set down upright on the stove, {len(near)} of them within {100 * NEAR_M:.0f} cm of "
      "their spots; off their spots (cm): "
      + ", ".join(f"seed {r['seed']} {100 * r['off_spot_m']:.1f}" for r in down), file=sys.stderr)
for axis, f in fit.items():
    print(f"#   {axis}: the near ones follow the spot with slope {f['slope']:.2f} (r {f['r']:.2f}), "
          f"{100 * f['bias_m']:+.1f} cm off on average, {100 * f['residual_sd_m']:.1f} cm sd beyond that "
          f"(the spots spread {100 * f['spot_sd_m']:.1f} cm sd)", file=sys.stderr)
PY
echo "[failures] placement against each seed's spot: $OUT/placement.json" >&2
