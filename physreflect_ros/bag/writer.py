"""Crash-safe rosbag2 MCAP writer: a .mcap plus metadata.yaml that rosbags and mcap both read.

Why not rosbags' Writer: it keeps up to 1 MiB per chunk in memory and writes no chunk CRCs, so a
writer killed with kill -9 loses everything buffered. This one closes the open chunk and flushes the
file every `flush_interval_s` (default 0.5 s), from the writing thread and from a background timer
when writes pause, so a kill loses at most that interval; chunk CRCs are on. `physreflect bag repair`
(physreflect_ros.bag.repair) finalizes what such a kill leaves.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.typesys.store import Typestore
from ruamel.yaml import YAML

from physreflect_ros.bag.errors import BagError
from physreflect_ros.bag.plain import to_rosbags
from physreflect_ros.bag.typestore import type_name, typestore

_INFINITE = {"sec": 9223372036, "nsec": 854775807}


def qos_profile(reliable: bool = True, transient_local: bool = False, depth: int = 10) -> list[dict[str, Any]]:
    """An offered QoS profile in rosbag2 v9 form (what metadata.yaml and the channel metadata hold)."""
    return [
        {
            "history": "keep_last",
            "depth": depth,
            "reliability": "reliable" if reliable else "best_effort",
            "durability": "transient_local" if transient_local else "volatile",
            "deadline": dict(_INFINITE),
            "lifespan": dict(_INFINITE),
            "liveliness": "automatic",
            "liveliness_lease_duration": dict(_INFINITE),
            "avoid_ros_namespace_conventions": False,
        }
    ]


RELIABLE_QOS = qos_profile()
COUNTS_KEY = "physreflect.topic_counts"


class BagWriterError(BagError):
    """The bag cannot be created or written."""


@dataclass
class TopicRecord:
    """One topic of the bag: its channel and what was written (and, if known, published) on it."""

    topic: str
    typename: str
    channel_id: int
    rihs01: str
    qos: list[dict[str, Any]]
    written: int = 0
    published: int | None = None  # from publisher-side sequence numbers / counters, when known


class BagWriter:
    """Write serialized ROS 2 messages to NAME/NAME_0.mcap + NAME/metadata.yaml (rosbag2 format v9)."""

    def __init__(
        self,
        path: str | Path,
        *,
        store: Typestore | None = None,
        flush_interval_s: float = 0.5,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        auto_flush: bool = True,
    ) -> None:
        self.path = Path(path)
        if self.path.exists():
            msg = f"{self.path} exists already, not overwriting."
            raise BagWriterError(msg)
        if flush_interval_s <= 0:
            msg = f"flush_interval_s must be > 0 s, got {flush_interval_s}"
            raise BagWriterError(msg)
        if compression not in ("zstd", "lz4", "none"):
            msg = f"compression must be zstd, lz4 or none, got {compression!r}"
            raise BagWriterError(msg)
        self.store = store or typestore()
        self.flush_interval_s = flush_interval_s
        self.path.mkdir(parents=True)
        self.mcap_path = self.path / f"{self.path.name}_0.mcap"
        self._file = self.mcap_path.open("wb")
        self._writer = McapWriter(
            self._file,
            chunk_size=chunk_size,
            compression={"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[
                compression
            ],
            enable_crcs=True,
        )
        self._writer.start(profile="ros2", library="physreflect_ros")
        self._topics: dict[str, TopicRecord] = {}
        self._schemas: dict[str, int] = {}
        self._custom: dict[str, str] = {}
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self._dirty = False
        self._min_t: int | None = None
        self._max_t = 0
        self._closed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if auto_flush:
            self._thread = threading.Thread(target=self._flush_loop, name="bag-flush", daemon=True)
            self._thread.start()

    # topics -------------------------------------------------------------------------------------
    def add_topic(self, topic: str, typename: str, qos: list[dict[str, Any]] | None = None) -> TopicRecord:
        """Register a topic (idempotent for the same type; a type change is an error)."""
        full = type_name(typename)
        with self._lock:
            existing = self._topics.get(topic)
            if existing is not None:
                if existing.typename != full:
                    msg = f"topic {topic} was registered as {existing.typename}, not {full}"
                    raise BagWriterError(msg)
                return existing
            if full not in self.store.types:
                msg = f"unknown message type {full!r} for topic {topic}"
                raise BagWriterError(msg)
            if full not in self._schemas:
                msgdef, _ = self.store.generate_msgdef(full, ros_version=2)
                self._schemas[full] = self._writer.register_schema(full, "ros2msg", msgdef.encode())
            profile = RELIABLE_QOS if qos is None else qos
            channel_id = self._writer.register_channel(
                topic, "cdr", self._schemas[full], metadata={"offered_qos_profiles": _yaml_dump(profile).strip()}
            )
            rec = TopicRecord(topic, full, channel_id, self.store.hash_rihs01(full), profile)
            self._topics[topic] = rec
            return rec

    @property
    def topics(self) -> dict[str, TopicRecord]:
        """The topics registered so far, by name."""
        return dict(self._topics)

    # writing ------------------------------------------------------------------------------------
    def write(
        self, topic: str, data: bytes | memoryview, stamp_ns: int, *, typename: str | None = None,
        sequence: int = 0, publish_ns: int | None = None,
    ) -> None:
        """Write one CDR-serialized message (registering the topic on first use when typename is given)."""
        rec = self._topics.get(topic)
        if rec is None:
            if typename is None:
                msg = f"topic {topic} is not registered; pass typename= or call add_topic first"
                raise BagWriterError(msg)
            rec = self.add_topic(topic, typename)
        if stamp_ns < 0:
            msg = f"timestamp must be >= 0 ns, got {stamp_ns} on {topic}"
            raise BagWriterError(msg)
        with self._lock:
            if self._closed:
                msg = f"{self.path} is closed"
                raise BagWriterError(msg)
            self._writer.add_message(
                rec.channel_id, log_time=stamp_ns, data=bytes(data),
                publish_time=stamp_ns if publish_ns is None else publish_ns, sequence=sequence,
            )
            rec.written += 1
            self._min_t = stamp_ns if self._min_t is None else min(self._min_t, stamp_ns)
            self._max_t = max(self._max_t, stamp_ns)
            self._dirty = True
            if time.monotonic() - self._last_flush >= self.flush_interval_s:
                self._flush_locked()

    def write_plain(self, topic: str, typename: str, plain: dict[str, Any], stamp_ns: int) -> None:
        """Serialize a message given in plain form (see physreflect_ros.bag.plain) and write it."""
        full = type_name(typename)
        data = self.store.serialize_cdr(to_rosbags(plain, full, self.store), full)
        self.write(topic, data, stamp_ns, typename=full)

    def set_published(self, topic: str, count: int) -> None:
        """Record how many messages the publishers of `topic` sent (for the lost-message count)."""
        with self._lock:
            if topic in self._topics:
                self._topics[topic].published = int(count)

    def set_custom(self, key: str, value: str) -> None:
        """Store a string in metadata.yaml's custom_data."""
        if not isinstance(value, str):
            msg = f"custom_data values must be strings, got {type(value).__name__} for {key!r}"
            raise BagWriterError(msg)
        self._custom[key] = value

    # flushing and closing -----------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk and push it to the file now."""
        with self._lock:
            self._flush_locked()

    def _flush_locked(self) -> None:
        if self._dirty and not self._closed:
            self._writer.flush()
            self._dirty = False
        self._last_flush = time.monotonic()

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if self._dirty and time.monotonic() - self._last_flush >= self.flush_interval_s:
                    self._flush_locked()

    def counts(self) -> dict[str, dict[str, int | None]]:
        """Per topic: messages written, published (None if unknown), lost (None if unknown)."""
        out: dict[str, dict[str, int | None]] = {}
        for t, rec in self._topics.items():
            lost = None if rec.published is None else max(0, rec.published - rec.written)
            out[t] = {"written": rec.written, "published": rec.published, "lost": lost}
        return out

    def close(self) -> None:
        """Finish the MCAP (summary, footer) and write metadata.yaml."""
        if self._closed:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            self._custom[COUNTS_KEY] = json.dumps(self.counts(), sort_keys=True)
            info = self._metadata()
            text = _yaml_dump({"rosbag2_bagfile_information": info})
            inner = _yaml_dump(info)
            self._writer.add_metadata("rosbag2", {"serialized_metadata": inner, "ros_distro": "jazzy"})
            self._writer.finish()
            self._file.close()
            self._closed = True
        tmp = self.path / "metadata.yaml.tmp"
        tmp.write_text(text)
        tmp.replace(self.path / "metadata.yaml")

    def _metadata(self) -> dict[str, Any]:
        start = self._min_t or 0
        duration = max(0, self._max_t - start)
        count = sum(r.written for r in self._topics.values())
        return {
            "version": 9,
            "storage_identifier": "mcap",
            "relative_file_paths": [self.mcap_path.name],
            "duration": {"nanoseconds": duration},
            "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": count,
            "topics_with_message_count": [
                {
                    "topic_metadata": {
                        "name": r.topic,
                        "type": r.typename,
                        "serialization_format": "cdr",
                        "offered_qos_profiles": r.qos,
                        "type_description_hash": r.rihs01,
                    },
                    "message_count": r.written,
                }
                for r in self._topics.values()
            ],
            "compression_format": "",
            "compression_mode": "",
            "files": [
                {
                    "path": self.mcap_path.name,
                    "starting_time": {"nanoseconds_since_epoch": start},
                    "duration": {"nanoseconds": duration},
                    "message_count": count,
                }
            ],
            "custom_data": dict(self._custom) or None,
            "ros_distro": "jazzy",
        }

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        # on an exception too: what was written stays readable
        self.close()


def _yaml_dump(data: Any) -> str:
    from io import StringIO

    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    out = StringIO()
    yaml.dump(data, out)
    return out.getvalue()
