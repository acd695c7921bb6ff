#!/usr/bin/env bash
# docs/viewing.md's picture of the rerun layout: one scripted demo collected in the stand-in, drawn
# by `mcr view` into an .rrd, and shot by rerun's own viewer in a virtual X display on Mesa's
# software Vulkan (lavapipe; its GL backend lacks a render format the viewer needs). Installs
# xvfb and mesa-vulkan-drivers when missing. Not part of the tests.
#
#   scripts/view-screenshot.sh [OUT.png]      (default docs/rerun-layout.png)
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
OUT=$(realpath -m "${1:-$ROOT/docs/rerun-layout.png}")
say() { echo "[view-screenshot] $*" >&2; }
missing=()
for p in xvfb xauth mesa-vulkan-drivers libvulkan1; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  say "installing ${missing[*]}"
  SUDO=(); [ "$(id -u)" -eq 0 ] || SUDO=(sudo)
  DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
MCR="$ROOT/target/release/mcr"
[ -x "$MCR" ] || { say "no $MCR: run scripts/setup.sh first"; exit 1; }
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$ROOT"
say "collecting one lift demo in the stand-in"
"$MCR" collect --task lift --episodes 1 --out "$work/demos"
"$MCR" view "$work/demos" --rerun "save=$work/lift.rrd"
mkdir -p "$(dirname "$OUT")"
say "rendering the viewer (software Vulkan: a minute)"
XDG_RUNTIME_DIR=$work xvfb-run -a -s "-screen 0 1600x1000x24" "$ROOT/.venv/bin/rerun" --renderer vulkan --window-size 1600x1000 --screenshot-to "$OUT" "$work/lift.rrd" 2>"$work/viewer.log" \
  || { cat "$work/viewer.log" >&2; exit 1; }
say "wrote $OUT"
