#!/usr/bin/env bash
# The README's second command: formatting and the whole test suite (unit + integration),
# in the release profile so the encoder runs at real speed. Sets up first (seconds when already
# set up).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
# Clippy with -D warnings on every target, run the way `cargo clippy` runs it: clippy-driver as
# the compiler of this crate's own targets (RUSTC_WORKSPACE_WRAPPER, lints from CLIPPY_ARGS).
# Set here, it lints inside the one release build that setup, the binary and the tests share, so
# the ≈600 dependencies are compiled once instead of once more in check mode for a separate
# `cargo clippy` pass (in check mode they are compiled again, not reused).
CLIPPY_DRIVER=$(command -v clippy-driver) || {
    echo "[test] clippy-driver not found: rustup component add clippy" >&2
    exit 1
}
export RUSTC_WORKSPACE_WRAPPER="$CLIPPY_DRIVER"
export CLIPPY_ARGS="-D__CLIPPY_HACKERY__warnings__CLIPPY_HACKERY__"
# Per-phase wall times, printed at the end (and on failure) so CI's budget can be read off a log.
PHASES=()
phase_start=$SECONDS
phase() {
    PHASES+=("$(printf '%-58s %5d s' "$1" $((SECONDS - phase_start)))")
    phase_start=$SECONDS
}
report() {
    echo "[test] phase times:" >&2
    for p in "${PHASES[@]}"; do echo "[test]   $p" >&2; done
    echo "[test]   total $SECONDS s" >&2
}
trap report EXIT
"$ROOT/scripts/setup.sh"
phase "setup (packages, venv, release build of mcr)"
cd "$ROOT"
echo "[test] cargo fmt --check" >&2
cargo fmt --check
echo "[test] clippy -D warnings on all targets, in the release build of the tests" >&2
cargo test --release --locked --no-run
phase "fmt, clippy and the release build of the tests"
if [ $# -gt 0 ]; then
    # A filter or test-harness flags from the caller: one run, as given.
    exec cargo test --release --locked -- "$@"
fi
# The DDS tests check timing against real-time stand-ins and peers; beside the CPU-heavy tests
# (pre-training, encoders against PyTorch) a two-core machine starves them. So: everything
# else first, two at a time, then they alone, one at a time. The two filters split the suite
# (a name containing ros::, failsafe::, teleop:: or split:: runs in the second; unit tests
# included).
# Two tests at a time, each libtorch (in the test process, in the mcr commands and PyTorch
# references it starts) on half the cores: on two cores, two tests each spinning two libtorch
# threads run the heavy ones (pre-training, training, evaluation) at well under half speed.
echo "[test] 1/2: all but the real-time DDS tests" >&2
OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( $(nproc) / 2 > 1 ? $(nproc) / 2 : 1 ))} \
    cargo test --release --locked -- --test-threads=2 --skip ros:: --skip failsafe:: --skip teleop:: --skip split::
phase "1/2: all but the real-time DDS tests"
echo "[test] 2/2: the real-time DDS tests, one at a time" >&2
cargo test --release --locked -- --test-threads=1 ros:: failsafe:: teleop:: split::
phase "2/2: the real-time DDS tests"
