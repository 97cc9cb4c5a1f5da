"""Our processes exchange user data over UDP on 127.0.0.1, never through Fast DDS shared-memory ports.

Fast DDS 2.14.5's shared-memory transport livelocked graph start-ups (docs/experiments.md, issue #23);
rmw_fastrtps adds it under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST whatever a profile says, so our
profile (physreflect_ros/fastdds_loopback.xml) announces one UDPv4 locator on 127.0.0.1 instead, and
no process opens a shared-memory port to receive on.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.rosenv import LOOPBACK_PROFILE, PROFILE_VAR, pick_domain_id, ros_env

# one process subscribes and one publishes 1 MB messages (large enough to fragment over UDP);
# each prints what it got and the Fast DDS shared-memory ports it maps
PEER = r'''
import sys, time, rclpy
from std_msgs.msg import UInt8MultiArray
role = sys.argv[1]
rclpy.init()
node = rclpy.create_node("dds_transport_" + role)
got = []
if role == "pub":
    pub = node.create_publisher(UInt8MultiArray, "dds_transport", 10)
else:
    node.create_subscription(UInt8MultiArray, "dds_transport", lambda m: got.append(len(m.data)), 10)
end = time.monotonic() + 20.0
i = 0
while time.monotonic() < end and (role == "pub" and i < 40 or role == "sub" and len(got) < 5):
    if role == "pub":
        msg = UInt8MultiArray()
        msg.data = bytes([i % 256]) * 1_000_000
        pub.publish(msg)
        i += 1
    rclpy.spin_once(node, timeout_sec=0.1)
ports = sorted({ln.split()[-1] for ln in open("/proc/self/maps") if "fastrtps_port" in ln})
print("RESULT", role, len(got), set(got) == {1_000_000} if got else False, ",".join(ports) or "-")
'''


def _exchange(env: dict[str, str]) -> dict[str, list[str]]:
    """Run the subscriber and the publisher side by side; their RESULT lines by role."""
    sub = subprocess.Popen([sys.executable, "-c", PEER, "sub"], env=env, stdout=subprocess.PIPE, text=True)
    pub = subprocess.run([sys.executable, "-c", PEER, "pub"], check=True, env=env, stdout=subprocess.PIPE, text=True,
                         timeout=60)
    out, _ = sub.communicate(timeout=60)
    lines = [ln.split() for ln in (out + pub.stdout).splitlines() if ln.startswith("RESULT")]
    return {ln[1]: ln[2:] for ln in lines}


def test_ros_env_sets_our_profile_and_keeps_a_users() -> None:
    assert ros_env(17, base={})[PROFILE_VAR] == LOOPBACK_PROFILE
    assert ros_env(17, base={PROFILE_VAR: "/robot/fastdds.xml"})[PROFILE_VAR] == "/robot/fastdds.xml"
    assert Path(LOOPBACK_PROFILE).is_file()
    # a robot on another host cannot reach a locator on 127.0.0.1: static peers keep rmw's transports
    assert PROFILE_VAR not in ros_env(17, base={"ROS_STATIC_PEERS": "192.168.1.20"})
    assert PROFILE_VAR not in ros_env(17, base={"ROS_STATIC_PEERS": "robot", PROFILE_VAR: LOOPBACK_PROFILE})


def test_user_data_flows_over_udp_without_shared_memory_ports() -> None:
    res = _exchange(ros_env(pick_domain_id(91)))
    assert res["sub"][:2] == ["5", "True"], res
    assert res["sub"][2] == "-" and res["pub"][2] == "-", f"shared-memory ports mapped: {res}"


def test_without_our_profile_the_same_exchange_opens_shared_memory_ports(tmp_path: Path) -> None:
    """The control: the check above would see the ports rmw_fastrtps's own transports open."""
    empty = tmp_path / "empty.xml"
    empty.write_text('<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><profiles/></dds>\n')
    res = _exchange(ros_env(pick_domain_id(92), base={**ros_env(0), PROFILE_VAR: str(empty)}))
    if res.get("sub", ["0"])[0] == "0":
        pytest.fail(f"no data without the profile either: {res}")
    assert res["sub"][2] != "-", res
