"""A separate OS process for the two-process interface test: publishes or receives every message type.

python peer.py pub SEED TIMEOUT   publish one seeded sample of each type (transient local), then linger
python peer.py sub SEED TIMEOUT   receive one of each type and print them as JSON lines, then exit 0
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import rclpy
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from msg_samples import random_plain

from physreflect_ros.bag.typestore import message_names, typestore
from physreflect_ros.msgconv import from_rclpy, message_class, to_rclpy

QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def topic_of(typename: str) -> str:
    """Topic each type travels on in this test."""
    return "/interface_test/" + typename.rsplit("/", 1)[1].lower()


def jsonable(value: object) -> object:
    """Plain form -> JSON-encodable (arrays become lists)."""
    if isinstance(value, dict):
        return {k: jsonable(v) for k, v in value.items()}
    if isinstance(value, np.ndarray | list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def main() -> int:
    """Run as publisher or subscriber."""
    mode, seed, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    store = typestore()
    names = message_names()
    rclpy.init()
    node = rclpy.create_node(f"interface_{mode}")
    deadline = time.monotonic() + timeout
    try:
        if mode == "pub":
            rng = np.random.default_rng(seed)
            pubs = []
            for name in names:
                pub = node.create_publisher(message_class(name), topic_of(name), QOS)
                pub.publish(to_rclpy(random_plain(store, name, rng), message_class(name)))
                pubs.append(pub)
            print("published", flush=True)
            while time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            return 0
        received: dict[str, object] = {}
        raw: dict[str, bytes] = {}
        for name in names:
            node.create_subscription(
                message_class(name), topic_of(name),
                lambda msg, n=name: received.setdefault(n, from_rclpy(msg)), QOS,
            )
            # the same message as the DDS payload bytes (what the recorder writes to bags)
            node.create_subscription(
                message_class(name), topic_of(name), lambda data, n=name: raw.setdefault(n, bytes(data)), QOS,
                raw=True,
            )
        while (len(received) < len(names) or len(raw) < len(names)) and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        for name, plain in received.items():
            print(json.dumps({"type": name, "msg": jsonable(plain), "raw": raw.get(name, b"").hex()}), flush=True)
        return 0 if len(received) == len(raw) == len(names) else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
