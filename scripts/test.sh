#!/usr/bin/env bash
# The README's second command: formatting, lints, and the whole test suite (unit + integration),
# in the release profile so the encoder runs at real speed. Sets up first (seconds when already
# set up).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
cd "$ROOT"
echo "[test] cargo fmt --check" >&2
cargo fmt --check
echo "[test] cargo clippy --all-targets -- -D warnings" >&2
cargo clippy --release --locked --all-targets -- -D warnings
cargo test --release --locked -- "$@"
