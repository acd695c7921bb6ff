#!/usr/bin/env bash
# How fast a policy node reacts to a change of scene, timed from outside: an rclpy camera/driver
# peer switches the camera between two scenes every second (joints still) and times the commands
# of `mcr run` (fp32, bf16) and of a Python node doing the same work (rclpy + PyTorch eager, fp32
# and bf16 autocast), one after the other, in one run and one private network namespace (needs
# root or user namespaces). Prints each node's rate held and reaction p50 / p90, and the ratios.
#
# Options (before any others): --rate-hz R (policy and loop rate, 10), --encoder FILE (default:
# generated weights of --backbone, resnet50), --int8 (the bundle also carries an int8 encoder, and
# mcr int8 and Python int8 nodes run too). The rest go to the driver (scripts/bench_reaction.py main --help):
# --switches N, --switch-s S, --joint-hz HZ, --nodes mcr python, --json FILE, --split (also
# mcr serve + mcr run over loopback DDS, and what the hop adds to mcr run's reaction).
set -euo pipefail
ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
MCR="$ROOT/target/release/mcr"
PY="$ROOT/.venv/bin/python"
[ -x "$MCR" ] && [ -x "$PY" ] || { echo "run scripts/setup.sh first" >&2; exit 1; }
rate=10
bundle_args=()
while [ $# -gt 0 ]; do
    case "$1" in
        --rate-hz) rate=$2; shift 2 ;;
        --encoder) bundle_args+=(--encoder "$2"); shift 2 ;;
        --backbone) bundle_args+=(--backbone "$2"); shift 2 ;;
        --int8) bundle_args+=(--int8 --python "$PY"); shift ;;
        *) break ;;
    esac
done
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$MCR" bench bundle "$work/policy" --rate-hz "$rate" "${bundle_args[@]}"
unshare -n -- sh -c 'ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo && exec "$0" "$@"' \
    "$PY" "$ROOT/scripts/bench_reaction.py" main --mcr "$MCR" --policy "$work/policy" --workdir "$work" --rate-hz "$rate" "$@"
