"""Two OS processes exchange every message type over DDS on loopback; the fields arrive equal."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from msg_samples import random_plain
from test_interfaces import assert_same_cdr

from physreflect_ros.bag.plain import from_rosbags, plain_equal, to_rosbags
from physreflect_ros.bag.typestore import message_names, typestore

PEER = Path(__file__).with_name("peer.py")
SEED = 42


def _equal(expected: object, got: object, where: str) -> None:
    if isinstance(expected, dict):
        assert isinstance(got, dict) and expected.keys() == got.keys(), f"{where}: keys {got} != {expected}"
        for k in expected:
            _equal(expected[k], got[k], f"{where}.{k}")
    elif isinstance(expected, np.ndarray | list):
        assert isinstance(got, list) and len(got) == len(expected), f"{where}: {got!r} != {expected!r}"
        for i, (e, g) in enumerate(zip(expected, got, strict=True)):
            _equal(e.item() if isinstance(e, np.generic) else e, g, f"{where}[{i}]")
    else:
        assert got == expected, f"{where}: expected {expected!r}, received {got!r}"


@pytest.mark.graph
def test_every_message_type_crosses_processes(ros_environ: dict[str, str]) -> None:
    assert ros_environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    sub = subprocess.Popen(
        [sys.executable, str(PEER), "sub", str(SEED), "30"], env=ros_environ,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    pub = subprocess.Popen(
        [sys.executable, str(PEER), "pub", str(SEED), "30"], env=ros_environ,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        out, err = sub.communicate(timeout=45)
    finally:
        pub.terminate()
        pub.communicate(timeout=10)
    assert sub.returncode == 0, f"subscriber exit {sub.returncode}; stderr:\n{err[-2000:]}\nstdout:\n{out[-2000:]}"
    store = typestore()
    rng = np.random.default_rng(SEED)
    expected = {name: random_plain(store, name, rng) for name in message_names()}
    records = [json.loads(line) for line in out.splitlines()]
    got = {rec["type"]: rec["msg"] for rec in records}
    assert got.keys() == expected.keys()
    for name, plain in expected.items():
        _equal(plain, got[name], name)
    # the DDS payload (what the recorder writes) is rosbags' CDR byte for byte (alignment padding
    # aside), and rosbags decodes it to the published content
    for rec in records:
        name = rec["type"]
        payload = bytes.fromhex(rec["raw"])
        ours = store.serialize_cdr(to_rosbags(expected[name], name, store), name)
        assert_same_cdr(name, payload, bytes(ours), trailing="align4")
        assert plain_equal(from_rosbags(store.deserialize_cdr(payload, name), store), expected[name]), name
