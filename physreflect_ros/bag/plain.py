"""Plain-data form of messages (nested dicts, lists, numpy arrays) <-> rosbags message objects.

The plain form is what the core produces and what tests compare; both rosbags (bags) and rclpy
(topics, physreflect_ros.msgconv) convert to and from it, walking the same field definitions.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from rosbags.typesys.store import Typestore

from physreflect_ros.bag.errors import BagFormatError

# rosbags/ROS base type -> numpy dtype of its sequences
NUMERIC_DTYPES: dict[str, str] = {
    "bool": "bool",
    "byte": "uint8",
    "char": "uint8",
    "int8": "int8",
    "uint8": "uint8",
    "int16": "int16",
    "uint16": "uint16",
    "int32": "int32",
    "uint32": "uint32",
    "int64": "int64",
    "uint64": "uint64",
    "float32": "float32",
    "float64": "float64",
}
NODE_BASE, NODE_NAME, NODE_ARRAY, NODE_SEQUENCE = 1, 2, 3, 4


def fields_of(store: Typestore, typename: str) -> list[tuple[str, Any]]:
    """Field (name, type descriptor) pairs of a registered type."""
    try:
        return list(store.fielddefs[typename][1])
    except KeyError:
        msg = f"message type {typename!r} is not registered in the typestore"
        raise BagFormatError(msg) from None


def to_rosbags(plain: dict[str, Any], typename: str, store: Typestore) -> Any:
    """Build a rosbags message of `typename` from its plain form; missing fields get defaults."""
    cls = store.types[typename]
    kwargs: dict[str, Any] = {}
    for name, desc in fields_of(store, typename):
        kwargs[name] = _value_to_rosbags(plain.get(name), desc, store)
    return cls(**kwargs)


def _value_to_rosbags(value: Any, desc: Any, store: Typestore) -> Any:
    node, sub = int(desc[0]), desc[1]
    if node == NODE_BASE:
        base = sub[0]
        if base == "string":
            return "" if value is None else str(value)
        if base == "bool":
            return bool(value) if value is not None else False
        if base.startswith("float"):
            return float(value) if value is not None else 0.0
        return int(value) if value is not None else 0
    if node == NODE_NAME:
        return to_rosbags(value or {}, sub, store)
    inner = sub[0]
    items = [] if value is None else value
    if int(inner[0]) == NODE_BASE and inner[1][0] in NUMERIC_DTYPES:
        return np.asarray(items, dtype=NUMERIC_DTYPES[inner[1][0]]).reshape(-1)
    return [_value_to_rosbags(v, inner, store) for v in items]


def from_rosbags(msg: Any, store: Typestore) -> dict[str, Any]:
    """Plain form of a rosbags message (numeric sequences as numpy arrays)."""
    out: dict[str, Any] = {}
    for name, desc in fields_of(store, msg.__msgtype__):
        out[name] = _value_from_rosbags(getattr(msg, name), desc, store)
    return out


def _value_from_rosbags(value: Any, desc: Any, store: Typestore) -> Any:
    node, sub = int(desc[0]), desc[1]
    if node == NODE_BASE:
        return value
    if node == NODE_NAME:
        return from_rosbags(value, store)
    inner = sub[0]
    if int(inner[0]) == NODE_BASE and inner[1][0] in NUMERIC_DTYPES:
        return np.asarray(value, dtype=NUMERIC_DTYPES[inner[1][0]])
    return [_value_from_rosbags(v, inner, store) for v in value]


def plain_equal(a: Any, b: Any) -> bool:
    """Deep equality of plain forms, comparing arrays element-wise (exact)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(plain_equal(a[k], b[k]) for k in a)
    if isinstance(a, np.ndarray | list | tuple) and isinstance(b, np.ndarray | list | tuple):
        if len(a) != len(b):
            return False
        if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
            return bool(np.array_equal(np.asarray(a), np.asarray(b)))
        return all(plain_equal(x, y) for x, y in zip(a, b, strict=True))
    return bool(a == b)
