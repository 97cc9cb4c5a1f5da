"""Seeded random contents for every field of our messages, shared by the interface tests."""

from __future__ import annotations

from typing import Any

import numpy as np

from physreflect_ros.bag.plain import NODE_BASE, NODE_NAME, NUMERIC_DTYPES, fields_of

_INT_RANGES = {
    "int8": (-128, 127), "uint8": (0, 255), "int16": (-32768, 32767), "uint16": (0, 65535),
    "int32": (-(2**31), 2**31 - 1), "uint32": (0, 2**32 - 1),
    "int64": (-(2**62), 2**62), "uint64": (0, 2**63), "byte": (0, 255), "char": (0, 255),
}


def _scalar(base: str, rng: np.random.Generator) -> Any:
    if base == "string":
        return "".join(rng.choice(list("abc xyz_[]ä"), size=int(rng.integers(0, 12))))
    if base == "bool":
        return bool(rng.integers(0, 2))
    if base == "float32":
        # a float32 value, so both sides of every comparison hold it exactly
        return float(np.float32(rng.normal() * 10))
    if base == "float64":
        return float(rng.normal() * 10)
    lo, hi = _INT_RANGES[base]
    return int(rng.integers(lo, hi, dtype=np.int64))


def random_plain(store: Any, typename: str, rng: np.random.Generator) -> dict[str, Any]:
    """Plain form of `typename` with every field set to a seeded random value."""
    out: dict[str, Any] = {}
    for name, desc in fields_of(store, typename):
        out[name] = _random_value(store, desc, rng)
    return out


def _random_value(store: Any, desc: Any, rng: np.random.Generator) -> Any:
    node, sub = int(desc[0]), desc[1]
    if node == NODE_BASE:
        return _scalar(sub[0], rng)
    if node == NODE_NAME:
        return random_plain(store, sub, rng)
    inner, n = sub[0], int(rng.integers(0, 6))
    if int(inner[0]) == NODE_BASE and inner[1][0] in NUMERIC_DTYPES:
        return np.asarray([_scalar(inner[1][0], rng) for _ in range(n)], dtype=NUMERIC_DTYPES[inner[1][0]])
    return [_random_value(store, inner, rng) for _ in range(n)]


_SIZES = {"bool": 1, "byte": 1, "char": 1, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2,
          "int32": 4, "uint32": 4, "float32": 4, "int64": 8, "uint64": 8, "float64": 8}


def cdr_data_mask(store: Any, typename: str, data: bytes) -> np.ndarray:
    """Mark the bytes of a little-endian CDR message that carry content (False = alignment padding).

    Fast CDR (rclpy) leaves alignment padding uninitialised while rosbags writes zeros, so a byte
    comparison must skip the padding and only the padding.
    """
    mask = np.zeros(len(data), dtype=bool)
    mask[:4] = True  # encapsulation header
    origin = 4
    pos = origin

    def take(n: int) -> None:
        nonlocal pos
        mask[pos : pos + n] = True
        pos += n

    def align(n: int) -> None:
        nonlocal pos
        pos += (-(pos - origin)) % n

    def u32() -> int:
        align(4)
        value = int.from_bytes(data[pos : pos + 4], "little")
        take(4)
        return value

    def walk_type(name: str) -> None:
        for _field, desc in fields_of(store, name):
            walk(desc)

    def walk(desc: Any) -> None:
        node, sub = int(desc[0]), desc[1]
        if node == NODE_BASE:
            if sub[0] == "string":
                take(u32())
            else:
                align(_SIZES[sub[0]])
                take(_SIZES[sub[0]])
        elif node == NODE_NAME:
            walk_type(sub)
        else:
            inner = sub[0]
            count = u32()
            if int(inner[0]) == NODE_BASE and inner[1][0] in _SIZES:
                if count:
                    align(_SIZES[inner[1][0]])
                take(count * _SIZES[inner[1][0]])
            else:
                for _ in range(count):
                    walk(inner)

    walk_type(typename)
    if pos != len(data):
        msg = f"CDR walk of {typename} ended at byte {pos}, message has {len(data)}"
        raise AssertionError(msg)
    return mask
