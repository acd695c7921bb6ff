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
# clippy -D warnings joins here once its findings are fixed (issue 12: the expect_used lint is new).
cargo test --release --locked -- "$@"
