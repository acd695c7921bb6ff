#!/usr/bin/env bash
# The README's second command: the whole test suite (unit + integration), in the release
# profile so the encoder runs at real speed. Sets up first (seconds when already set up).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
"$ROOT/scripts/setup.sh"
cd "$ROOT"
cargo test --release --locked -- "$@"
