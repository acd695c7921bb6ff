#!/usr/bin/env bash
# `mcr bench loop` inside a private network namespace: DDS discovery multicasts, and a
# benchmark's traffic belongs on a loopback nobody else shares. Needs root (or user namespaces).
# Extra arguments go to `mcr bench loop` (e.g. --frames 600, --encoder FILE).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
exec unshare -n -- sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$0" "$@"' \
  "$ROOT/target/release/mcr" bench loop "$@"
