"""Camera frames for policy servers: buffers to RGB, area/bilinear resize (numpy only)."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.policies.errors import PolicyInputError
from physreflect_ros.policies.remote.images import image_from_buffer, resize_image

RNG = np.random.default_rng(3)


@pytest.mark.parametrize(("src", "size"), [(128, 256), (256, 128), (300, 256), (200, 256), (256, 256), (7, 3)])
def test_constant_image_stays_constant(src: int, size: int) -> None:
    img = np.full((src, src + 5, 3), (10, 128, 250), np.uint8)
    out = resize_image(img, size)
    assert out.shape == (size, size, 3) and out.dtype == np.uint8
    assert np.all(out == img[0, 0])


def test_integer_downscale_is_the_block_mean() -> None:
    img = RNG.integers(0, 256, (8, 8, 3)).astype(np.uint8)
    want = img.reshape(4, 2, 4, 2, 3).astype(np.float64).mean(axis=(1, 3))
    np.testing.assert_array_equal(resize_image(img, 4), np.rint(want).astype(np.uint8))


def test_upscale_is_bilinear_and_keeps_the_mean() -> None:
    ramp = np.tile(np.linspace(0, 255, 64), (64, 1)).astype(np.uint8)
    img = np.stack([ramp] * 3, axis=-1)
    out = resize_image(img, 256)
    row = out[10, :, 0].astype(int)
    assert np.all(np.diff(row) >= 0)  # a ramp stays monotone, no ringing
    assert abs(float(out.mean()) - float(img.mean())) < 1.0


def test_identity_size_returns_the_same_pixels() -> None:
    img = RNG.integers(0, 256, (16, 16, 3)).astype(np.uint8)
    np.testing.assert_array_equal(resize_image(img, 16), img)


def test_buffer_with_row_padding_and_bgr() -> None:
    rgb = RNG.integers(0, 256, (3, 4, 3)).astype(np.uint8)
    padded = np.zeros((3, 16), np.uint8)
    padded[:, :12] = rgb.reshape(3, 12)
    np.testing.assert_array_equal(image_from_buffer(padded.tobytes(), 3, 4, "rgb8", 16), rgb)
    bgr = rgb[:, :, ::-1].copy()
    np.testing.assert_array_equal(image_from_buffer(bgr.tobytes(), 3, 4, "bgr8", 12), rgb)
    rgba = np.concatenate([rgb, np.full((3, 4, 1), 7, np.uint8)], axis=-1)
    np.testing.assert_array_equal(image_from_buffer(bytearray(rgba.tobytes()), 3, 4, "rgba8", 16), rgb)


@pytest.mark.parametrize(("args", "needle"), [
    ((b"\x00" * 36, 3, 4, "mono8", 12), "encoding"),
    ((b"\x00" * 35, 3, 4, "rgb8", 12), "needs 36"),
    ((b"\x00" * 36, 3, 4, "rgb8", 11), "step"),
    ((b"", 0, 4, "rgb8", 12), "invalid"),
])
def test_bad_buffers_are_refused_with_the_reason(args: tuple, needle: str) -> None:
    with pytest.raises(PolicyInputError, match=needle):
        image_from_buffer(*args)


def test_resize_refuses_non_rgb_uint8() -> None:
    with pytest.raises(PolicyInputError, match="uint8"):
        resize_image(np.zeros((4, 4), np.uint8), 8)
    with pytest.raises(PolicyInputError, match="uint8"):
        resize_image(np.zeros((4, 4, 3), np.float32), 8)
