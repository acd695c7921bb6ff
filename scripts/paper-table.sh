#!/usr/bin/env bash
# The paper's real-robot table, in the stand-in: for each encoder, one BC head per task trained on
# scripted demos (30 lift, 40 sweep, 40 rearrange; seeds 1000…; the tasks' full start ranges),
# then MCR_TRIALS rollouts per task from held-out seeds 0…; each cell with its Wilson 95 %
# interval, the pairs the intervals separate, the plot, and manipulation centricity (policy
# target, on masked demos) per cell with its correlation to success. Writes runs/table/table.md
# and docs/paper-table.png (per-trial logs under runs/table/<encoder>/<task>/).
#
#   scripts/paper-table.sh [NAME=ENCODER ...]
#     ENCODER: an encoder file (mcr pretrain's, or converted MCR weights), random:BACKBONE for a
#     randomly initialised, frozen one, or pretrain:OBJECTIVES for the stand-in encoder pre-trained
#     with those objectives like the shipped one (scripts/pretrain-encoder.sh NAME OBJECTIVES:
#     made when missing, resumed where it stopped), int8:NAME for the heads of an earlier NAME
#     on its encoder quantised by mcr quantize (calibrated on the task's demos; no centricity:
#     Grad-CAM needs the fp32 encoder's gradients), or scratch for learning from scratch (mcr
#     train --from-scratch: DrQ-v2's conv net trained with each task's head, its centricity that
#     task's encoder's).
#     Without arguments, the paper's ablation, learning from scratch and the shipped encoder in
#     int8: random=random:resnet18 lfs=scratch tcl=pretrain:tcl tcl-act=pretrain:tcl,act
#     tcl-dyn=pretrain:tcl,dyn mcr-remade=pretrain:dyn,act,tcl mcr=<the shipped encoder>
#     mcr-int8=int8:mcr
#     (mcr-remade is MCR pre-trained on this machine's data beside the ablations, so that the
#     comparison shares one data set; the shipped encoder's data were recorded on another CPU).
#   MCR_TASKS="lift sweep rearrange"  the tasks (default all three)
#   MCR_TRIALS=30                     held-out trials per cell (seeds 0 … N-1)
#   MCR_LR=1e-3                       the head's learning rate (see docs/results.md: the paper's table)
#   MCR_THREADS=2                     libtorch threads
#   MCR_FRESH=1                       redo cells already measured (by default they are kept)
#   MCR_TABLE_OUT=DIR                 measure into DIR (and its plot there) instead of runs/table
#
# Long (hours on two cores): run it at low priority and rerun it after a stop; pre-training
# and head training resume from their checkpoints, a trained head is kept (only its rollouts
# and centricity are redone), and measured cells are kept. On kernels with autogroups (Debian's),
# nice alone does not yield to other sessions; set the new session's group's nice too, from
# inside it (with job control on, setsid forks, so $! names the wrong process and
# /proc/$!/autogroup is the caller's own group):
#   setsid sh -c 'echo 19 > /proc/self/autogroup; exec nice -n 19 scripts/paper-table.sh' \
#     > runs/table.log 2>&1 < /dev/null &
# Demos are recorded once per task and shared by every encoder (runs/table/demos/<task>, with
# masks: runs/table/masked/<task>).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
OUT=${MCR_TABLE_OUT:-$ROOT/runs/table}
PNG="$ROOT/docs/paper-table.png"; [ -n "${MCR_TABLE_OUT:-}" ] && PNG="$OUT/paper-table.png"
TASKS=${MCR_TASKS:-lift sweep rearrange}
TRIALS=${MCR_TRIALS:-30}
LR=${MCR_LR:-1e-3}
THREADS=${MCR_THREADS:-2}
[ -x "$MCR" ] || { echo "no $MCR; run scripts/setup.sh first" >&2; exit 1; }
[ $# -gt 0 ] || set -- random=random:resnet18 lfs=scratch tcl=pretrain:tcl tcl-act=pretrain:tcl,act tcl-dyn=pretrain:tcl,dyn \
  mcr-remade=pretrain:dyn,act,tcl mcr="$ROOT/policies/encoders/standin-mcr-resnet18.safetensors" mcr-int8=int8:mcr
demos() { case $1 in lift) echo 30 ;; *) echo 40 ;; esac; }

for task in $TASKS; do
  for kind in demos masked; do
    d="$OUT/$kind/$task"
    n=$(demos "$task"); [ "$kind" = masked ] && n=10
    if [ "$(ls "$d"/*.mcap 2>/dev/null | wc -l)" -ne "$n" ]; then
      rm -rf "$d"
      seg=(); first=1000; [ "$kind" = masked ] && { seg=(--segmentation); first=5000; }
      "$MCR" collect --task "$task" --episodes "$n" --first-seed "$first" "${seg[@]}" --out "$d"
    fi
  done
done

