"""The json-numpy wire format that OpenVLA's and OpenVLA-OFT's deploy servers speak, with numpy only.

An array (or numpy scalar) travels as a JSON object
    {"__numpy__": "<base64 of the raw C-order bytes>", "dtype": "<f4", "shape": [7]}
where dtype is numpy's descr string (byte order + kind + item size) and shape [] is a scalar. This
is the format of the json_numpy package (Crimson-Crow/json-numpy) that the servers patch into
`json`; we implement it here rather than depend on it.

Decoding never unpickles: only fixed-size plain dtypes (bool, signed/unsigned int, float, complex)
are accepted; object, structured, string, void and datetime dtypes are refused with JsonNumpyError,
because an object array cannot be rebuilt from raw bytes without pickle, which would let a
server (or anyone between us and it) run code here.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
from typing import Any

import numpy as np

from physreflect_ros.policies.remote.errors import JsonNumpyError

MARKER = "__numpy__"
# bool, signed int, unsigned int, float, complex: raw bytes are the whole value, no pointers
ALLOWED_KINDS = frozenset("biufc")
# one decoded array may not exceed this (a 256x256x3 image is 192 KiB; a chunk of actions far less)
MAX_ARRAY_BYTES = 64 * 1024 * 1024


def _check_dtype(dtype: np.dtype[Any], what: str) -> None:
    if dtype.kind not in ALLOWED_KINDS or dtype.hasobject or dtype.fields is not None or dtype.subdtype is not None:
        msg = (f"{what}: refused dtype {dtype.str!r} (kind {dtype.kind!r}); only bool, int, uint, float and complex "
               f"arrays are allowed (object arrays would need unpickling)")
        raise JsonNumpyError(msg)


def encode_array(value: np.ndarray | np.generic) -> dict[str, Any]:
    """The json-numpy object of an array or numpy scalar (C-order raw bytes, base64)."""
    arr = np.asarray(value)
    _check_dtype(arr.dtype, "encode")
    data = np.ascontiguousarray(arr).tobytes()
    return {MARKER: base64.b64encode(data).decode("ascii"), "dtype": arr.dtype.str, "shape": list(arr.shape)}


def decode_array(obj: dict[str, Any]) -> np.ndarray | np.generic:
    """The array of a json-numpy object; raises JsonNumpyError for anything but a plain numeric array."""
    data, descr, shape = obj.get(MARKER), obj.get("dtype"), obj.get("shape")
    if not isinstance(data, str):
        msg = f"json-numpy '{MARKER}' must be a base64 string, got {type(data).__name__}"
        raise JsonNumpyError(msg)
    if not isinstance(descr, str):
        # a list here is a structured dtype's descr; those are refused, as is anything not a string
        msg = f"json-numpy 'dtype' must be a descr string like '<f4', got {descr!r:.80}"
        raise JsonNumpyError(msg)
    try:
        dtype = np.dtype(descr)
    except (TypeError, ValueError) as exc:
        msg = f"json-numpy 'dtype' {descr!r:.80} is not a numpy dtype: {exc}"
        raise JsonNumpyError(msg) from None
    _check_dtype(dtype, "decode")
    if not isinstance(shape, list) or any(isinstance(n, bool) or not isinstance(n, int) or n < 0 for n in shape):
        msg = f"json-numpy 'shape' must be a list of non-negative integers, got {shape!r:.80}"
        raise JsonNumpyError(msg)
    count = math.prod(shape)
    nbytes = count * dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        msg = f"json-numpy array of shape {shape} {dtype.str} is {nbytes} bytes, over the {MAX_ARRAY_BYTES} limit"
        raise JsonNumpyError(msg)
    try:
        raw = base64.b64decode(data, validate=True)
    except (binascii.Error, ValueError) as exc:
        msg = f"json-numpy '{MARKER}' is not valid base64: {exc}"
        raise JsonNumpyError(msg) from None
    if len(raw) != nbytes:
        msg = f"json-numpy data has {len(raw)} bytes, shape {shape} of {dtype.str} needs {nbytes}"
        raise JsonNumpyError(msg)
    # copy: frombuffer's view is read-only and would pin the whole reply in memory
    arr = np.frombuffer(raw, dtype=dtype, count=count).reshape(shape).copy()
    return arr[()] if not shape else arr


def object_hook(obj: dict[str, Any]) -> Any:
    """json.loads object_hook: json-numpy objects become arrays, other objects stay dicts."""
    if MARKER in obj:
        return decode_array(obj)
    return obj


def _default(o: Any) -> Any:
    if isinstance(o, np.ndarray | np.generic):
        return encode_array(o)
    msg = f"Object of type {type(o).__name__} is not JSON serializable"
    raise TypeError(msg)


def _plain_default(o: Any) -> Any:
    if isinstance(o, np.ndarray | np.generic):
        return o.tolist()
    msg = f"Object of type {type(o).__name__} is not JSON serializable"
    raise TypeError(msg)


def dumps(obj: Any) -> str:
    """JSON text with numpy arrays as json-numpy objects (NaN/inf outside arrays are refused)."""
    return json.dumps(obj, default=_default, allow_nan=False, separators=(",", ":"))


def dumps_plain(obj: Any) -> str:
    """JSON text with numpy arrays as nested lists (for servers that speak plain JSON)."""
    return json.dumps(obj, default=_plain_default, allow_nan=False, separators=(",", ":"))


def loads(text: str | bytes) -> Any:
    """Parse JSON text, turning json-numpy objects into arrays.

    Raises json.JSONDecodeError for text that is not JSON and JsonNumpyError for a bad array object.
    """
    return json.loads(text, object_hook=object_hook)
