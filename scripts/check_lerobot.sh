#!/usr/bin/env bash
# Opt-in check (not part of make test): a recorded bag, exported with `physreflect bag export
# --format lerobot`, loads with LeRobot's own LeRobotDataset, and its frames, actions and images
# match the bag's. lerobot's wheels pin torch < 2.11, older than ours, so it gets a venv of its own.
#
#   scripts/check_lerobot.sh [BAG]     BAG: a bag with camera images; default: record one now
#
# Environment: LEROBOT_VENV (default build/lerobot-venv), LEROBOT_WORK (default build/lerobot-check),
# PHYSREFLECT_VENV (the project's venv, default .venv).
set -euo pipefail
ROOT=$(cd "$(dirname "$0")/.." && pwd)
cd "$ROOT"
# shellcheck source=scripts/env.sh
source scripts/env.sh
VENV=${LEROBOT_VENV:-$ROOT/build/lerobot-venv}
WORK=${LEROBOT_WORK:-$ROOT/build/lerobot-check}
LEROBOT=lerobot==0.4.4
# the newest torch lerobot 0.4.4 accepts (torch>=2.2.1,<2.11; torchvision<0.26), and the pair that goes with it
TORCH=(torch==2.10.0 torchvision==0.25.0)
CPU_INDEX=https://download.pytorch.org/whl/cpu
PY=${PYTHON:-python3.11}
OURS=${PHYSREFLECT_VENV:-$ROOT/.venv}

cat <<EOF
check_lerobot: downloads into $VENV (a venv of its own; the project's .venv is not touched):
  1. ${TORCH[*]}: the CPU wheels from $CPU_INDEX (about 200 MB) when that
     index answers; else PyPI's Linux wheels, which are CUDA builds: torch about 900 MB plus the
     nvidia-* and triton wheels it requires, about 3.5 GB to download and 7 GB on disk
  2. $LEROBOT and what it requires from PyPI: datasets, huggingface-hub, pandas, av, torchcodec,
     opencv-python-headless, draccus, ... (about 300 MB)
  Nothing is downloaded from the Hugging Face Hub: the dataset is loaded from a local folder.
  LeRobot decodes video with torchcodec when it loads, which needs FFmpeg's shared libraries
  (Debian 12: apt-get install libavcodec59 libavformat59 libavdevice59 libavfilter8 libswscale6);
  without them the check decodes with pyav only, and says so.
Then: record a bag (2 episodes x 15 steps, overhead camera 64x64 at 30 Hz, DDS domain
$ROS_DOMAIN_ID on loopback) unless one is given, export it to $WORK/dataset, and load it with
lerobot.datasets.lerobot_dataset.LeRobotDataset.
EOF

if ! "$VENV/bin/python" -c "import importlib.metadata as m; assert m.version('lerobot') == '${LEROBOT#*==}'" 2>/dev/null; then
  "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
  if "$VENV/bin/pip" install -q --retries 1 --timeout 20 --index-url "$CPU_INDEX" "${TORCH[@]}"; then
    echo "check_lerobot: torch from the CPU index"
  else
    echo "check_lerobot: $CPU_INDEX did not answer; torch from PyPI (the CUDA build, about 3.5 GB)"
    "$VENV/bin/pip" install -q "${TORCH[@]}"
  fi
  "$VENV/bin/pip" install -q "$LEROBOT" "${TORCH[@]}"
fi
"$VENV/bin/python" -c "import importlib.metadata as m, torch; print('check_lerobot: lerobot', m.version('lerobot'), 'torch', torch.__version__)"

rm -rf "$WORK"
mkdir -p "$WORK"
BAG=${1:-}
if [ -z "$BAG" ]; then
  BAG=$WORK/bag
  cat >"$WORK/camera.yaml" <<'EOF'
arm_driver:
  ros__parameters:
    camera_rate_hz: 30.0
    camera_size: 64
recorder:
  ros__parameters:
    extra_topics: ["camera/overhead/image_raw=sensor_msgs/msg/Image@sensor"]
EOF
  "$OURS/bin/physreflect" run --task table_busy --episodes 2 --max-steps 15 --seed 7 \
    --params "$WORK/camera.yaml" --bag "$BAG" --log-dir "$WORK/logs"
fi
"$OURS/bin/physreflect" bag export "$BAG" --format lerobot --out "$WORK/dataset"
"$OURS/bin/python" scripts/check_lerobot.py reference "$BAG" "$WORK/reference.npz"
# HF_HUB_OFFLINE: a local dataset needs no Hub; a lookup there would be a bug of the export
HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 "$VENV/bin/python" scripts/check_lerobot.py load "$WORK/dataset" "$WORK/reference.npz"
