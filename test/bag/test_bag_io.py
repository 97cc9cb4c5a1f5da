"""Bags: writer -> two independent readers, crash safety under kill -9, truncation and repair."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from msg_samples import random_plain

from physreflect_ros.bag.plain import from_rosbags, plain_equal
from physreflect_ros.bag.reader import ReadReport, is_finalized, iter_messages, read_metadata
from physreflect_ros.bag.repair import repair_bag
from physreflect_ros.bag.typestore import message_names, typestore
from physreflect_ros.bag.writer import BagWriter, BagWriterError

STORE = typestore()


def _write_sample_bag(path: Path, n: int = 20) -> dict[str, list[dict]]:
    rng = np.random.default_rng(3)
    written: dict[str, list[dict]] = {}
    with BagWriter(path) as w:
        for i in range(n):
            for name in message_names():
                topic = "/" + name.rsplit("/", 1)[1].lower()
                plain = random_plain(STORE, name, rng)
                written.setdefault(topic, []).append(plain)
                w.write_plain(topic, name, plain, 1_000 + i)
        w.set_published("/transition", n + 2)
    return written


def test_bag_reads_back_with_rosbags_and_mcap_ros2(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.rosbag2 import Reader

    bag = tmp_path / "b"
    written = _write_sample_bag(bag)
    assert is_finalized(bag)
    got: dict[str, list[dict]] = {}
    with Reader(bag) as r:
        for conn, _t, raw in r.messages():
            got.setdefault(conn.topic, []).append(from_rosbags(STORE.deserialize_cdr(raw, conn.msgtype), STORE))
    for topic, plains in written.items():
        assert len(got[topic]) == len(plains)
        assert all(plain_equal(a, b) for a, b in zip(got[topic], plains, strict=True)), topic
    with (bag / "b_0.mcap").open("rb") as f:
        n = sum(1 for _ in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert n == sum(len(v) for v in written.values())
    # the metadata says what was published vs written per topic
    meta = read_metadata(bag)
    assert meta is not None
    import json

    counts = json.loads(meta["custom_data"]["physreflect.topic_counts"])
    assert counts["/transition"] == {"written": 20, "published": 22, "lost": 2}
    assert counts["/guidance"]["lost"] is None


def test_chunks_carry_crcs(tmp_path: Path) -> None:
    from mcap.reader import make_reader

    bag = tmp_path / "c"
    _write_sample_bag(bag, n=3)
    with (bag / "c_0.mcap").open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    with (bag / "c_0.mcap").open("rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert chunks and all(c.uncompressed_crc != 0 for c in chunks)


def test_writer_refuses_to_overwrite_and_bad_types(tmp_path: Path) -> None:
    bag = tmp_path / "x"
    _write_sample_bag(bag, n=1)
    with pytest.raises(BagWriterError, match="exists already"):
        BagWriter(bag)
    with BagWriter(tmp_path / "y") as w, pytest.raises(BagWriterError, match="unknown message type"):
        w.add_topic("/a", "physreflect_msgs/msg/NoSuchType")


def test_truncated_bag_yields_complete_chunks_and_says_where_it_stopped(tmp_path: Path) -> None:
    bag = tmp_path / "t"
    with BagWriter(bag, auto_flush=False) as w:
        for i in range(300):
            w.write_plain("/guidance", "Guidance", {"step_id": i, "token": "slow_down"}, 10 + i)
            if i % 50 == 49:
                w.flush()  # six chunks
    data = (bag / "t_0.mcap").read_bytes()
    (bag / "t_0.mcap").write_bytes(data[: len(data) // 3])
    (bag / "metadata.yaml").unlink()
    assert not is_finalized(bag)
    report = ReadReport(bag)
    steps = [STORE.deserialize_cdr(m.data, m.typename).step_id for m in iter_messages(bag, report=report)]
    assert report.truncated and "stopped at byte" in (report.error or "")
    assert steps == list(range(len(steps))) and len(steps) % 50 == 0 and 50 <= len(steps) < 300


KILL_SCRIPT = """
import sys, time
from physreflect_ros.bag.writer import BagWriter
w = BagWriter(sys.argv[1], flush_interval_s=0.5)
i = 0
while True:
    w.write_plain("/guidance", "Guidance", {"step_id": i, "token": "x"}, time.time_ns())
    i += 1
    if i % 20 == 0:
        print(i, time.time_ns(), flush=True)
    time.sleep(0.002)
"""


def test_kill_9_loses_at_most_the_last_second_and_repair_finalizes(tmp_path: Path) -> None:
    bag = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT, str(bag)], stdout=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGKILL)
    out, _ = proc.communicate(timeout=10)
    kill_ns = time.time_ns()
    lines = [ln.split() for ln in out.splitlines() if ln.strip()]
    assert lines, "the writer printed nothing before it was killed"
    assert not is_finalized(bag)
    report = repair_bag(bag)
    assert is_finalized(bag)
    assert report.backup is not None and report.backup.exists()
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        stamps = [t for _c, t, _raw in r.messages()]
    assert report.recovered == len(stamps) > 0
    # everything written up to one second before the kill is in the repaired bag
    assert max(stamps) >= kill_ns - 1_000_000_000, f"lost {(kill_ns - max(stamps)) / 1e9:.2f} s"
    printed = [int(c) for c, _t in lines]
    assert report.recovered >= printed[-1] - int(1.0 / 0.002)
