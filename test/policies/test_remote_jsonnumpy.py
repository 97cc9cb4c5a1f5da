"""json-numpy: the wire format of OpenVLA's deploy servers, round trips and refusals (never unpickles)."""

from __future__ import annotations

import base64
import json
import pickle

import numpy as np
import pytest

from physreflect_ros.policies.errors import PolicyError
from physreflect_ros.policies.remote import jsonnumpy
from physreflect_ros.policies.remote.errors import JsonNumpyError


@pytest.mark.parametrize("value", [
    np.arange(7, dtype=np.float64),
    np.arange(12, dtype=np.float32).reshape(3, 4),
    np.random.default_rng(0).integers(0, 256, (4, 5, 3)).astype(np.uint8),
    np.array([True, False]),
    np.arange(6, dtype=">i4").reshape(2, 3),  # big-endian survives: the descr carries the byte order
    np.array([1 + 2j], dtype=np.complex64),
    np.zeros((0, 7)),
    np.arange(20.0).reshape(4, 5)[:, ::2],  # not C-contiguous
])
def test_round_trip_keeps_values_dtype_and_shape(value: np.ndarray) -> None:
    back = jsonnumpy.loads(jsonnumpy.dumps({"a": value, "nested": [value]}))
    for got in (back["a"], back["nested"][0]):
        assert isinstance(got, np.ndarray)
        assert got.dtype == value.dtype and got.shape == value.shape
        np.testing.assert_array_equal(got, value)
        assert got.flags.writeable


def test_the_object_is_the_json_numpy_package_format() -> None:
    # what json_numpy.default produces for np.array([1.0, 2.0], '<f4'): base64 of the raw bytes
    obj = json.loads(jsonnumpy.dumps(np.array([1.0, 2.0], dtype="<f4")))
    assert obj == {"__numpy__": base64.b64encode(np.array([1.0, 2.0], "<f4").tobytes()).decode(),
                   "dtype": "<f4", "shape": [2]}
    # and a scalar decodes to a numpy scalar, as json_numpy does for shape [] (np.float64 is a float
    # subclass, so json writes it as a plain number and only other scalars take this path)
    s = jsonnumpy.loads(jsonnumpy.dumps(np.float32(2.5)))
    assert isinstance(s, np.float32) and s == 2.5
    assert jsonnumpy.loads(jsonnumpy.dumps({"v": np.float64(2.5)})) == {"v": 2.5}


def test_hand_written_object_as_a_server_sends_it() -> None:
    raw = np.array([0.1, -0.2, 0.3, 0, 0, 0, 1], dtype="<f8")
    text = json.dumps({"__numpy__": base64.b64encode(raw.tobytes()).decode(), "dtype": "<f8", "shape": [7]})
    np.testing.assert_array_equal(jsonnumpy.loads(text), raw)


@pytest.mark.parametrize(("obj", "needle"), [
    ({"__numpy__": "gASVAAAAAAAAAAA=", "dtype": "|O", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "object", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": [["a", "<f4"], ["b", "<f4"]], "shape": [1]}, "descr string"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "f4,f4", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "V8", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<U2", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<M8[s]", "shape": [1]}, "refused dtype"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "no such", "shape": [1]}, "not a numpy dtype"),
    ({"__numpy__": "not base64!", "dtype": "<f8", "shape": [1]}, "base64"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<f8", "shape": [2]}, "needs 16"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<f8", "shape": [-1]}, "non-negative"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<f8", "shape": [True]}, "non-negative"),
    ({"__numpy__": "AAAAAAAAAAA=", "dtype": "<f8", "shape": "8"}, "shape"),
    ({"__numpy__": 12, "dtype": "<f8", "shape": [1]}, "base64 string"),
    ({"__numpy__": "", "dtype": "<f8", "shape": [1 << 40]}, "over the"),
])
def test_bad_objects_are_refused_with_a_reason(obj: dict, needle: str) -> None:
    with pytest.raises(JsonNumpyError, match=needle) as info:
        jsonnumpy.loads(json.dumps(obj))
    assert isinstance(info.value, PolicyError)


def test_decoding_never_unpickles(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[object] = []
    monkeypatch.setattr(pickle, "loads", lambda *a, **k: calls.append(a))
    monkeypatch.setattr(pickle, "load", lambda *a, **k: calls.append(a))
    evil = base64.b64encode(pickle.dumps(["not", "data"])).decode()
    with pytest.raises(JsonNumpyError):
        jsonnumpy.loads(json.dumps({"__numpy__": evil, "dtype": "|O", "shape": [2]}))
    assert calls == []


def test_encoding_refuses_object_arrays_and_nan_outside_arrays() -> None:
    with pytest.raises(JsonNumpyError, match="refused dtype"):
        jsonnumpy.dumps(np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="not JSON compliant"):
        jsonnumpy.dumps({"x": float("nan")})
    # inside an array NaN is just bytes (the reply validators reject it later)
    assert np.isnan(jsonnumpy.loads(jsonnumpy.dumps(np.array([np.nan])))[0])


def test_plain_json_sends_arrays_as_lists() -> None:
    assert json.loads(jsonnumpy.dumps_plain({"s": np.array([1.5, 2.0], np.float32)})) == {"s": [1.5, 2.0]}


def test_malformed_json_is_a_json_error_not_an_array_error() -> None:
    with pytest.raises(json.JSONDecodeError):
        jsonnumpy.loads('{"__numpy__": "AAAA", "dtype"')
