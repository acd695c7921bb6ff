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
# Two tests at a time (and the longest beside them, below), each libtorch (in the test process,
# in the mcr commands and PyTorch references it starts) on half the cores: on two cores, two tests
# each spinning two libtorch threads run the heavy ones (pre-training, training, evaluation) at
# well under half speed.
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-$(( $(nproc) / 2 > 1 ? $(nproc) / 2 : 1 ))}
# One run's fixtures (the train tests' demos, their cached features) are made once and shared by
# every harness below and the children they start.
export MCR_TEST_RUN="$$.$(date +%s)"
echo "[test] 1/2: all but the real-time DDS tests" >&2
# The longest test (four heads trained, 30-odd rollouts: a third of this phase's work) runs in a
# harness of its own from the start, beside the others; started in name order among them, it
# began late and ran on alone at the end for most of its length.
LONGEST=train::the_standin_mcr_encoder_lifts_over_full_ranges_where_random_features_and_broken_pipelines_fail
longest_log=$(mktemp)
# In a process group of its own, so that a stopped run takes it (and the mcr commands under it)
# down too.
setsid cargo test --release --locked --test it -- --exact "$LONGEST" >"$longest_log" 2>&1 &
longest=$!
trap 'kill -- -"$longest" 2>/dev/null || true; report' EXIT
status=0
cargo test --release --locked -- --test-threads=2 --skip ros:: --skip failsafe:: --skip teleop:: --skip split:: \
    --skip "$LONGEST" || status=$?
wait "$longest" || status=$?
echo "[test] $LONGEST, in its own harness:" >&2
cat "$longest_log"
rm -f "$longest_log"
[ "$status" -eq 0 ] || exit "$status"
phase "1/2: all but the real-time DDS tests"
echo "[test] 2/2: the real-time DDS tests, one at a time" >&2
cargo test --release --locked -- --test-threads=1 ros:: failsafe:: teleop:: split::
phase "2/2: the real-time DDS tests"
