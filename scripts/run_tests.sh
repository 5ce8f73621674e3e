#!/usr/bin/env bash
# The README's test command (`make test`) after set-up: the whole pytest suite, in the flexcart
# ROS environment, DDS discovery on loopback. Its temporary files, the ROS logs among them, go into
# one folder that tests/conftest.py makes and removes when the suite passes.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
eval "$(tools/flexcart env)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export MPLBACKEND=Agg
exec "$ROOT/.venv/bin/python" -m pytest "$@"
