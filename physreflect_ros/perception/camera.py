"""A calibrated pinhole camera: intrinsics K and the optical frame's pose in the arm's base frame.

The optical frame is ROS's (REP 103/`sensor_msgs/CameraInfo`): z forward along the optical axis,
x right and y down in the image. Depth images hold z in that frame (metres), as a RealSense's do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class CameraError(ValueError):
    """A camera model or image does not make sense (size, intrinsics, encoding, NaN)."""


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics (K, image size) and extrinsics (rotation and position of the optical frame in base)."""

    width: int
    height: int
    k: np.ndarray  # (3, 3) fx 0 cx / 0 fy cy / 0 0 1
    rot_base_cam: np.ndarray  # (3, 3) optical frame axes in the base frame (columns)
    pos_base_cam: np.ndarray  # (3,) optical centre in the base frame (m)
    frame_id: str = "camera_optical"

    def __post_init__(self) -> None:
        k = np.asarray(self.k, dtype=np.float64).reshape(3, 3)
        r = np.asarray(self.rot_base_cam, dtype=np.float64).reshape(3, 3)
        p = np.asarray(self.pos_base_cam, dtype=np.float64).reshape(3)
        if self.width <= 0 or self.height <= 0:
            msg = f"camera image size must be positive, got {self.width}x{self.height}"
            raise CameraError(msg)
        if not (np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0 and k[2, 2] == 1.0):
            msg = f"camera intrinsics K must be finite with fx, fy > 0 and K[2,2] = 1, got {k.ravel().tolist()}"
            raise CameraError(msg)
        if not (np.all(np.isfinite(r)) and np.allclose(r @ r.T, np.eye(3), atol=1e-4) and np.linalg.det(r) > 0):
            msg = "camera rotation must be a proper rotation matrix (R R^T = I, det R = +1)"
            raise CameraError(msg)
        if not np.all(np.isfinite(p)):
            msg = "camera position must be finite"
            raise CameraError(msg)
        object.__setattr__(self, "k", k)
        object.__setattr__(self, "rot_base_cam", r)
        object.__setattr__(self, "pos_base_cam", p)

    @classmethod
    def from_fovy(cls, width: int, height: int, fovy_deg: float, rot_base_cam: np.ndarray,
                  pos_base_cam: np.ndarray, *, frame_id: str = "camera_optical") -> CameraModel:
        """Square pixels and the principal point at the image centre, from the vertical field of view."""
        f = 0.5 * height / np.tan(np.deg2rad(fovy_deg) / 2.0)
        k = np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])
        return cls(width, height, k, rot_base_cam, pos_base_cam, frame_id)

    @classmethod
    def from_camera_info(cls, width: int, height: int, k: np.ndarray, rot_base_cam: np.ndarray,
                         pos_base_cam: np.ndarray, *, frame_id: str = "camera_optical") -> CameraModel:
        """From CameraInfo's width, height and row-major K (9 values) and the extrinsic."""
        kk = np.asarray(k, dtype=np.float64)
        if kk.size != 9:
            msg = f"CameraInfo k must have 9 values, got {kk.size}"
            raise CameraError(msg)
        return cls(int(width), int(height), kk.reshape(3, 3), rot_base_cam, pos_base_cam, frame_id)

    def to_base(self, points_cam: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the optical frame -> base frame."""
        return np.asarray(points_cam) @ self.rot_base_cam.T + self.pos_base_cam

    def to_cam(self, points_base: np.ndarray) -> np.ndarray:
        """Points (N, 3) in the base frame -> optical frame."""
        return (np.asarray(points_base) - self.pos_base_cam) @ self.rot_base_cam

    def project(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixel coordinates (N, 2; u right, v down) and depth z (N,) of base-frame points."""
        pc = self.to_cam(np.atleast_2d(points_base))
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (pc[:, :2] / z[:, None]) * np.diag(self.k)[:2] + self.k[:2, 2]
        return uv, z

    def backproject(self, uv: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Optical-frame points (N, 3) of pixels (N, 2) at depths z (N,)."""
        uv = np.atleast_2d(uv)
        z = np.asarray(z, dtype=np.float64).reshape(-1)
        xy = (uv - self.k[:2, 2]) / np.diag(self.k)[:2]
        return np.column_stack([xy * z[:, None], z])


def decode_image(encoding: str, height: int, width: int, step: int, data: bytes | bytearray | memoryview,
                 *, is_bigendian: bool = False) -> np.ndarray:
    """A sensor_msgs/Image's pixels: rgb8/bgr8 -> (H, W, 3) uint8 RGB; 32FC1 -> float32 m; 16UC1 -> uint16 mm.

    CameraError names the problem (an unsupported encoding, a size that does not match width, height
    and step, big-endian data).
    """
    channels = {"rgb8": (3, np.uint8), "bgr8": (3, np.uint8), "32FC1": (1, np.float32), "16UC1": (1, np.uint16)}
    if encoding not in channels:
        msg = f"image encoding {encoding!r} is not supported (rgb8, bgr8 for colour; 32FC1 m or 16UC1 mm for depth)"
        raise CameraError(msg)
    if is_bigendian:
        msg = "big-endian image data is not supported"
        raise CameraError(msg)
    n, dtype = channels[encoding]
    row = width * n * np.dtype(dtype).itemsize
    if height <= 0 or width <= 0 or step < row:
        msg = f"{encoding} image of {width}x{height} needs step >= {row}, got step {step}"
        raise CameraError(msg)
    if len(data) != height * step:
        msg = f"{encoding} image of {width}x{height} (step {step}) needs {height * step} bytes, got {len(data)}"
        raise CameraError(msg)
    buf = np.frombuffer(bytes(data) if isinstance(data, memoryview) else data, dtype=np.uint8)
    rows = buf.reshape(height, step)[:, :row]
    img = np.ascontiguousarray(rows).view(dtype).reshape((height, width, n) if n > 1 else (height, width))
    if encoding == "bgr8":
        img = np.ascontiguousarray(img[:, :, ::-1])
    return img


def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in np.asarray(q, dtype=np.float64) / np.linalg.norm(q))
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def mat_to_quat(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix."""
    m = np.asarray(r, dtype=np.float64).reshape(3, 3)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    qq = np.asarray(q)
    return qq / np.linalg.norm(qq) * (1 if qq[0] >= 0 else -1)
