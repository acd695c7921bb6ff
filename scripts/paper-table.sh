#!/usr/bin/env bash
# The paper's real-robot table, in the stand-in: for each encoder, one BC head per task trained on
# scripted demos (30 lift, 40 sweep, 40 rearrange; seeds 1000…; the tasks' full start ranges), then
# 10 rollouts per task from held-out seeds 0–9. Prints successes / 10, one column per encoder, and
# writes it to runs/table/table.md (per-trial logs under runs/table/<encoder>/<task>/).
#
#   scripts/paper-table.sh NAME=ENCODER [NAME=ENCODER ...]
#     ENCODER: an encoder file (mcr pretrain's, or converted MCR weights), or random:BACKBONE for a
#     randomly initialised, frozen one.
#   MCR_TASKS="lift sweep rearrange"  the tasks (default all three)
#   MCR_LR=1e-3                       the head's learning rate (see README: the paper's table)
#   MCR_THREADS=2                     libtorch threads
#   MCR_FRESH=1                       redo cells already measured (by default they are kept)
#
# Demos are recorded once per task and shared by every encoder (runs/table/demos/<task>).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
OUT="$ROOT/runs/table"
TASKS=${MCR_TASKS:-lift sweep rearrange}
LR=${MCR_LR:-1e-3}
THREADS=${MCR_THREADS:-2}
[ $# -gt 0 ] || { sed -n '2,15p' "${BASH_SOURCE[0]}"; exit 2; }
[ -x "$MCR" ] || { echo "no $MCR; run scripts/setup.sh first" >&2; exit 1; }
demos() { case $1 in lift) echo 30 ;; *) echo 40 ;; esac; }

for task in $TASKS; do
  d="$OUT/demos/$task"
  if [ "$(ls "$d"/*.mcap 2>/dev/null | wc -l)" -ne "$(demos "$task")" ]; then
    rm -rf "$d"
    "$MCR" collect --task "$task" --episodes "$(demos "$task")" --out "$d"
  fi
done

names=()
for spec in "$@"; do
  name=${spec%%=*}; encoder=${spec#*=}
  names+=("$name")
  case $encoder in
    random:*) enc=(--random-encoder "${encoder#random:}") ;;
    *) enc=(--encoder "$(cd "$(dirname "$encoder")" && pwd)/$(basename "$encoder")") ;;
  esac
  for task in $TASKS; do
    run="$OUT/$name/$task"
    if [ -z "${MCR_FRESH:-}" ] && [ -f "$run/eval/trials.jsonl" ] && [ "$(wc -l < "$run/eval/trials.jsonl")" -eq 10 ]; then
      echo "[table] $name: $task already measured ($run)" >&2
      continue
    fi
    rm -rf "$run"
    echo "[table] $name: training the $task head (lr $LR)" >&2
    "$MCR" train --demos "$OUT/demos/$task" "${enc[@]}" --out "$run/policy" --lr "$LR" --threads "$THREADS" >/dev/null
    echo "[table] $name: 10 $task rollouts from seeds 0-9" >&2
    "$MCR" eval --task "$task" --policy "$run/policy" --trials 10 --seed 0 --threads "$THREADS" --out "$run/eval" >/dev/null
  done
done

{
  printf '| task |'; for n in "${names[@]}"; do printf ' %s |' "$n"; done; echo
  printf '| --- |'; for _ in "${names[@]}"; do printf ' --- |'; done; echo
  for task in $TASKS; do
    printf '| %s |' "$task"
    for n in "${names[@]}"; do
      f="$OUT/$n/$task/eval/trials.jsonl"
      printf ' %s / %s |' "$(grep -c '"success":true' "$f" || true)" "$(wc -l < "$f")"
    done
    echo
  done
} | tee "$OUT/table.md"
