"""One definition for topics and bags: rclpy bytes == rosbags CDR bytes, and MCAP round trips."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from msg_samples import cdr_data_mask, random_plain
from rclpy.serialization import deserialize_message, serialize_message

from physreflect_ros.bag.plain import from_rosbags, plain_equal, to_rosbags
from physreflect_ros.bag.typestore import find_msg_dir, message_names, typestore
from physreflect_ros.msgconv import from_rclpy, message_class, to_rclpy

ROOT = Path(__file__).resolve().parents[2]
MSG_DIR = ROOT / "msg_defs" / "msg"
STORE = typestore(MSG_DIR)
NAMES = message_names(MSG_DIR)
REQUIRED = {
    "AbstractState", "CandidateSet", "EnergyReport", "ActionSegment", "Transition", "Guidance", "EpisodeStatus",
}


def test_typestore_reads_the_msg_defs_of_this_tree() -> None:
    assert find_msg_dir().resolve() == MSG_DIR.resolve()
    assert {n.rsplit("/", 1)[1] for n in NAMES} >= REQUIRED


def test_every_field_is_commented() -> None:
    for path in sorted(MSG_DIR.glob("*.msg")):
        for line in path.read_text().splitlines():
            code = line.split("#", 1)[0].strip()
            if code and "=" not in code:  # constants document themselves by name
                assert "#" in line, f"{path.name}: field without a comment: {line!r}"


def assert_same_cdr(typename: str, ours: bytes, rosbags_bytes: bytes, trailing: str = "none") -> None:
    """Every content byte equal; only alignment padding may differ (Fast CDR leaves it uninitialised).

    trailing="estimate": bytes past the end of the message are allowed: rclpy's serialize_message
    reports rmw_fastrtps' size *estimate* as the length, which overshoots by up to 4 bytes per empty
    float64 sequence. trailing="align4": the DDS payload, which Fast DDS pads to a multiple of 4.
    """
    if trailing == "estimate":
        assert len(ours) >= len(rosbags_bytes), f"{typename}: rclpy {len(ours)} B < rosbags {len(rosbags_bytes)} B"
        ours = ours[: len(rosbags_bytes)]
    elif trailing == "align4":
        padded = len(rosbags_bytes) + (-len(rosbags_bytes)) % 4
        assert len(ours) == padded, f"{typename}: DDS payload {len(ours)} B, expected {padded} B"
        ours = ours[: len(rosbags_bytes)]
    sizes = f"rclpy {len(ours)} B, rosbags {len(rosbags_bytes)} B"
    assert len(ours) == len(rosbags_bytes), f"{typename}: {sizes}"
    data = cdr_data_mask(STORE, typename, rosbags_bytes)
    a = np.frombuffer(ours, dtype=np.uint8)
    b = np.frombuffer(rosbags_bytes, dtype=np.uint8)
    differ = np.flatnonzero((a != b) & data)
    assert differ.size == 0, f"{typename}: content bytes differ at offsets {differ.tolist()[:10]}"
    assert not b[~data].any(), "rosbags writes zero padding"


@pytest.mark.parametrize("typename", NAMES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rclpy_bytes_equal_rosbags_cdr(typename: str, seed: int) -> None:
    plain = random_plain(STORE, typename, np.random.default_rng(seed))
    rclpy_bytes = bytes(serialize_message(to_rclpy(plain, message_class(typename))))
    rosbags_bytes = bytes(STORE.serialize_cdr(to_rosbags(plain, typename, STORE), typename))
    assert_same_cdr(typename, rclpy_bytes, rosbags_bytes, trailing="estimate")
    # and each side decodes the other's bytes to the same content
    back = from_rclpy(deserialize_message(rosbags_bytes, message_class(typename)))
    assert plain_equal(back, plain)
    exact = rclpy_bytes[: len(rosbags_bytes)]
    assert plain_equal(from_rosbags(STORE.deserialize_cdr(exact, typename), STORE), plain)


def test_type_hashes_agree() -> None:
    for typename in NAMES:
        ours = STORE.hash_rihs01(typename)
        theirs = _rclpy_type_hash(typename)
        assert ours == theirs, f"{typename}: rosbags {ours} != rclpy {theirs}"


def _rclpy_type_hash(typename: str) -> str:
    """RIHS01 hash that the generated package installed (share/<pkg>/msg/<Name>.json)."""
    import json
    import sys

    pkg, _, name = typename.split("/")
    path = Path(sys.prefix) / "share" / pkg / "msg" / f"{name}.json"
    data = json.loads(path.read_text())
    for entry in data["type_hashes"]:
        if entry["type_name"] == typename:
            return str(entry["hash_string"])
    raise AssertionError(f"{path} has no hash for {typename}")


def test_mcap_round_trip_rosbags_and_mcap_ros2(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    rng = np.random.default_rng(7)
    written: dict[str, list[dict]] = {}
    bag = tmp_path / "roundtrip"
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        for i, typename in enumerate(NAMES):
            topic = f"/test/{typename.rsplit('/', 1)[1].lower()}"
            conn = writer.add_connection(topic, typename, typestore=STORE)
            for j in range(3):
                plain = random_plain(STORE, typename, rng)
                written.setdefault(topic, []).append(plain)
                data = STORE.serialize_cdr(to_rosbags(plain, typename, STORE), typename)
                writer.write(conn, 1_000_000 * (10 * i + j + 1), data)

    # 1. rosbags' reader
    got: dict[str, list[dict]] = {}
    with Reader(bag) as reader:
        for conn, _t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(from_rosbags(STORE.deserialize_cdr(raw, conn.msgtype), STORE))
    assert got.keys() == written.keys()
    for topic, plains in written.items():
        assert all(plain_equal(a, b) for a, b in zip(got[topic], plains, strict=True)), topic

    # 2. an independent reader: mcap + mcap-ros2-support's decoder (uses the schema stored in the file)
    mcap_files = sorted(bag.glob("*.mcap"))
    assert len(mcap_files) == 1
    decoded: dict[str, list[object]] = {}
    with mcap_files[0].open("rb") as f:
        reader2 = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, ros_msg in reader2.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append(ros_msg)
    assert decoded.keys() == written.keys()
    for topic, msgs in decoded.items():
        for ros_msg, plain in zip(msgs, written[topic], strict=True):
            for field, value in plain.items():
                other = getattr(ros_msg, field)
                if isinstance(value, dict):  # header: compare stamp and frame
                    assert other.frame_id == value["frame_id"]
                    assert other.stamp.sec == value["stamp"]["sec"]
                elif isinstance(value, np.ndarray):
                    assert np.array_equal(np.asarray(other, dtype=value.dtype), value), (topic, field)
                else:
                    assert other == value, (topic, field, other, value)
