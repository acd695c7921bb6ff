#!/usr/bin/env bash
# Sets up everything mcr needs on a Debian machine and builds the release binary.
#
# Idempotent: what it downloads is cached outside the checkout (in $MCR_CACHE, default
# ~/.cache/mcr, keyed by the pinned versions) and linked in through git-ignored paths, so a second
# run, or a fresh clone on the same machine, takes seconds plus the cargo build.
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
CACHE=${MCR_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/mcr}
PYTHON=${MCR_PYTHON:-python3}
say() { echo "[setup] $*" >&2; }

# --- Debian packages ------------------------------------------------------------------------
# build-essential: torch-sys compiles its C++ shim against libtorch.
# iproute2 + util-linux: the DDS tests run in a private network namespace (ip, unshare).
# libegl1 libegl-mesa0 libgl1-mesa-dri: the MuJoCo stand-in renders offscreen with EGL on Mesa.
# tmux: the teleop test drives `mcr teleop` in a real terminal.
APT_PACKAGES=(build-essential pkg-config ca-certificates iproute2 util-linux libegl1 libegl-mesa0 libgl1-mesa-dri tmux)
missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "ok installed" || missing+=("$p")
done
if ((${#missing[@]})); then
  say "installing Debian packages: ${missing[*]}"
  SUDO=(); [ "$(id -u)" -eq 0 ] || SUDO=(sudo)
  "${SUDO[@]}" apt-get update -q
  DEBIAN_FRONTEND=noninteractive "${SUDO[@]}" apt-get install -y -q --no-install-recommends "${missing[@]}"
fi

# --- Python venv: libtorch + reference packages -----------------------------------------------
pyver=$("$PYTHON" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
if [ "$pyver" != "3.11" ]; then
  say "need Python 3.11 (found $pyver at $(command -v "$PYTHON")); set MCR_PYTHON to a python3.11"
  exit 1
fi
VENV="$CACHE/venv-py311"
key=$(cat "$ROOT/scripts/requirements.txt" "$ROOT/scripts/requirements-nodeps.txt" | sha256sum | cut -c1-16)
if [ "$(cat "$VENV/.mcr-key" 2>/dev/null)" != "$key" ]; then
  if [ ! -x "$VENV/bin/python" ]; then
    say "creating the Python environment in $VENV (torch is a ~3 GB download, a few minutes)"
    mkdir -p "$CACHE"
    "$PYTHON" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip
  else
    # Pinned versions: pip keeps what already matches, so a changed requirement costs only itself.
    say "updating the Python environment in $VENV to the changed requirements"
  fi
  "$VENV/bin/python" -m pip install --progress-bar on -r "$ROOT/scripts/requirements.txt"
  "$VENV/bin/python" -m pip install -q --no-deps -r "$ROOT/scripts/requirements-nodeps.txt"
  echo "$key" > "$VENV/.mcr-key"
else
  say "Python environment up to date ($VENV)"
fi
# mujoco-rs links -lmujoco; the wheel ships only the versioned file.
MJ_DIR="$VENV/lib/python3.11/site-packages/mujoco"
ln -sfn libmujoco.so.3.17.0 "$MJ_DIR/libmujoco.so"
# .cargo/config.toml points LIBTORCH and MUJOCO_DYNAMIC_LINK_DIR into .venv; build.rs puts those
# paths into every binary's rpath.
ln -sfn "$VENV" "$ROOT/.venv"

# --- The release binary ---------------------------------------------------------------------
say "building mcr (release; a clean build takes about 20 minutes on 2 cores)"
cd "$ROOT"
cargo build --release --locked
say "ready: $ROOT/target/release/mcr"
