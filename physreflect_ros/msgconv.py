"""Plain-data form <-> rclpy message objects, by introspecting the generated message classes.

Used by the nodes (thin adapters) and tests. Imports the generated message modules only, not rclpy.
"""

from __future__ import annotations

import array
import importlib
from typing import Any

import numpy as np

# rosidl field type strings -> numpy dtypes for sequences
_SEQ_DTYPES = {
    "boolean": "bool",
    "octet": "uint8",
    "uint8": "uint8",
    "int8": "int8",
    "uint16": "uint16",
    "int16": "int16",
    "uint32": "uint32",
    "int32": "int32",
    "uint64": "uint64",
    "int64": "int64",
    "float": "float32",
    "double": "float64",
}


# numpy dtype -> array.array typecode of the generated message's numeric sequences
_TYPECODES = {"float32": "f", "float64": "d", "uint8": "B", "int8": "b", "uint16": "H", "int16": "h",
              "uint32": "I", "int32": "i", "uint64": "Q", "int64": "q"}


def as_array(values: Any, dtype: str) -> array.array:
    """array.array of a numeric sequence, built from bytes.

    The generated setters store an array.array as it is; anything else is converted element by
    element in Python, which for candidate sets and transitions cost more than the DDS hop.
    """
    arr = np.ascontiguousarray(np.asarray(values, dtype=dtype).reshape(-1))
    out = array.array(_TYPECODES[dtype])
    out.frombytes(arr.tobytes())
    return out


def message_class(typename: str) -> type:
    """'physreflect_msgs/msg/Transition' -> the generated rclpy message class."""
    parts = typename.split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3:
        msg = f"expected a type name like 'pkg/msg/Name', got {typename!r}"
        raise ValueError(msg)
    module = importlib.import_module(f"{parts[0]}.{parts[1]}")
    cls: type = getattr(module, parts[2])
    return cls


def _seq_inner(ftype: str) -> str | None:
    if ftype.startswith("sequence<"):
        return ftype[len("sequence<") : -1].split(",", maxsplit=1)[0]
    if ftype.endswith("]") and "[" in ftype:
        return ftype[: ftype.index("[")]
    return None


def to_rclpy(plain: dict[str, Any], cls: type) -> Any:
    """Build an rclpy message of class `cls` from its plain form; missing fields keep defaults."""
    msg = cls()
    for name, ftype in cls.get_fields_and_field_types().items():  # type: ignore[attr-defined]
        if name not in plain or plain[name] is None:
            continue
        value = plain[name]
        inner = _seq_inner(ftype)
        if inner is not None:
            if inner in _SEQ_DTYPES:
                dtype = _SEQ_DTYPES[inner]
                if inner == "boolean":  # bool sequences are plain lists in rclpy
                    setattr(msg, name, [bool(v) for v in np.asarray(value).reshape(-1)])
                else:
                    setattr(msg, name, as_array(value, dtype))
            elif "/" in inner:
                sub = message_class(inner)
                setattr(msg, name, [to_rclpy(v, sub) for v in value])
            else:
                setattr(msg, name, [str(v) for v in value])
        elif "/" in ftype:
            setattr(msg, name, to_rclpy(value, message_class(ftype)))
        else:
            setattr(msg, name, value)
    return msg


def from_rclpy(msg: Any) -> dict[str, Any]:
    """Plain form of an rclpy message (numeric sequences as numpy arrays)."""
    out: dict[str, Any] = {}
    for name, ftype in msg.get_fields_and_field_types().items():
        value = getattr(msg, name)
        inner = _seq_inner(ftype)
        if inner is not None:
            if inner in _SEQ_DTYPES:
                out[name] = np.asarray(value, dtype=_SEQ_DTYPES[inner])
            elif "/" in inner:
                out[name] = [from_rclpy(v) for v in value]
            else:
                out[name] = list(value)
        elif "/" in ftype:
            out[name] = from_rclpy(value)
        else:
            out[name] = value
    return out
