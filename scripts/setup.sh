#!/usr/bin/env bash
# make setup: everything the project needs, installed from a fresh clone. Idempotent: each step
# keeps a stamp (a hash of its inputs) under .venv/.stamps and is skipped when nothing changed.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
VENV=$ROOT/.venv
STAMPS=$VENV/.stamps
# shellcheck source=env.sh
source scripts/env.sh

log() { printf '[setup] %s\n' "$*"; }
hash_of() { cat "$@" 2>/dev/null | sha256sum | cut -d' ' -f1; }
stamp_ok() { [ -f "$STAMPS/$1" ] && [ "$(cat "$STAMPS/$1")" = "$2" ]; }
stamp_set() { mkdir -p "$STAMPS"; echo "$2" > "$STAMPS/$1"; }

# 1. Debian packages (compiler, cmake, offscreen GL for MuJoCo rendering)
apt_pkgs=$(grep -hv '^\s*#' scripts/apt-packages.txt 2>/dev/null | tr -s ' \n' ' ' || true)
missing=""
for p in $apt_pkgs; do dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q 'install ok installed' || missing="$missing $p"; done
if [ -n "$missing" ]; then
  log "apt-get install:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq || log "apt-get update failed; trying the install with the lists we have"
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing
fi

# 2. the virtual environment on Python 3.11 (the ROS Jazzy wheels are built for cp311)
if [ ! -x "$VENV/bin/python" ]; then
  PY=""
  for c in python3.11 python3; do
    if command -v "$c" >/dev/null && "$c" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))'; then PY=$c; break; fi
  done
  [ -n "$PY" ] || { echo "[setup] error: Python 3.11 is required (the ROS 2 Jazzy wheels are cp311); none found on PATH" >&2; exit 1; }
  log "creating $VENV with $($PY --version)"
  "$PY" -m venv "$VENV"
fi

# 3. pinned Python packages
req_hash=$(hash_of requirements.txt constraints.txt)
if ! stamp_ok requirements "$req_hash"; then
  log "pip install -r requirements.txt (pinned; torch==2.13.0 CPU)"
  "$VENV/bin/pip" install -q --disable-pip-version-check -r requirements.txt -c constraints.txt 2>&1 \
    | grep -v "is ignored: it is neither a file nor a directory" || true
  "$VENV/bin/python" -c 'import torch, mujoco, rosbags, mcap_ros2' \
    || { echo "[setup] error: pip install did not give torch, mujoco, rosbags and mcap_ros2" >&2; exit 1; }
  stamp_set requirements "$req_hash"
fi

# 4. our interfaces (msg_defs/ -> physreflect_msgs) with plain cmake into the venv
msg_hash=$(hash_of msg_defs/package.xml msg_defs/CMakeLists.txt msg_defs/msg/*.msg)
if ! stamp_ok msgs "$msg_hash" || [ ! -d "$VENV/lib/python3.11/site-packages/physreflect_msgs" ]; then
  log "building msg_defs (physreflect_msgs) with cmake"
  rm -rf build/msgs && mkdir -p build
  export AMENT_PREFIX_PATH=$VENV
  cmake -S msg_defs -B build/msgs -DCMAKE_PREFIX_PATH="$VENV" -DCMAKE_INSTALL_PREFIX="$VENV" \
    -DPython3_EXECUTABLE="$VENV/bin/python" -DBUILD_TESTING=OFF > build/msgs.log 2>&1 \
    && cmake --build build/msgs -j"$(nproc)" >> build/msgs.log 2>&1 \
    && cmake --install build/msgs >> build/msgs.log 2>&1 \
    || { echo "[setup] error: building msg_defs failed; last lines of build/msgs.log:" >&2; tail -30 build/msgs.log >&2; exit 1; }
  stamp_set msgs "$msg_hash"
fi

# 5. physreflect_ros itself, editable (console scripts: physreflect + one per node)
pkg_hash=$(hash_of setup.py setup.cfg package.xml; ls physreflect_ros/nodes/*.py 2>/dev/null | sha256sum)
if ! stamp_ok package "$pkg_hash" || [ ! -x "$VENV/bin/physreflect" ]; then
  log "pip install -e . (physreflect_ros)"
  "$VENV/bin/pip" install -q --disable-pip-version-check --no-deps --no-build-isolation -e . 2>&1 \
    | grep -v "is ignored: it is neither a file nor a directory" || true
  stamp_set package "$pkg_hash"
fi
# 6. Foxglove's npm protocol client for its compatibility test (test/monitor/test_ws_protocol_client.py),
#    only where node and npm exist: the project itself needs neither
WSP=test/monitor/ws_protocol_client
if command -v npm >/dev/null 2>&1 && command -v node >/dev/null 2>&1; then
  wsp_hash=$(hash_of $WSP/package.json $WSP/package-lock.json)
  if ! stamp_ok ws_protocol "$wsp_hash" || [ ! -d $WSP/node_modules/@foxglove/ws-protocol ]; then
    log "npm ci $WSP (@foxglove/ws-protocol, pinned in its package-lock.json)"
    mkdir -p build
    if npm ci --prefix $WSP --no-audit --no-fund --loglevel=error >build/npm.log 2>&1; then
      stamp_set ws_protocol "$wsp_hash"
    else
      log "warning: npm ci failed (see build/npm.log); the Foxglove npm-client test will be skipped"
    fi
  fi
else
  log "node/npm not found: the Foxglove npm-client test will be skipped (apt-get install nodejs npm to run it)"
fi
log "ready: $VENV (ROS_DOMAIN_ID=$ROS_DOMAIN_ID, discovery LOCALHOST)"
