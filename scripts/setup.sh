#!/usr/bin/env bash
# Sets up everything mcr needs on a Debian machine and builds the release binary.
#
# Idempotent: what it downloads and builds is cached outside the checkout (in $MCR_CACHE, default
# ~/.cache/mcr, keyed by the pinned versions and the toolchain) and linked in through git-ignored
# paths (.venv, target, .cargo/config.toml), so a second run, or a fresh clone on the same
# machine, takes seconds plus the build of mcr itself.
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
# libav*-dev libswscale-dev: LeRobot datasets' videos (AV1 through dav1d, H.264, HEVC) decoded with
#   FFmpeg's libraries (the ffmpeg-next crate); libclang-dev: its bindings are generated at build.
APT_PACKAGES=(build-essential pkg-config ca-certificates iproute2 util-linux libegl1 libegl-mesa0 libgl1-mesa-dri tmux
  libavcodec-dev libavformat-dev libavutil-dev libswscale-dev libclang-dev)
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
SITE="$VENV/lib/python3.11/site-packages"
ln -sfn libmujoco.so.3.17.0 "$SITE/mujoco/libmujoco.so"
ln -sfn "$VENV" "$ROOT/.venv"

# --- RustDDS with mcr's change (patches/) -------------------------------------------------------
# The release Cargo.lock pins, as crates.io publishes it (cargo verifies its checksum), with
# patches/rustdds-bounded-reassembly.patch applied, kept in the cache under the patch's hash;
# .cargo/config.toml's [patch.crates-io] points at it below. The path is the cache's, the same in
# every clone, so clones share the build above it.
RUSTDDS_VERSION=$(awk '$0 == "name = \"rustdds\"" { getline; gsub(/"/, "", $3); print $3 }' "$ROOT/Cargo.lock")
[ -n "$RUSTDDS_VERSION" ] || { say "Cargo.lock pins no rustdds: nothing to patch"; exit 1; }
PATCH="$ROOT/patches/rustdds-bounded-reassembly.patch"
RUSTDDS="$CACHE/rustdds-$RUSTDDS_VERSION-$(sha256sum < "$PATCH" | cut -c1-16)"
if [ ! -f "$RUSTDDS/.mcr-patched" ]; then
  say "patching RustDDS $RUSTDDS_VERSION from crates.io with $(basename "$PATCH")"
  fetch="$CACHE/rustdds-fetch"
  mkdir -p "$fetch/src"
  printf '[package]\nname = "rustdds-fetch"\nversion = "0.0.0"\nedition = "2021"\n[dependencies]\nrustdds = "=%s"\n' \
    "$RUSTDDS_VERSION" > "$fetch/Cargo.toml"
  : > "$fetch/src/lib.rs"
  cargo fetch -q --manifest-path "$fetch/Cargo.toml"
  crate=$(ls -1 "${CARGO_HOME:-$HOME/.cargo}"/registry/cache/*/"rustdds-$RUSTDDS_VERSION.crate" | head -n 1)
  rm -rf "$RUSTDDS.tmp" && mkdir -p "$RUSTDDS.tmp"
  tar -xzf "$crate" -C "$RUSTDDS.tmp" --strip-components=1
  if ! (cd "$RUSTDDS.tmp" && git apply --check "$PATCH" 2>/dev/null); then
    say "$(basename "$PATCH") does not apply to RustDDS $RUSTDDS_VERSION (the version Cargo.lock pins); remake it against that release (the patch says how)"
    rm -rf "$RUSTDDS.tmp"
    exit 1
  fi
  (cd "$RUSTDDS.tmp" && git apply "$PATCH")
  touch "$RUSTDDS.tmp/.mcr-patched"
  rm -rf "$RUSTDDS" && mv "$RUSTDDS.tmp" "$RUSTDDS"
fi

# --- One build shared by every checkout on this machine ---------------------------------------
# A fresh clone (CI's, a second worktree) reuses the build the last one made instead of spending
# 20-40 minutes on the ≈600 dependencies again: `target` links to a folder in the cache keyed by
# the toolchain and the Python environment (the libtorch and libmujoco the build links). The
# lockfile is left out of the key on purpose: cargo rebuilds exactly what a changed lockfile
# changes. The native-library paths cargo passes to the build scripts are the cache's absolute
# ones, the same in every clone (a per-clone path would re-run torch-sys's C++ build and every
# crate above it); build.rs puts them into the binaries' rpath, so they are found the same way
# from every checkout (mcr's own build does name its checkout: see "The release binary").
toolchain=$(rustc -vV | sha256sum | cut -c1-16)
TARGET="$CACHE/target-$toolchain-$key"
mkdir -p "$TARGET"
if [ -e "$ROOT/target" ] && [ ! -L "$ROOT/target" ]; then
  say "leaving the checkout's own target/ folder as it is (remove it to share the cached build)"
else
  ln -sfn "$TARGET" "$ROOT/target"
fi
touch "$TARGET"
# Builds for other toolchains or environments: keep the newest other one, remove the rest (each
# is several GB).
for old in $(ls -1dt "$CACHE"/target-* | grep -vxF "$TARGET" | tail -n +2 || true); do
  say "removing the stale build $old"
  rm -rf "$old"
done
mkdir -p "$ROOT/.cargo"
cat > "$ROOT/.cargo/config.toml" <<TOML
# Written by scripts/setup.sh (git-ignored): where the build finds the native libraries, the
# cache's Python environment (the same path for every checkout, so they share one build).
# torch-sys reads LIBTORCH at build time, mujoco-rs MUJOCO_DYNAMIC_LINK_DIR; build.rs adds both
# to the binaries' rpath, so nothing needs LD_LIBRARY_PATH at run time.
[env]
LIBTORCH = "$SITE/torch"
MUJOCO_DYNAMIC_LINK_DIR = "$SITE/mujoco"

# RustDDS with mcr's bound on fragment reassembly (patches/rustdds-bounded-reassembly.patch).
[patch.crates-io]
rustdds = { path = "$RUSTDDS" }
TOML

# --- The release binary ---------------------------------------------------------------------
say "building mcr (release; a clean build takes about 20 minutes on 2 cores, a clone of a built checkout on this machine about 2)"
cd "$ROOT"
# Cargo judges mcr's own build fresh by its files' times, not by which checkout they are in: a
# checkout whose files are older than another checkout's build of mcr would run that build (its
# code, and its path in CARGO_MANIFEST_DIR, where the tests find launch_configs/). So mcr itself
# is rebuilt whenever the checkout that last built it into this target folder was another one.
built_by="$ROOT/target/.mcr-checkout"
last=$(cat "$built_by" 2>/dev/null || true)
if [ "$last" != "$ROOT" ] && [ -d "$ROOT/target/release" ]; then
  say "$(readlink -f "$ROOT/target") holds mcr as built in ${last:-a checkout it does not name}: rebuilding mcr itself here"
  cargo clean --release --locked -p mcr
fi
echo "$ROOT" > "$built_by"
cargo build --release --locked
say "ready: $ROOT/target/release/mcr"
