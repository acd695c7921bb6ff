#!/usr/bin/env bash
# Builds the GPU check's bundle: mcr linked against the PyTorch the project's GPU machines have
# (2.11, CUDA 13, for Python 3.12 at /opt/torch/.venv: no Rust there, nothing to fetch, at most
# 64 MiB carried), and what it needs beside it. scripts/gpu-check.sh runs the bundle there.
#
#   scripts/gpu-build.sh [OUT]          OUT defaults to runs/gpu-bundle (git-ignored)
#
#   1. the torch 2.11.0 wheel (cp312, manylinux x86_64, ~530 MB), fetched once into
#      ~/.cache/mcr/gpu for its headers and libraries; it is only linked against here;
#   2. a build tree beside it: this checkout's sources with tch / torch-sys pinned to 0.24.0 (the
#      release that binds libtorch 2.11; mcr itself uses 0.27 and libtorch 2.15), built into its
#      own target folder without rerun (the check has no viewer) and stripped;
#   3. OUT: bin/mcr, lib/libmujoco.so.3.17.0 (the machines have no MuJoCo), frames/*.jpg (stand-in
#      camera frames, as recorded, for the CUDA-vs-CPU feature check), gpu-check.sh, and
#      build.txt (versions, sizes, hashes). Must stay under 60 MiB.
#
# The first build takes 20-40 minutes on 2 cores (every dependency, in the second target folder),
# a rebuild after a change a few. The same binary's CPU path is checked here at the end, against
# the wheel's libtorch (and this checkout's CUDA 13 runtime libraries, only so that it loads).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
OUT=${1:-$ROOT/runs/gpu-bundle}
CACHE="${MCR_CACHE:-$HOME/.cache/mcr}/gpu"
TORCH_VERSION=2.11.0 TCH_VERSION=0.24.0
SITE="$ROOT/.venv/lib/python3.11/site-packages"
say() { echo "[gpu-build] $*" >&2; }
[ -x "$ROOT/.venv/bin/python" ] || { echo "no .venv; run scripts/setup.sh first" >&2; exit 1; }
mkdir -p "$CACHE"

# --- 1. libtorch 2.11 from the wheel -----------------------------------------------------------
LIBTORCH="$CACHE/libtorch-$TORCH_VERSION/torch"
if [ ! -f "$LIBTORCH/lib/libtorch_cuda.so" ]; then
  say "fetching the torch $TORCH_VERSION wheel (cp312, ~530 MB) for its headers and libraries"
  "$ROOT/.venv/bin/pip" download "torch==$TORCH_VERSION" --no-deps --python-version 3.12 \
    --platform manylinux_2_28_x86_64 --only-binary=:all: -d "$CACHE/wheel" >&2
  rm -rf "$CACHE/libtorch-$TORCH_VERSION.part"
  unzip -q "$CACHE"/wheel/torch-"$TORCH_VERSION"-*.whl 'torch/lib/*' 'torch/include/*' 'torch/share/*' \
    'torch/version.py' -x 'torch/lib/libtorch_python.so' -d "$CACHE/libtorch-$TORCH_VERSION.part"
  rm -rf "$CACHE/libtorch-$TORCH_VERSION"
  mv "$CACHE/libtorch-$TORCH_VERSION.part" "$CACHE/libtorch-$TORCH_VERSION"
fi
# The wheel's libraries find CUDA in ../../nvidia, as in a venv: this checkout's CUDA 13 runtime
# (the same sonames) stands in, for linking and for the CPU check below, with cuRAND beside it
# (torch 2.11 links it, 2.15 does not). The GPU machines use their own.
ln -sfn "$SITE/nvidia" "$CACHE/libtorch-$TORCH_VERSION/nvidia"
if [ ! -f "$CACHE/cuda-extra/libcurand.so.10" ]; then
  "$ROOT/.venv/bin/pip" download nvidia-curand==10.4.0.35 --no-deps -d "$CACHE/wheel" >&2
  mkdir -p "$CACHE/cuda-extra"
  unzip -q -j -o "$CACHE"/wheel/nvidia_curand-10.4.0.35-*.whl 'nvidia/cu13/lib/libcurand.so.10' -d "$CACHE/cuda-extra"
fi

