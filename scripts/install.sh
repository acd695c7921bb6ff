#!/usr/bin/env bash
# Install the built mcr into PREFIX, whole: the binary (PREFIX/bin/mcr), the native libraries it
# runs on (PREFIX/lib: libtorch with its CUDA libraries, libmujoco) and its own files
# (PREFIX/share/mcr: launch_configs, calib, policies). The binary looks for its libraries in
# this machine's cache first, then in PREFIX/lib, and for its default configs in the working
# directory, then PREFIX/share/mcr (or MCR_HOME): so PREFIX can be copied to the robot PC (same
# CPU architecture, glibc 2.34 or newer) and run from any path and any working directory.
#
#   scripts/install.sh PREFIX      after scripts/setup.sh; rerun after each build
#
# On the same filesystem the libraries are hard links (no space, instant); elsewhere copies
# (about 4 GB: the CUDA build of libtorch). Python-backed commands (quantize, the viewer) still
# need scripts/setup.sh's environment.
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
PREFIX=${1:?usage: scripts/install.sh PREFIX}
MCR="$ROOT/target/release/mcr"
SITE=$(echo "$ROOT"/.venv/lib/python3*/site-packages)
[ -x "$MCR" ] || { echo "[install] no $MCR: run scripts/setup.sh first" >&2; exit 1; }
[ -d "$SITE/torch/lib" ] || { echo "[install] no libtorch in $SITE: run scripts/setup.sh first" >&2; exit 1; }
mkdir -p "$PREFIX"/bin "$PREFIX"/lib "$PREFIX"/share/mcr
PREFIX=$(cd "$PREFIX" && pwd)
# Hard links where the filesystem allows, else copies; a rerun replaces what an earlier one made.
place() { rm -rf "$2"; cp -al "$1" "$2" 2>/dev/null || cp -a "$1" "$2"; }
mkdir -p "$PREFIX/lib/torch"
place "$SITE/torch/lib" "$PREFIX/lib/torch/lib"
# libtorch_cuda finds these at $ORIGIN/../../nvidia, which the layout keeps.
[ -d "$SITE/nvidia" ] && place "$SITE/nvidia" "$PREFIX/lib/nvidia"
mkdir -p "$PREFIX/lib/mujoco"
for so in "$SITE"/mujoco/libmujoco.so*; do place "$so" "$PREFIX/lib/mujoco/$(basename "$so")"; done
# The binary is copied: the next build replaces target/release/mcr in place.
rm -f "$PREFIX/bin/mcr" && cp "$MCR" "$PREFIX/bin/mcr"
for d in launch_configs calib policies; do rm -rf "${PREFIX:?}/share/mcr/$d" && cp -r "$ROOT/$d" "$PREFIX/share/mcr/$d"; done
"$PREFIX/bin/mcr" --version >/dev/null
echo "[install] $("$PREFIX/bin/mcr" --version) in $PREFIX ($(du -sh "$PREFIX" | cut -f1) counting hard links); run $PREFIX/bin/mcr --help" >&2
