#!/usr/bin/env bash
# Reading LeRobot datasets, in one run, each figure beside its reference:
#
#   1. decoding: `mcr bench lerobot` (FFmpeg's libraries) beside PyAV with lerobot's frame
#      selection (tests/python/lerobot_fixture.py bench), on a DROID-shaped dataset that
#      lerobot's own writer makes (16 episodes of 100 frames, two 180x320 AV1 cameras, 15 fps):
#      whole episodes, and pre-training's samples (five frames of a random episode);
#   2. pre-training: `mcr pretrain` seconds a step on that dataset beside the same run on 16 of
#      mcr's own episodes (mcr dataset), ResNet-18, batch 16 x 5 frames, mean of 5 steps after a
#      warm-up; the ratio;
#   3. opening: the dataset's episode index grown to 10,000 episodes, opened by mcr;
#   4. memory: pre-training's peak resident memory on 16 and on 64 LeRobot episodes.
#
#   scripts/bench-lerobot.sh [THREADS]     libtorch threads for pre-training (default 2)
#
# Nothing else should run beside it (two libtorch processes on two cores slow each other by far
# more than their share). The datasets are made once into runs/bench-lerobot (a few minutes).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
FIXTURE="$ROOT/tests/python/lerobot_fixture.py"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
THREADS=${1:-2}
WORK="$ROOT/runs/bench-lerobot"
CAMERA=observation.images.exterior_1_left
mkdir -p "$WORK"
export HF_HUB_OFFLINE=1
for n in 16 64; do
  if [ ! -f "$WORK/droid-$n/meta/info.json" ]; then
    rm -rf "$WORK/droid-$n"
    echo "[bench] writing a DROID-shaped dataset of $n episodes with lerobot's writer" >&2
    "$PY" "$FIXTURE" droid "$WORK/droid-$n" "$n" 100 >/dev/null 2>&1
  fi
done
if [ "$(ls "$WORK/mcr-16"/*.mcap 2>/dev/null | wc -l)" -ne 16 ]; then
  rm -rf "$WORK/mcr-16"
  "$MCR" dataset --episodes 16 --first-seed 20000 --out "$WORK/mcr-16" >/dev/null
fi

echo "== decoding (mcr: one decoder thread; PyAV: its default, FFmpeg's automatic threads, as lerobot runs it)"
"$MCR" bench lerobot "$WORK/droid-16" --camera "$CAMERA" --episodes 8 --samples 64 --json "$WORK/mcr-decode.json" >/dev/null
"$PY" "$FIXTURE" bench "$WORK/droid-16" "$CAMERA" 8 64 > "$WORK/pyav-decode.json"
"$PY" - "$WORK/mcr-decode.json" "$WORK/pyav-decode.json" <<'PY'
import json, sys
m, p = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
for key, what in [("whole_episode_frames_per_s", "whole episodes"), ("sample_frames_per_s", "5-frame samples")]:
    print(f"{what}: mcr {m[key]:.0f} frames/s, PyAV (lerobot's selection) {p[key]:.0f} frames/s; mcr / PyAV = {m[key] / p[key]:.2f}")
PY

echo "== pre-training (ResNet-18, batch 16 x 5 frames, $THREADS threads)"
step() {  # data out → mean seconds a step over steps 2-6
  rm -rf "$2" "${2%.safetensors}.pretrain"
  "$MCR" pretrain --data "$1" --backbone resnet18 --out "$2" --steps 6 --batch 16 --lr 3e-4 --seed 0 \
    --checkpoint-every 1000 --threads "$THREADS" --camera "$CAMERA" >/dev/null 2>&1
  "$PY" -c 'import json,sys; c=json.load(open(sys.argv[1])); s=c["step_seconds"][1:]; b=c["batch_seconds"][1:]; print(f"{sum(s)/len(s):.3f} {sum(b)/len(b):.3f}")' \
    "${2%.safetensors}.pretrain/curves.json"
}
read -r own own_wait < <(step "$WORK/mcr-16" "$WORK/enc-mcr.safetensors")
read -r lr lr_wait < <(step "$WORK/droid-16" "$WORK/enc-droid.safetensors")
"$PY" -c "import sys; o,l,ow,lw=map(float,sys.argv[1:]); print(f'mcr episodes: {o:.2f} s a step ({ow:.3f} s waiting for the batch); LeRobot (AV1 video): {l:.2f} s a step ({lw:.3f} s waiting); LeRobot speed / own = {o / l:.2f}')" "$own" "$lr" "$own_wait" "$lr_wait"

echo "== opening 10,000 episodes"
rm -rf "$WORK/droid-10k"
cp -r "$WORK/droid-16" "$WORK/droid-10k"
"$PY" "$FIXTURE" many "$WORK/droid-10k" 10000
"$MCR" bench lerobot "$WORK/droid-10k" --episodes 0 --samples 0 | sed 's/; 0 whole.*//'

echo "== peak memory of pre-training (2 steps, batch 16)"
for data in "droid-16" "droid-64" "mcr-16"; do
  "$PY" - "$MCR" "$WORK/$data" "$WORK/enc-mem.safetensors" "$CAMERA" <<'PY'
import os, resource, subprocess, sys, shutil
mcr, data, out, camera = sys.argv[1:]
shutil.rmtree(out[:-len(".safetensors")] + ".pretrain", ignore_errors=True)
subprocess.run([mcr, "pretrain", "--data", data, "--out", out, "--steps", "2", "--batch", "16", "--checkpoint-every", "1000",
                "--threads", "1", "--camera", camera], check=True, capture_output=True)
size = sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(data) for f in fs)
print(f"{os.path.basename(data)} ({size / 1e6:.0f} MB on disk): peak resident memory {resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024:.0f} MB")
PY
done
