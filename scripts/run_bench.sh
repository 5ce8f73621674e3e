#!/usr/bin/env bash
# `make bench`: every benchmark under bench/, each printing its figures.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
eval "$(tools/flexcart env)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_LOG_DIR="$(mktemp -d "${TMPDIR:-/tmp}/flexcart-roslog.XXXXXX")"
export MPLBACKEND=Agg
for b in bench/bench_*.py; do
  echo "== $b"
  "$ROOT/.venv/bin/python" "$b" ${BENCH_ARGS:-}
done
