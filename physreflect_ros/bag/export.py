"""`physreflect bag export`: one topic of a bag as a table (CSV or Parquet).

One row per message: `log_time_ns`, then the message's fields flattened with dots
(`header.stamp.sec`, ...). Scalars stay scalars; numeric sequences become list columns in Parquet
and JSON lists in CSV (a cell like `[0.1, 0.2]`), so nothing is lost and a CSV row still parses.
A killed bag exports as far as it is intact.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.bag.errors import BagError

FORMATS = ("csv", "parquet")


class ExportError(BagError):
    """The export cannot be done as asked (unknown topic, missing parquet support...)."""


def flatten(plain: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested plain message -> {dotted.name: scalar | list}."""
    out: dict[str, Any] = {}
    for k, v in plain.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, np.ndarray):
            out[name] = v.reshape(-1).tolist()
        elif isinstance(v, list | tuple):
            out[name] = [flatten(x) if isinstance(x, dict) else x for x in v]
        elif isinstance(v, np.generic):
            out[name] = v.item()
        else:
            out[name] = v
    return out


def iter_rows(path: str | Path, topic: str, report: Any = None) -> Iterator[dict[str, Any]]:
    """Flattened rows of one topic, in file order."""
    from physreflect_ros.bag.plain import from_rosbags
    from physreflect_ros.bag.reader import iter_messages
    from physreflect_ros.bag.typestore import store_for

    for m in iter_messages(path, topics=[topic], report=report):
        row: dict[str, Any] = {"log_time_ns": m.log_time}
        st = store_for(m)  # a message of an older definition is exported as it was recorded
        row.update(flatten(from_rosbags(st.deserialize_cdr(m.data, m.typename), st)))
        yield row


def _csv_cell(v: Any) -> Any:
    if isinstance(v, list):
        return json.dumps([None if isinstance(x, float) and math.isnan(x) else x for x in v])
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


def default_out(path: str | Path, topic: str, fmt: str) -> Path:
    """<bag name>_<topic with / as _>.<fmt>, next to the bag folder."""
    p = Path(path)
    base = p if p.is_dir() else p.parent
    return base.parent / f"{base.name}_{topic.strip('/').replace('/', '_')}.{fmt}"


def export_topic(path: str | Path, topic: str, fmt: str, out: str | Path | None = None) -> dict[str, Any]:
    """Write one topic as CSV or Parquet; returns rows, columns, output path and any damage met."""
    from physreflect_ros.bag.reader import ReadReport, iter_messages

    if fmt not in FORMATS:
        msg = f"format must be one of {FORMATS}, got {fmt!r}"
        raise ExportError(msg)
    topic = "/" + topic.lstrip("/")
    # which topics exist (a finalized bag answers from its index quickly enough for our sizes)
    probe = ReadReport(Path(path))
    topics: set[str] = set()
    for m in iter_messages(path, report=probe):
        topics.add(m.topic)
    if topic not in topics:
        msg = f"{path}: no topic {topic}; the bag has: {', '.join(sorted(topics)) or 'no messages'}"
        raise ExportError(msg)
    target = Path(out) if out is not None else default_out(path, topic, fmt)
    target.parent.mkdir(parents=True, exist_ok=True)
    report = ReadReport(Path(path))
    if fmt == "csv":
        n, columns = _write_csv(iter_rows(path, topic, report), target)
    else:
        n, columns = _write_parquet(iter_rows(path, topic, report), target)
    return {"out": str(target), "topic": topic, "format": fmt, "rows": n, "columns": columns,
            "damage": report.error}


def _write_csv(rows: Iterator[dict[str, Any]], target: Path) -> tuple[int, list[str]]:
    n = 0
    columns: list[str] = []
    with target.open("w", newline="") as f:
        writer: Any = None
        for row in rows:
            if writer is None:
                columns = list(row)
                writer = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
                writer.writeheader()
            writer.writerow({k: _csv_cell(v) for k, v in row.items()})
            n += 1
        if writer is None:
            f.write("log_time_ns\n")
            columns = ["log_time_ns"]
    return n, columns


def _write_parquet(rows: Iterator[dict[str, Any]], target: Path, batch: int = 50000) -> tuple[int, list[str]]:
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - pyarrow is pinned in requirements.txt
        msg = "parquet export needs pyarrow (pip install -r requirements.txt); use --format csv meanwhile"
        raise ExportError(msg) from exc
    n = 0
    writer: Any = None
    columns: list[str] = []
    buf: list[dict[str, Any]] = []
    schema: Any = None

    def flush() -> None:
        nonlocal writer, schema
        if not buf:
            return
        table = pa.Table.from_pylist(buf, schema=schema)
        if writer is None:
            schema = table.schema
            writer = pq.ParquetWriter(str(target), schema, compression="zstd")
        writer.write_table(table)
        buf.clear()

    try:
        for row in rows:
            if not columns:
                columns = list(row)
            buf.append(row)
            n += 1
            if len(buf) >= batch:
                flush()
        flush()
        if writer is None:
            pq.write_table(pa.table({"log_time_ns": pa.array([], type=pa.int64())}), str(target))
            columns = ["log_time_ns"]
    finally:
        if writer is not None:
            writer.close()
    return n, columns
