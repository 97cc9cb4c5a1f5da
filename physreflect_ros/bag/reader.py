"""Read our bags (and any rosbag2 MCAP bag) as a stream, finalized or not.

A finalized bag (footer + metadata.yaml) is read with rosbags' Reader, the fast path. A recording
that was killed (no footer, no metadata.yaml) or truncated is read record by record with mcap's
StreamReader, CRCs checked, up to the first damaged byte: every complete chunk is recovered and
the report says where reading stopped. Memory stays bounded by one chunk either way.
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.exceptions import McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from physreflect_ros.bag.errors import BagFormatError

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclass(frozen=True)
class BagMessage:
    """One serialized message read from a bag."""

    topic: str
    typename: str
    log_time: int  # ns
    data: bytes
    sequence: int = 0
    schema: bytes = b""  # the channel's ros2msg definition as recorded (decode with typestore.store_for)


@dataclass
class ReadReport:
    """What reading one bag found: how much came back and whether (and where) it was damaged."""

    path: Path
    finalized: bool = False
    messages: int = 0
    per_topic: dict[str, int] = field(default_factory=dict)
    bytes_total: int = 0
    bytes_read: int = 0  # offset of the last complete record
    error: str | None = None

    @property
    def truncated(self) -> bool:
        """True when reading stopped before the end of the data."""
        return self.error is not None


def mcap_files(path: str | Path) -> list[Path]:
    """The .mcap files of a bag: a bag folder (metadata order if present) or a single .mcap file."""
    p = Path(path)
    if p.is_file():
        if p.suffix != ".mcap":
            msg = f"{p} is not an .mcap file"
            raise BagFormatError(msg)
        return [p]
    if not p.is_dir():
        msg = f"{p}: no such bag (expected a bag folder or an .mcap file)"
        raise BagFormatError(msg)
    files = sorted(p.glob("*.mcap"))
    if not files:
        msg = f"{p} holds no .mcap file"
        raise BagFormatError(msg)
    return files


def has_footer(mcap_path: Path) -> bool:
    """True when the file ends with the MCAP magic (the writer finished it)."""
    size = mcap_path.stat().st_size
    if size < 2 * len(MCAP_MAGIC):
        return False
    with mcap_path.open("rb") as f:
        f.seek(size - len(MCAP_MAGIC))
        return f.read() == MCAP_MAGIC


def is_finalized(path: str | Path) -> bool:
    """A bag is finalized when it has metadata.yaml and every .mcap ends with a footer."""
    p = Path(path)
    folder = p if p.is_dir() else p.parent
    return (folder / "metadata.yaml").is_file() and all(has_footer(f) for f in mcap_files(p))


def iter_messages(
    path: str | Path, topics: Iterable[str] | None = None, report: ReadReport | None = None,
    typenames: Iterable[str] | None = None,
) -> Iterator[BagMessage]:
    """Yield every readable message of a bag in file order; damage ends the stream and fills `report`.

    `topics` and `typenames` filter (a message passes when it matches both given filters): by type
    finds our Transition topic in any bag, whatever namespace it was recorded under.
    """
    wanted = None if topics is None else set(topics)
    types = None if typenames is None else set(typenames)
    rep = report if report is not None else ReadReport(Path(path))
    rep.path = Path(path)
    rep.finalized = Path(path).is_dir() and is_finalized(path)
    for mcap_path in mcap_files(path):
        rep.bytes_total += mcap_path.stat().st_size
        yield from _stream_file(mcap_path, wanted, rep, types)
        if rep.error is not None:
            return


def _stream_file(
    mcap_path: Path, wanted: set[str] | None, rep: ReadReport, types: set[str] | None = None
) -> Iterator[BagMessage]:
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, str, bytes]] = {}
    with mcap_path.open("rb") as f:
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except (McapError, CRCValidationError, EOFError, struct.error, ValueError, MemoryError) as exc:
                # a kill or a copy cut short: keep everything before the damage, say where it is
                size = mcap_path.stat().st_size
                what = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                if rep.bytes_read == size:
                    what = "the file ends without a footer (the recording was not closed, e.g. killed)"
                elif isinstance(exc, struct.error | EOFError) or type(exc).__name__ == "EndOfFile":
                    what = (f"truncated: the last {size - rep.bytes_read} bytes are an incomplete record "
                            "(the recording was cut off or killed mid-write)")
                rep.error = f"{mcap_path.name}: stopped at byte {rep.bytes_read} of {size}: {what}"
                return
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                schema = schemas.get(record.schema_id)
                channels[record.id] = (record.topic, schema.name if schema else "",
                                       bytes(schema.data) if schema else b"")
            elif isinstance(record, Message):
                topic, typename, definition = channels.get(record.channel_id, ("", "", b""))
                if not topic:
                    rep.error = f"{mcap_path.name}: message on unknown channel {record.channel_id}"
                    return
                if (wanted is None or topic in wanted) and (types is None or typename in types):
                    rep.messages += 1
                    rep.per_topic[topic] = rep.per_topic.get(topic, 0) + 1
                    yield BagMessage(topic, typename, record.log_time, bytes(record.data), record.sequence,
                                     definition)
            rep.bytes_read = f.tell()


def read_metadata(path: str | Path) -> dict[str, Any] | None:
    """The rosbag2_bagfile_information of a bag folder, or None when metadata.yaml is missing."""
    from ruamel.yaml import YAML

    meta = Path(path) / "metadata.yaml"
    if not meta.is_file():
        return None
    data = YAML(typ="safe").load(meta.read_text())
    info = data.get("rosbag2_bagfile_information") if isinstance(data, dict) else None
    if not isinstance(info, dict):
        msg = f"{meta} has no rosbag2_bagfile_information"
        raise BagFormatError(msg)
    return info
