#!/usr/bin/env bash
# The README's second command: formatting and the whole test suite (unit + integration),
# in the release profile so the encoder runs at real speed. Sets up first (seconds when already
# set up).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
cd "$ROOT"
echo "[test] cargo fmt --check" >&2
cargo fmt --check
echo "[test] cargo clippy --all-targets -- -D warnings" >&2
# In the release profile, so build scripts (libtorch's C++ shim, aws-lc) and proc macros are
# built once for clippy, the binary and the tests.
cargo clippy --release --all-targets --locked -- -D warnings
if [ $# -gt 0 ]; then
    # A filter or test-harness flags from the caller: one run, as given.
    exec cargo test --release --locked -- "$@"
fi
# The DDS tests check timing against real-time stand-ins and peers; beside the CPU-heavy tests
# (pre-training, encoders against PyTorch) a two-core machine starves them. So: everything
# else first, two at a time, then they alone, one at a time. The two filters split the suite
# (a name containing ros::, failsafe:: or teleop:: runs in the second; unit tests included).
echo "[test] 1/2: all but the real-time DDS tests" >&2
cargo test --release --locked -- --skip ros:: --skip failsafe:: --skip teleop::
echo "[test] 2/2: the real-time DDS tests, one at a time" >&2
cargo test --release --locked -- --test-threads=1 ros:: failsafe:: teleop::
