#!/usr/bin/env bash
# Idempotent set-up of flexcart: .venv (Python 3.11) with pinned wheels, the fix for the ROS
# wheels' build paths, the editable `flexcart` tool, and a colcon build of ros2_ws.
# Each step is skipped when a stamp says its inputs have not changed, so a warm run takes
# seconds. Any failing step stops the set-up with a message naming it (no half-success).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
mkdir -p "$ROOT/.cache"
if [ -n "${FLEXCART_ENV:-}" ] && [ "${FLEXCART_ENV%/}" != "$ROOT" ]; then
  echo "flexcart setup: this shell has the flexcart environment of $FLEXCART_ENV sourced: its paths are left out here"
fi
source "$ROOT/scripts/forget_other_checkout.sh"
VENV="$ROOT/.venv"
PY="$VENV/bin/python"
# Network hygiene: colcon and every Python started here keep DDS discovery on loopback.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_LOG_DIR="${ROS_LOG_DIR:-$ROOT/.cache/ros_log}"

step=""
fail() { echo "flexcart setup: FAILED at step '$step'${1:+: $1}" >&2; exit 1; }
trap 'fail' ERR
say() { echo "flexcart setup: $*"; }
# pip, quiet, without the noise of this machine's find-links that do not exist; its own status.
quiet_pip() {
  { "$PY" -m pip --disable-pip-version-check -q "$@" 2>&1 | grep -v "^WARNING: Location 'file:"; \
    return "${PIPESTATUS[0]}"; }
}
hash_of() { cat "$@" | sha256sum | cut -d' ' -f1; }

step="find python3.11"
PYTHON="${FLEXCART_PYTHON:-python3.11}"
command -v "$PYTHON" >/dev/null 2>&1 || fail "$PYTHON not found; install CPython 3.11 (the ROS 2 Jazzy wheels pin it) or set FLEXCART_PYTHON"
"$PYTHON" -c 'import sys; assert sys.version_info[:2] == (3, 11)' 2>/dev/null || fail "$PYTHON is not CPython 3.11"
command -v cmake >/dev/null 2>&1 || fail "cmake not found (colcon needs it for flexcart_msgs): apt-get install cmake"
command -v c++ >/dev/null 2>&1 || fail "a C++ compiler is needed for flexcart_msgs: apt-get install g++"

step="create .venv"
if [ ! -x "$PY" ]; then
  say "creating .venv with $("$PYTHON" --version)"
  "$PYTHON" -m venv "$VENV"
fi

step="install pinned wheels"
REQ_HASH=$(hash_of requirements/requirements.txt requirements/constraints.txt)
if [ "$(cat "$VENV/.stamp-requirements" 2>/dev/null)" != "$REQ_HASH" ]; then
  say "installing pinned wheels (requirements/requirements.txt, constraints.txt) ..."
  if ! quiet_pip install -c requirements/constraints.txt -r requirements/requirements.txt; then
    fail "pip install failed (is the package index reachable?)"
  fi
  "$PY" -m pip check >/dev/null || fail "pip check reports broken requirements"
  "$PY" -c 'import numpy, scipy, control, rosbags, yaml, matplotlib, sympy, catkin_pkg, dask, distributed, mcap, mcap_ros2, pyarrow' 2>/dev/null \
    || fail "pinned packages are not importable after pip install"
  rm -f "$VENV/.stamp-cmake-fix" "$VENV/.stamp-tools"
  echo "$REQ_HASH" > "$VENV/.stamp-requirements"
fi

step="fix the wheels' /opt/python paths"
if [ ! -f "$VENV/.stamp-cmake-fix" ]; then
  # The rosidl Python-generator CMake exports name the manylinux build paths
  # (/opt/python/cp311-cp311/...); point them at this venv's interpreter and numpy.
  PYINC=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')
  NPINC=$("$PY" -c 'import numpy; print(numpy.get_include())')
  { grep -rlE '/opt/python/cp3[0-9]+-cp3[0-9]+' "$VENV/share" --include='*.cmake' || true; } | xargs -r sed -i -E \
    -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/include/python3\.[0-9]+#${PYINC}#g" \
    -e "s#/opt/python/cp3[0-9]+-cp3[0-9]+/lib/python3\.[0-9]+/site-packages/numpy/_?core/include#${NPINC}#g"
  if grep -rqE '/opt/python/cp3[0-9]+-cp3[0-9]+' "$VENV/share" --include='*.cmake'; then
    fail "some .cmake files still name /opt/python"
  fi
  touch "$VENV/.stamp-cmake-fix"
fi

step="install the flexcart tool"
TOOLS_HASH=$(hash_of tools/pyproject.toml)
if [ "$(cat "$VENV/.stamp-tools" 2>/dev/null)" != "$TOOLS_HASH" ]; then
  say "installing tools/ (editable; console script .venv/bin/flexcart)"
  quiet_pip install --no-deps --no-build-isolation -e tools && [ -x "$VENV/bin/flexcart" ] \
    || fail ".venv/bin/flexcart was not installed"
  echo "$TOOLS_HASH" > "$VENV/.stamp-tools"
