"""OpenVLA-OFT deploy server backend (moojink/openvla-oft vla-scripts/deploy.py): an action chunk per call.

Protocol: POST {url}/act, json-numpy body = the observation dict of OFT's LIBERO/ALOHA clients,
{"full_image": (H,W,3) uint8, "wrist_image": (H,W,3) uint8, "state": (P,) float proprio,
"instruction": str}; the server (get_vla_action) takes "full_image" plus every key containing
"wrist", normalizes "state" with its unnorm_key's proprio statistics, and answers the chunk as a
JSON list of json-numpy 7-D actions (NUM_ACTIONS_CHUNK of them: 8 for LIBERO), or "error".
unnorm_key is fixed on the server's command line, so it is not sent.

The chunk becomes the nominal segment of H actions: truncated when longer, extended by
`segment_fill` ("repeat" holds the last action) when shorter. It is decoded greedily (L1 head),
so PerturbedPolicy draws the K candidates around it, and a resample at the same step reuses it.

Proprio: `proprio_blocks` names state blocks (physreflect_ros/state_spec.py) joined in
order, plus "ee_axisangle", the tcp orientation as an axis-angle vector derived from ee_rot6. The
default "ee_pos,ee_axisangle,gripper" gives LIBERO's 8-D layout (eef position, axis-angle,
2 gripper values; ours are opening in m and command in [0,1], not two finger positions, so a
checkpoint must be fine-tuned on this arm in any case). The simulated arm has no wrist camera:
with wrist_source "overhead" the overhead frame is sent as the wrist image too, "wrist" uses the
camera/wrist/image_raw frames, "none" sends no wrist image (a server with num_images_in_input = 1).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.remote.actions import as_chunk
from physreflect_ros.policies.remote.config import WRIST_SOURCES
from physreflect_ros.policies.remote.openvla import unwrap_reply
from physreflect_ros.policies.remote.server import ServerPolicy
from physreflect_ros.state_spec import StateSpec

DERIVED_BLOCKS = {"ee_axisangle": 3}


def rotvec_from_rot6(r6: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) rad of the rotation whose first two matrix columns are r6[:3], r6[3:6]."""
    a, b = np.asarray(r6[:3], np.float64), np.asarray(r6[3:6], np.float64)
    c1 = a / max(float(np.linalg.norm(a)), 1e-12)
    b = b - c1 * float(c1 @ b)
    c2 = b / max(float(np.linalg.norm(b)), 1e-12)
    c3 = np.cross(c1, c2)
    m = np.stack([c1, c2, c3], axis=1)
    # via the quaternion: stable at 0 and near pi, where the trace formula loses the axis
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array([0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s])
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(max(1.0 + m[i, i] - m[j, j] - m[k, k], 1e-12))
        q = np.zeros(4)
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    if q[0] < 0:
        q = -q
    v = q[1:]
    n = float(np.linalg.norm(v))
    if n < 1e-12:
        return np.zeros(3)
    return v / n * 2.0 * np.arctan2(n, q[0])


def proprio_layout(spec: StateSpec, blocks: Sequence[str]) -> int:
    """Length of the proprio vector of these blocks; PolicyConfigError for an unknown block."""
    n = 0
    for b in blocks:
        if b in DERIVED_BLOCKS:
            if "ee_rot6" not in spec.blocks:
                msg = f"proprio block {b!r} needs the state block 'ee_rot6'; the layout has {list(spec.blocks)}"
                raise PolicyConfigError(msg)
            n += DERIVED_BLOCKS[b]
        elif b in spec.blocks:
            start, stop = spec.blocks[b]
            n += stop - start
        else:
            msg = f"unknown proprio block {b!r}; known: {[*spec.blocks, *DERIVED_BLOCKS]}"
            raise PolicyConfigError(msg)
    return n


def proprio_vector(state: np.ndarray, spec: StateSpec, blocks: Sequence[str]) -> np.ndarray:
    """float64 proprio of the abstract state: the named blocks in order (ee_axisangle derived)."""
    s = np.asarray(state, dtype=np.float64)
    if s.shape != (spec.dim,) or not np.all(np.isfinite(s)):
        msg = f"state must be finite with shape ({spec.dim},), got shape {s.shape}"
        raise PolicyInputError(msg)
    parts = [rotvec_from_rot6(s[spec.block("ee_rot6")]) if b == "ee_axisangle" else s[spec.block(b)] for b in blocks]
    return np.concatenate(parts) if parts else np.zeros(0)


def parse_oft_reply(reply: Any) -> np.ndarray:
    """(N,7) float64 chunk of an OFT /act reply (a list of 7-D actions, or one (N,7) array)."""
    return as_chunk(unwrap_reply(reply, ("actions", "action")))


class OpenVLAOFTPolicy(ServerPolicy):
    """DeterministicPolicy over an OpenVLA-OFT deploy server (wrap in PerturbedPolicy for K candidates)."""

    def __init__(self, client: Any, *, spec: StateSpec, proprio_blocks: Sequence[str] = ("ee_pos", "ee_axisangle",
                 "gripper"), wrist_source: str = "overhead", send_state: bool = True, **kwargs: Any) -> None:
        super().__init__(client, **kwargs)
        if wrist_source not in WRIST_SOURCES:
            msg = f"wrist_source must be one of {WRIST_SOURCES}, got {wrist_source!r}"
            raise PolicyConfigError(msg)
        self.spec = spec
        self.proprio_blocks = tuple(b.strip() for b in proprio_blocks if b.strip())
        self.proprio_dim = proprio_layout(spec, self.proprio_blocks)
        self.wrist_source = wrist_source
        self.send_state = send_state
        self.image_keys = ("overhead", "wrist") if wrist_source == "wrist" else ("overhead",)

    def act(self, state: np.ndarray, instruction: str, *, horizon: int,
            images: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Nominal segment (H,7): the server's chunk, truncated or extended to H."""
        full = self.image(images, "overhead")
        payload: dict[str, Any] = {"full_image": full}
        parts: list[Any] = [full]
        if self.wrist_source != "none":
            wrist = full if self.wrist_source == "overhead" else self.image(images, "wrist")
            payload["wrist_image"] = wrist
            parts.append(wrist)
        if self.send_state:
            payload["state"] = proprio_vector(state, self.spec, self.proprio_blocks)
            parts.append(payload["state"])
        payload["instruction"] = str(instruction)
        parts.append(instruction)

        def fetch() -> np.ndarray:
            return self.client.post(self.path, payload, encoding="json_numpy", parse=parse_oft_reply)
        return self.to_segment(self.cached(parts, fetch), horizon)