# --- 2. the build tree -------------------------------------------------------------------------
TREE="$CACHE/tree"
mkdir -p "$TREE"
# .cargo: setup.sh's config, whose [patch.crates-io] is the patched RustDDS (its [env] yields to
# the LIBTORCH exported below).
[ -f "$ROOT/.cargo/config.toml" ] || { echo "no $ROOT/.cargo/config.toml; run scripts/setup.sh first" >&2; exit 1; }
for entry in "$ROOT"/* "$ROOT"/.ci "$ROOT"/.cargo; do
  name=$(basename "$entry")
  case $name in Cargo.toml | Cargo.lock | target | runs) continue ;; esac
  ln -sfn "$entry" "$TREE/$name"
done
sed -E -e "s/^tch = \"=[0-9.]+\"/tch = \"=$TCH_VERSION\"/" -e "s/^torch-sys = \"=[0-9.]+\"/torch-sys = \"=$TCH_VERSION\"/" \
  "$ROOT/Cargo.toml" > "$TREE/Cargo.toml"
grep -q "^tch = \"=$TCH_VERSION\"" "$TREE/Cargo.toml" || { echo "could not pin tch in $TREE/Cargo.toml" >&2; exit 1; }
# Everything but tch and torch-sys stays at this checkout's locked versions.
cp "$ROOT/Cargo.lock" "$TREE/Cargo.lock"
export CARGO_TARGET_DIR="$CACHE/target" LIBTORCH MUJOCO_DYNAMIC_LINK_DIR="$SITE/mujoco"
export CARGO_PROFILE_RELEASE_STRIP=symbols
cd "$TREE"
cargo update --quiet -p tch -p torch-sys
say "building mcr against libtorch $TORCH_VERSION in $CARGO_TARGET_DIR (the first build takes 20-40 minutes)"
cargo build --release --no-default-features --features jazzy --bin mcr
cd "$ROOT"

# --- 3. the bundle -----------------------------------------------------------------------------
rm -rf "$OUT.part"
mkdir -p "$OUT.part/bin" "$OUT.part/lib" "$OUT.part/frames"
cp "$CARGO_TARGET_DIR/release/mcr" "$OUT.part/bin/mcr"
cp "$SITE/mujoco/libmujoco.so.3.17.0" "$OUT.part/lib/"
cp "$ROOT/scripts/gpu-check.sh" "$OUT.part/gpu-check.sh"
# Eight camera frames of the stand-in's lift scene (640x480), the JPEGs a recording keeps.
frames=$(mktemp -d)
trap 'rm -rf "$frames"' EXIT
"$ROOT/target/release/mcr" collect --task lift --episodes 1 --first-seed 4242 --out "$frames/demo" >/dev/null 2>&1
"$ROOT/.venv/bin/python" - "$frames/demo" "$OUT.part/frames" <<'PY'
import sys, pathlib
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
src, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
with open(next(src.glob("*.mcap")), "rb") as f:
    reader = make_reader(f, decoder_factories=[DecoderFactory()])
    images = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/camera/camera/color/image_raw/compressed"])]
assert images, "the recording has no JPEG frames"
for i, msg in enumerate(images[:: max(1, len(images) // 8)][:8]):
    (out / f"frame{i}.jpg").write_bytes(bytes(msg.data))
PY
# Run the bundle's binary on this machine's CPU with the wheel's libtorch: the path it takes on a
# GPU machine, less CUDA.
bundled() { LD_LIBRARY_PATH="$LIBTORCH/lib:$OUT.part/lib:$CACHE/cuda-extra" "$OUT.part/bin/mcr" "$@"; }
bundled --version >/dev/null
bundled bench bundle --backbone resnet18 "$frames/policy" >/dev/null 2>&1
bundled encode --encoder "$frames/policy/encoder.safetensors" --device cpu --out "$frames/bundle.npy" "$OUT.part"/frames/*.jpg 2>/dev/null
"$ROOT/target/release/mcr" encode --encoder "$frames/policy/encoder.safetensors" --device cpu --out "$frames/main.npy" "$OUT.part"/frames/*.jpg 2>/dev/null
cpu_check=$("$ROOT/.venv/bin/python" - "$frames/bundle.npy" "$frames/main.npy" <<'PY'
import sys
import numpy as np
a, b = (np.load(p).astype(np.float64) for p in sys.argv[1:])
cos = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
print(f"CPU path here: features with libtorch 2.11 vs mcr's 2.15, {len(a)} frames, smallest cosine {cos.min():.7f}")
sys.exit(0 if cos.min() >= 0.9999 else 1)
PY
)
{
  echo "mcr $(git -C "$ROOT" describe --always --dirty), tch $TCH_VERSION, libtorch $TORCH_VERSION (wheel: $(basename "$CACHE"/wheel/torch-"$TORCH_VERSION"-*.whl))"
  echo "built on $(uname -m) $(. /etc/os-release && echo "$PRETTY_NAME"), glibc $(ldd --version | head -1 | awk '{print $NF}');" \
    "needs glibc $(objdump -T "$OUT.part/bin/mcr" | grep -o 'GLIBC_[0-9.]*' | sort -uV | tail -1 | cut -d_ -f2)," \
    "libstdc++ $(objdump -T "$OUT.part/bin/mcr" | grep -o 'GLIBCXX_[0-9.]*' | sort -uV | tail -1 | cut -d_ -f2)"
  echo "$cpu_check"
  (cd "$OUT.part" && find . -type f | sort | xargs sha256sum)
} > "$OUT.part/build.txt"
rm -rf "$OUT"
mv "$OUT.part" "$OUT"
size=$(du -sm "$OUT" | cut -f1)
cat "$OUT/build.txt" >&2
say "bundle: $OUT, $size MiB"
[ "$size" -lt 60 ] || { echo "the bundle is $size MiB, over the 60 MiB it may carry" >&2; exit 1; }