names=()
for spec in "$@"; do
  name=${spec%%=*}; encoder=${spec#*=}
  names+=("$name")
  case $encoder in
    random:*) enc=(--random-encoder "${encoder#random:}") ;;
    int8:*) enc=() ;;
    scratch) enc=(--from-scratch) ;;
    pretrain:*)
      file="$ROOT/runs/pretrain/$name-resnet18.safetensors"
      # The provenance is written last: without it the run has not reached its last step.
      if [ ! -f "${file%.safetensors}.provenance.toml" ]; then
        echo "[table] $name: pre-training with ${encoder#pretrain:} (resumes where it stopped)" >&2
        "$ROOT/scripts/pretrain-encoder.sh" "$name" "${encoder#pretrain:}"
      fi
      enc=(--encoder "$file") ;;
    *) enc=(--encoder "$(cd "$(dirname "$encoder")" && pwd)/$(basename "$encoder")") ;;
  esac
  for task in $TASKS; do
    run="$OUT/$name/$task"
    if [ -z "${MCR_FRESH:-}" ] && { [ -f "$run/refused.txt" ] || { [ -f "$run/eval/trials.jsonl" ] \
      && [ "$(wc -l < "$run/eval/trials.jsonl")" -eq "$TRIALS" ] \
      && { [ -f "$run/centricity/centricity.json" ] || [ "${encoder%%:*}" = int8 ]; }; }; }; then
      echo "[table] $name: $task already measured ($run)" >&2
      continue
    fi
    precision=(--precision fp32)
    if [ "${encoder%%:*}" = int8 ]; then
      rm -rf "$run"
      base="$OUT/${encoder#int8:}/$task/policy"
      [ -f "$base/policy.toml" ] || { echo "[table] $name: no $base (list ${encoder#int8:} before $name)" >&2; exit 1; }
      echo "[table] $name: quantising the ${encoder#int8:} $task head's encoder (calibrated on the $task demos)" >&2
      mkdir -p "$run" && cp -r "$base" "$run/policy"
      # A refusal by the int8 guard is the cell's result (the table says so), not the run's end.
      if ! "$MCR" quantize --policy "$run/policy" --demos "$OUT/demos/$task" --python "$PY" 2> "$run/quantize.log" >/dev/null; then
        if ! grep -q "the int8 encoder is refused" "$run/quantize.log"; then cat "$run/quantize.log" >&2; exit 1; fi
        grep "the int8 encoder is refused" "$run/quantize.log" > "$run/refused.txt"
        echo "[table] $name: $task refused by the int8 guard ($run/refused.txt)" >&2
        continue
      fi
      precision=(--precision int8)
    elif [ -z "${MCR_FRESH:-}" ] && [ -f "$run/policy/loss.png" ]; then
      # mcr train writes the loss plot last: the head is trained; only its measurement stopped.
      echo "[table] $name: the $task head is already trained ($run/policy); measuring it" >&2
      rm -rf "$run/eval" "$run/centricity"
    else
      resume=()
      if [ -z "${MCR_FRESH:-}" ] && [ -d "$run/policy/checkpoint" ]; then resume=(--resume); else rm -rf "$run"; fi
      echo "[table] $name: training the $task head (lr $LR)${resume[*]:+, resumed from its checkpoint}" >&2
      "$MCR" train --demos "$OUT/demos/$task" "${enc[@]}" --out "$run/policy" --lr "$LR" --threads "$THREADS" \
        "${resume[@]}" >/dev/null
    fi
    echo "[table] $name: $TRIALS $task rollouts from seeds 0-$((TRIALS - 1))" >&2
    "$MCR" eval --task "$task" --policy "$run/policy" --trials "$TRIALS" --seed 0 --threads "$THREADS" "${precision[@]}" \
      --out "$run/eval" >/dev/null
    [ "${encoder%%:*}" = int8 ] && continue
    echo "[table] $name: $task centricity (policy target, masked demos)" >&2
    "$MCR" centricity --policy "$run/policy" --demos "$OUT/masked/$task" --out "$run/centricity" >/dev/null
  done
done

for spec in "$@"; do
  name=${spec%%=*}; encoder=${spec#*=}
  case $encoder in
    pretrain:*) f="$ROOT/runs/pretrain/$name-resnet18.safetensors" ;;
    random:*) continue ;;
    scratch)
      for task in $TASKS; do
        echo "[table] $name: $task encoder (trained with its head) sha256 $(sha256sum "$OUT/$name/$task/policy/encoder_lfs.safetensors" | cut -d' ' -f1)" >&2
      done
      continue ;;
    int8:*)
      for task in $TASKS; do
        [ -f "$OUT/$name/$task/refused.txt" ] && continue
        echo "[table] $name: $task int8 encoder sha256 $(sha256sum "$OUT/$name/$task/policy/encoder.int8.pt" | cut -d' ' -f1)" >&2
      done
      continue ;;
    *) f=$encoder ;;
  esac
  echo "[table] $name: $f sha256 $(sha256sum "$f" | cut -d' ' -f1)" >&2
done
echo "[table] demos: seeds from 1000 (masked from 5000); trials: seeds 0-$((TRIALS - 1)); head lr $LR" >&2
"$PY" "$ROOT/scripts/paper_table.py" "$OUT" "$PNG" "${names[@]}"
