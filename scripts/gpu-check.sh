#!/usr/bin/env bash
# The GPU check, for the project's GPU machines (PyTorch 2.11 with CUDA 13 at /opt/torch/.venv,
# no Rust): runs the bundle scripts/gpu-build.sh makes against that machine's libtorch, in under
# 10 minutes, and prints the figures for docs/speed.md:
#
#   scripts/gpu-check.sh [BUNDLE]      BUNDLE defaults to runs/gpu-bundle
#
#   1. the machine: GPU, driver, torch;
#   2. CUDA features against CPU fp32 on the bundle's stand-in frames, generated ResNet-50
#      weights: the smallest cosine must be >= 0.9999 (else the check fails);
#   3. mcr bench policy on CUDA: fp32 and bf16, median / p90 / p99;
#   4. mcr bench loop on CUDA: image-arrival-to-command latency through real DDS on loopback.
#
# MCR_TORCH_PYTHON names another Python with torch (default /opt/torch/.venv/bin/python),
# MCR_TORCH_LIB other library folders to load libtorch from (default: that torch's lib). With
# $OUT set (the device runner's output folder) the logs and figures are also written there.
set -uo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
BUNDLE=$(cd "${1:-$ROOT/runs/gpu-bundle}" && pwd)
PY=${MCR_TORCH_PYTHON:-/opt/torch/.venv/bin/python}
LOGS=${OUT:-$(mktemp -d)}
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
failed=0
step() { echo; echo "== $*"; }
fail() { echo "FAILED: $*"; failed=1; }

step "machine"
[ -x "$BUNDLE/bin/mcr" ] || { echo "no $BUNDLE/bin/mcr: run scripts/gpu-build.sh on the build machine and carry its output"; exit 1; }
head -3 "$BUNDLE/build.txt"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | head -2
TORCH_DIR=$("$PY" -c 'import os, torch; print(os.path.dirname(torch.__file__))') || { echo "no torch in $PY (set MCR_TORCH_PYTHON)"; exit 1; }
"$PY" -c 'import torch; print("torch", torch.__version__, "CUDA", torch.version.cuda, "available:", torch.cuda.is_available())'
export LD_LIBRARY_PATH="${MCR_TORCH_LIB:-$TORCH_DIR/lib}:$BUNDLE/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
MCR="$BUNDLE/bin/mcr"
"$MCR" --version || { echo "the bundle's mcr does not start here (libraries above)"; ldd "$MCR" | grep 'not found'; exit 1; }

step "CUDA features vs CPU fp32 (generated ResNet-50 weights, $(ls "$BUNDLE"/frames/*.jpg | wc -l) stand-in frames)"
timeout 120 "$MCR" bench bundle --backbone resnet50 "$WORK/policy" > /dev/null
for device in cpu cuda; do
  timeout 120 "$MCR" encode --encoder "$WORK/policy/encoder.safetensors" --device "$device" --precision fp32 \
    --out "$WORK/$device.npy" "$BUNDLE"/frames/*.jpg 2> "$LOGS/encode-$device.log" || { tail -3 "$LOGS/encode-$device.log"; fail "mcr encode on $device"; }
done
# The comparison uses the standard library only (the machine's venv is not ours to extend).
[ -f "$WORK/cpu.npy" ] && [ -f "$WORK/cuda.npy" ] && "$PY" - "$WORK/cpu.npy" "$WORK/cuda.npy" <<'PY' | tee "$LOGS/parity.txt" || fail "CUDA features against CPU fp32"
import ast, array, math, sys
def load(path):
    with open(path, "rb") as f:
        assert f.read(6) == b"\x93NUMPY", path
        major = f.read(2)[0]
        size = int.from_bytes(f.read(2 if major == 1 else 4), "little")
        header = ast.literal_eval(f.read(size).decode())
        assert header["descr"] == "<f4" and not header["fortran_order"], header
        rows, cols = header["shape"]
        values = array.array("f", f.read())
    return [values[r * cols:(r + 1) * cols] for r in range(rows)]
cpu, cuda = load(sys.argv[1]), load(sys.argv[2])
cos = [sum(x * y for x, y in zip(a, b)) / math.sqrt(sum(x * x for x in a) * sum(y * y for y in b)) for a, b in zip(cpu, cuda)]
worst = max(max(abs(x - y) for x, y in zip(a, b)) for a, b in zip(cpu, cuda))
print(f"CUDA vs CPU fp32, {len(cos)} frames x {len(cpu[0])} features: smallest cosine {min(cos):.7f}, mean {sum(cos) / len(cos):.7f}, largest difference {worst:.2e} (goal: smallest >= 0.9999)")
sys.exit(0 if min(cos) >= 0.9999 else 1)
PY

step "mcr bench policy on CUDA (ResNet-50 and ResNet-18, generated weights, batch 1)"
for backbone in resnet50 resnet18; do
  timeout 150 "$MCR" bench policy --device cuda --backbone "$backbone" --precision fp32,bf16 --threads 2 --runs 300 --warmup 30 \
    --json "$LOGS/bench-policy-$backbone.json" 2>&1 | tee "$LOGS/bench-policy-$backbone.txt" | grep -E 'precision|total|encoder|device' || fail "mcr bench policy ($backbone)"
done

step "mcr bench loop on CUDA (robot.toml's loop, real DDS on loopback, generated ResNet-50)"
loop=("$MCR" bench loop --config "$ROOT/launch_configs/robot.toml" --frames 300)
# A private loopback for DDS's multicast where the machine allows it, else the shared one.
if unshare -n true 2> /dev/null && command -v ip > /dev/null; then
  loop=(unshare -n -- sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$0" "$@"' "${loop[@]}")
fi
timeout 180 "${loop[@]}" > "$LOGS/bench-loop.txt" 2>&1 || fail "mcr bench loop"
grep -vE '^\s*$|INFO|WARN' "$LOGS/bench-loop.txt" | tail -12

echo
[ $failed -eq 0 ] && echo "gpu-check: all passed" || echo "gpu-check: FAILED (above)"
exit $failed
