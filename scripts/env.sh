# Sourced by every script: DDS stays on loopback, and each run gets its own domain id.
# shellcheck shell=bash
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
unset ROS_LOCALHOST_ONLY
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
  # 10..99 derived from this shell's PID; 0 stays free for the user's own graph
  export ROS_DOMAIN_ID=$(( 10 + $$ % 90 ))
fi
# user data over UDP on 127.0.0.1, not Fast DDS shared memory (physreflect_ros/fastdds_loopback.xml says why)
# (not with ROS_STATIC_PEERS: a robot on another host could not reach a locator on 127.0.0.1)
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE:-}" ] && [ -z "${ROS_STATIC_PEERS:-}" ]; then
  export FASTRTPS_DEFAULT_PROFILES_FILE="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)/physreflect_ros/fastdds_loopback.xml"
fi
export MUJOCO_GL=${MUJOCO_GL:-egl}
# Ray (eval --ray): never send usage statistics anywhere
export RAY_USAGE_STATS_ENABLED=0
