"""What the server-backed policies share: the client, the action mapping, the images, a reply cache.

The cache holds the last reply per request: a greedy server (OpenVLA decodes with do_sample=False)
answers the same observation with the same chunk, so a resample attempt at the same step (same
image, same instruction, same state) reuses the nominal chunk, and PerturbedPolicy's fresh seed
gives the new candidates. One server round trip per decision step, not per attempt.
"""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from physreflect_ros.policies.base import ACTION_DIM
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.remote.actions import SEGMENT_FILLS, ActionMapping, fit_horizon
from physreflect_ros.policies.remote.http import HttpJsonClient
from physreflect_ros.policies.remote.images import check_image, resize_image


class ServerPolicy:
    """Base of the HTTP-backed policies (subclasses build the request and parse the reply)."""

    #: camera names (keys of `images`) the policy needs
    image_keys: tuple[str, ...] = ()

    def __init__(self, client: HttpJsonClient, *, mapping: ActionMapping | None = None, horizon: int = 8,
                 image_size: int = 256, segment_fill: str = "repeat", path: str = "/act") -> None:
        if segment_fill not in SEGMENT_FILLS:
            msg = f"segment_fill must be one of {SEGMENT_FILLS}, got {segment_fill!r}"
            raise PolicyConfigError(msg)
        if horizon < 1 or not 16 <= image_size <= 1024:
            msg = f"horizon must be >= 1 and image_size in [16, 1024], got {horizon}, {image_size}"
            raise PolicyConfigError(msg)
        self.client = client
        self.mapping = mapping or ActionMapping()
        self.horizon = int(horizon)
        self.image_size = int(image_size)
        self.segment_fill = segment_fill
        self.path = path
        self.clipped = 0  # action values clipped to the command bounds so far
        self._cache_key: str | None = None
        self._cache_value: np.ndarray | None = None
        self._lock = threading.Lock()

    @property
    def action_dim(self) -> int:
        """7: [dx, dy, dz, droll, dpitch, dyaw, gripper]."""
        return ACTION_DIM

    @property
    def default_horizon(self) -> int:
        """H of the nominal segment."""
        return self.horizon

    def reset(self) -> None:
        """Forget the cached reply (a new episode)."""
        with self._lock:
            self._cache_key, self._cache_value = None, None

    def image(self, images: Mapping[str, np.ndarray] | None, key: str) -> np.ndarray:
        """The named camera image resized to image_size x image_size; PolicyInputError when missing."""
        if not images or key not in images:
            have = sorted(images) if images else []
            msg = (f"{type(self).__name__} needs the {key!r} camera image, got {have or 'none'} "
                   f"(is the arm driver's camera on: camera_rate_hz > 0?)")
            raise PolicyInputError(msg)
        return resize_image(check_image(images[key], f"{key!r} image"), self.image_size)

    def cached(self, parts: list[Any], fetch: Callable[[], np.ndarray]) -> np.ndarray:
        """fetch() unless the same request (by content hash of `parts`) was answered last."""
        h = hashlib.blake2b(digest_size=16)
        for p in parts:
            h.update(np.ascontiguousarray(p).tobytes() if isinstance(p, np.ndarray) else repr(p).encode())
            h.update(b"\x00")
        key = h.hexdigest()
        with self._lock:
            if key == self._cache_key and self._cache_value is not None:
                return self._cache_value.copy()
        value = fetch()
        with self._lock:
            self._cache_key, self._cache_value = key, value.copy()
        return value

    def to_segment(self, chunk: np.ndarray, horizon: int) -> np.ndarray:
        """(N,7) validated server chunk -> (H,7) float32 segment in our units and bounds."""
        ours, n = self.mapping.to_ours(chunk)
        self.clipped += n
        return fit_horizon(ours, horizon, self.segment_fill).astype(np.float32)
