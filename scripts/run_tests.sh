#!/usr/bin/env bash
# The README's test command (`make test`) after set-up: the whole pytest suite, in the flexcart
# ROS environment, DDS discovery on loopback, ROS logs in a temporary folder.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
eval "$(tools/flexcart env)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_LOG_DIR="$(mktemp -d "${TMPDIR:-/tmp}/flexcart-roslog.XXXXXX")"
export MPLBACKEND=Agg
exec "$ROOT/.venv/bin/python" -m pytest "$@"