fi

step="colcon build ros2_ws"
# Python sources are symlinked (--symlink-install, an egg-link to build/<pkg> that rosenv.py
# resolves): only interfaces, manifests, setup files and config need a rebuild.
WS_HASH=$( (cd ros2_ws/src && find . -type f \( -name '*.msg' -o -name '*.srv' -o -name 'CMakeLists.txt' \
    -o -name 'package.xml' -o -name 'setup.py' -o -name 'setup.cfg' -o -path '*/config/*' \) -print0 \
    | sort -z | xargs -0 sha256sum) | sha256sum | cut -d' ' -f1)
if [ "$(cat ros2_ws/.stamp-build 2>/dev/null)" != "$WS_HASH" ] || [ ! -d ros2_ws/install/flexcart_msgs ]; then
  say "colcon build (flexcart_msgs, flexcart_core, flexcart_runtime, flexcart_plant, flexcart_controller, flexcart_recorder) ..."
  # Earlier builds installed the executables as console-script wrappers (files); they are now
  # symlinks to the packages' bin/ scripts, which colcon will not write over a file.
  for exe in ros2_ws/install/flexcart_plant/lib/flexcart_plant/plant_node \
             ros2_ws/install/flexcart_controller/lib/flexcart_controller/pd_controller; do
    if [ -f "$exe" ] && [ ! -L "$exe" ]; then rm -f "$exe"; fi
  done
  ( cd ros2_ws && AMENT_PREFIX_PATH="$VENV" PATH="$VENV/bin:$PATH" \
      "$VENV/bin/colcon" --log-base log build --symlink-install --base-paths src \
        --event-handlers console_cohesion- summary+ --cmake-args -DBUILD_TESTING=OFF -DPython3_EXECUTABLE="$PY" \
      > "$ROOT/.cache/colcon-build.log" 2>&1 ) \
    || { tail -30 "$ROOT/.cache/colcon-build.log" >&2; fail "see .cache/colcon-build.log"; }
  echo "$WS_HASH" > ros2_ws/.stamp-build
fi
for exe in ros2_ws/install/flexcart_plant/lib/flexcart_plant/plant_node \
           ros2_ws/install/flexcart_controller/lib/flexcart_controller/pd_controller \
           ros2_ws/install/flexcart_recorder/lib/flexcart_recorder/recorder; do
  [ -x "$exe" ] || fail "$exe missing after the build"
done
# Debian packages the suite needs, with apt-get (a failed install is retried once after an
# update): apt_install LOG PACKAGE...; the caller checks that the commands are there afterwards.
apt_install() {
  local log="$ROOT/.cache/$1"; shift
  command -v apt-get >/dev/null 2>&1 || fail "$* missing and no apt-get: install Debian's $*"
  say "installing $* (apt-get) ..."
  export DEBIAN_FRONTEND=noninteractive
  apt-get -o DPkg::Lock::Timeout=600 install -y "$@" >"$log" 2>&1 \
    || { apt-get -o DPkg::Lock::Timeout=600 update >>"$log" 2>&1 \
         && apt-get -o DPkg::Lock::Timeout=600 install -y "$@" >>"$log" 2>&1; } \
    || fail "apt-get install $* failed (see .cache/$(basename "$log"))"
}
step="headless chromium for the browser tests"
# The report (tests/test_report_browser.py) and `flexcart scope` (tests/test_scope_browser.py) are
# tested in a real browser: Debian's chromium + chromium-driver, driven through
# /usr/bin/chromedriver (nothing is downloaded). Missing and not installable: the set-up fails.
if ! { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; }; then
  apt_install apt-chromium.log chromium chromium-driver
  { command -v chromium >/dev/null 2>&1 && command -v chromedriver >/dev/null 2>&1; } \
    || fail "chromium/chromedriver still missing after apt-get"
fi
step="iproute2 for the two-host tests"
# tests/test_multihost.py makes its two hosts as network namespaces joined by a veth pair, with
# `ip` from iproute2. Missing and not installable: the set-up fails (the test would only skip).
if ! command -v ip >/dev/null 2>&1; then
  apt_install apt-iproute2.log iproute2
  command -v ip >/dev/null 2>&1 || fail "ip still missing after apt-get"
fi
step="byte-compile the project's sources"
# As pip does for the wheels: each node process then loads bytecode instead of compiling our
# modules at every start (with PYTHONDONTWRITEBYTECODE set, Python would never cache them;
# measured: importing the three nodes' modules 0.34-0.37 s without, 0.28-0.31 s with).
"$PY" -m compileall -q ros2_ws/src tools/flexcart_tools bench >/dev/null \
  || fail "python -m compileall failed"
say "ready (.venv $(du -sh "$VENV" 2>/dev/null | cut -f1))"
