"""Camera frames for VLA servers, numpy only: raw buffers to (H,W,3) uint8 RGB, and resizing.

Resizing goes to a square size x size (OpenVLA's clients send 256x256 and the server resizes to
its 224x224 input; aspect ratio is not kept, as in OpenVLA's own resize). Each axis is resampled
by a weight matrix: area averaging when shrinking (every source pixel contributes by its overlap,
so no aliasing), bilinear interpolation with pixel-centre alignment when growing.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from physreflect_ros.policies.errors import PolicyInputError

CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}


def image_from_buffer(data: bytes | bytearray | memoryview | np.ndarray, height: int, width: int, encoding: str,
                      step: int) -> np.ndarray:
    """(H,W,3) uint8 RGB copy of a sensor_msgs/Image-style buffer (rows may be padded to `step` bytes)."""
    if encoding not in CHANNELS:
        msg = f"image encoding must be one of {sorted(CHANNELS)}, got {encoding!r}"
        raise PolicyInputError(msg)
    c = CHANNELS[encoding]
    if height < 1 or width < 1 or step < width * c:
        msg = f"image size {width}x{height} with step {step} bytes is invalid for {encoding} ({c} bytes a pixel)"
        raise PolicyInputError(msg)
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.astype(np.uint8).ravel()
    if buf.size != height * step:
        msg = f"image data has {buf.size} bytes, {width}x{height} {encoding} with step {step} needs {height * step}"
        raise PolicyInputError(msg)
    px = buf.reshape(height, step)[:, : width * c].reshape(height, width, c)
    if encoding.startswith("bgr"):
        px = px[:, :, 2::-1]
    return np.ascontiguousarray(px[:, :, :3])


def check_image(img: np.ndarray, what: str = "image") -> np.ndarray:
    """img if it is (H,W,3) uint8, else PolicyInputError."""
    arr = np.asarray(img)
    if arr.ndim != 3 or arr.shape[2] != 3 or arr.dtype != np.uint8 or arr.shape[0] < 1 or arr.shape[1] < 1:
        msg = f"{what} must be an (H, W, 3) uint8 RGB array, got shape {arr.shape} dtype {arr.dtype}"
        raise PolicyInputError(msg)
    return arr


@lru_cache(maxsize=16)
def _weights(n_in: int, n_out: int) -> np.ndarray:
    # (n_out, n_in) resampling matrix along one axis; rows sum to 1
    w = np.zeros((n_out, n_in), dtype=np.float32)
    if n_out < n_in:
        s = n_in / n_out
        for i in range(n_out):
            a, b = i * s, (i + 1) * s
            j0, j1 = int(np.floor(a)), min(n_in, int(np.ceil(b)))
            for j in range(j0, j1):
                w[i, j] = min(b, j + 1) - max(a, j)
    else:
        # pixel centres aligned: output i sits at source coordinate (i + 0.5) * n_in / n_out - 0.5
        x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0.0, n_in - 1)
        lo = np.floor(x).astype(int)
        hi = np.minimum(lo + 1, n_in - 1)
        f = (x - lo).astype(np.float32)
        rows = np.arange(n_out)
        np.add.at(w, (rows, lo), 1.0 - f)
        np.add.at(w, (rows, hi), f)
    return w / w.sum(axis=1, keepdims=True)


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """(size,size,3) uint8 resample of an (H,W,3) uint8 image (area when shrinking, bilinear when growing)."""
    arr = check_image(img)
    if not 1 <= size <= 4096:
        msg = f"image size must be in [1, 4096], got {size}"
        raise PolicyInputError(msg)
    h, w = arr.shape[:2]
    if (h, w) == (size, size):
        return np.ascontiguousarray(arr)
    wy, wx = _weights(h, size), _weights(w, size)
    rows = (wy @ arr.reshape(h, w * 3).astype(np.float32)).reshape(size, w, 3)
    out = np.einsum("iwc,jw->ijc", rows, wx)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
