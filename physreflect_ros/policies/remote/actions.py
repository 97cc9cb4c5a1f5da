"""Server replies -> our actions: validation, unit and gripper conventions, bounds, horizon.

Our action (policies.base.ACTION_DIM, sim/physics.py): [dx, dy, dz] tcp displacement in m,
[droll, dpitch, dyaw] in rad about the base-frame axes, gripper g in [0, 1] with 1 = closed.
OpenVLA (and OFT) emit the same 7-D layout, de-normalized to the units of the dataset named by
unnorm_key, with the RLDS gripper convention 0 = close, 1 = open (openvla experiments/robot/
robot_utils.py, invert_gripper_action); gripper "openvla" maps it to ours as 1 - g.

Bad replies are refused, never repaired: a wrong shape, a non-numeric value or NaN/inf raises
ReplyError, so nothing reaches the arm. Finite values outside the bounds are clipped to the
arm driver's command bounds (COMMAND_LOW/HIGH, equal to nodes/arm_driver.ACTION_LIMIT; the driver
rejects anything beyond them); the controller in sim/physics.py then clamps tighter per step
(|dpos| <= 0.05 m, |drot| <= 0.3 rad) and reports it in StepReport.clamp_reasons, so a scale
mistake shows up in the bag instead of as a silently held arm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.policies.base import ACTION_DIM
from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.remote.errors import ReplyError


def _float32_inside(bound: np.ndarray) -> np.ndarray:
    # float32(0.2) is 0.2000000030 > 0.2: the driver (float64 check on float32 messages) would reject
    # an action clipped to it, so round every bound toward zero
    b32 = bound.astype(np.float32)
    over = np.abs(b32.astype(np.float64)) > np.abs(bound)
    return np.where(over, np.nextafter(b32, np.float32(0)), b32).astype(np.float32)


# the arm driver's command bounds (m, rad, gripper) as float32 that pass its check; test_remote_factory
# checks them against nodes/arm_driver.ACTION_LIMIT
COMMAND_LOW = _float32_inside(np.array([-0.2, -0.2, -0.2, -1.0, -1.0, -1.0, 0.0]))
COMMAND_HIGH = _float32_inside(np.array([0.2, 0.2, 0.2, 1.0, 1.0, 1.0, 1.0]))

# gripper conventions of servers: "openvla" [0,1] 1 = open (RLDS); "closed_high" [0,1] 1 = closed
# (ours); "signed" [-1,1] +1 = closed (robosuite/LIBERO after OpenVLA's process_action)
GRIPPER_CONVENTIONS = ("openvla", "closed_high", "signed")
# how a reply shorter than the horizon H is extended: "repeat" the last action (keep moving the
# same way, what OpenVLA-OFT's chunks and the builtin policy's "repeat" do); "still" = zero motion
# with the last gripper command
SEGMENT_FILLS = ("repeat", "still")
MAX_CHUNK = 1024  # rows of one reply; more is a server bug, not a plan


@dataclass(frozen=True)
class ActionMapping:
    """Scales and gripper convention from a server's action units to ours."""

    scale_pos: float = 1.0  # our m per server position unit
    scale_rot: float = 1.0  # our rad per server rotation unit
    gripper: str = "openvla"

    def __post_init__(self) -> None:
        for name in ("scale_pos", "scale_rot"):
            v = getattr(self, name)
            if not np.isfinite(v) or v <= 0:
                msg = f"ActionMapping.{name} must be finite and > 0, got {v!r}"
                raise PolicyConfigError(msg)
        if self.gripper not in GRIPPER_CONVENTIONS:
            msg = f"ActionMapping.gripper must be one of {GRIPPER_CONVENTIONS}, got {self.gripper!r}"
            raise PolicyConfigError(msg)

    def to_ours(self, actions: np.ndarray) -> tuple[np.ndarray, int]:
        """(N,7) finite server actions -> (N,7) float32 ours, clipped to the command bounds; and how many
        values were clipped."""
        a = np.array(actions, dtype=np.float64, copy=True)
        a[:, :3] *= self.scale_pos
        a[:, 3:6] *= self.scale_rot
        g = a[:, 6]
        if self.gripper == "openvla":
            a[:, 6] = 1.0 - g
        elif self.gripper == "signed":
            a[:, 6] = (g + 1.0) / 2.0
        clipped = np.clip(a, COMMAND_LOW, COMMAND_HIGH)
        n = int(np.count_nonzero(clipped != a))
        return clipped.astype(np.float32), n


def numeric_array(value: Any, what: str = "action") -> np.ndarray:
    """float64 array of a decoded reply value; ReplyError when it is not a numeric array."""
    if isinstance(value, str):
        if value.strip().lower() == "error":
            msg = f"server answered 'error' instead of an {what} (its model call raised; see the server's log)"
            raise ReplyError(msg, kind="error_reply")
        msg = f"expected a numeric {what}, got the string {value[:80]!r}"
        raise ReplyError(msg, kind="bad_reply")
    if isinstance(value, dict) or value is None or isinstance(value, bool):
        kind = "dict with keys " + str(sorted(value)[:8]) if isinstance(value, dict) else repr(value)
        msg = f"expected a numeric {what}, got {kind}"
        raise ReplyError(msg, kind="bad_reply")
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError) as exc:  # ragged nested lists
        msg = f"expected a numeric {what}, got an irregular structure ({exc})"
        raise ReplyError(msg, kind="shape") from None
    if arr.dtype.kind not in "iuf":
        msg = f"expected a numeric {what}, got values of type {arr.dtype} (shape {arr.shape})"
        raise ReplyError(msg, kind="bad_reply")
    return arr.astype(np.float64)


def check_finite(arr: np.ndarray, what: str = "action") -> np.ndarray:
    """arr, or ReplyError(kind='nan') naming where the first NaN/inf is."""
    bad = ~np.isfinite(arr)
    if bad.any():
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        msg = f"{what} contains NaN or inf ({int(bad.sum())} values, first at index {where}); nothing is executed"
        raise ReplyError(msg, kind="nan")
    return arr


def as_action(value: Any) -> np.ndarray:
    """One 7-D action (7,) from a reply value (accepts (1,7)); ReplyError otherwise."""
    arr = numeric_array(value, "action")
    if arr.shape == (1, ACTION_DIM):
        arr = arr[0]
    if arr.shape != (ACTION_DIM,):
        msg = f"expected one {ACTION_DIM}-D action, got shape {arr.shape}"
        raise ReplyError(msg, kind="shape")
    return check_finite(arr)


def as_chunk(value: Any) -> np.ndarray:
    """An action chunk (N,7), N >= 1, from a reply value (a single (7,) action is a chunk of one)."""
    arr = numeric_array(value, "action chunk")
    if arr.shape == (ACTION_DIM,):
        arr = arr[None]
    if arr.ndim != 2 or arr.shape[1] != ACTION_DIM or not 1 <= arr.shape[0] <= MAX_CHUNK:
        msg = f"expected an action chunk of shape (N, {ACTION_DIM}) with 1 <= N <= {MAX_CHUNK}, got shape {arr.shape}"
        raise ReplyError(msg, kind="shape")
    return check_finite(arr, "action chunk")


def as_candidates(value: Any, k: int) -> np.ndarray:
    """K candidate chunks (K,N,7) from a reply value; at least k candidates, the first k are kept."""
    arr = numeric_array(value, "candidate set")
    if arr.ndim != 3 or arr.shape[2] != ACTION_DIM or arr.shape[0] < k or not 1 <= arr.shape[1] <= MAX_CHUNK:
        msg = f"expected candidates of shape (K >= {k}, N, {ACTION_DIM}), got shape {arr.shape}"
        raise ReplyError(msg, kind="shape")
    return check_finite(arr[:k], "candidate set")


def fit_horizon(chunk: np.ndarray, horizon: int, fill: str = "repeat") -> np.ndarray:
    """(N,7) -> (H,7): the first H rows, extended by `fill` when N < H."""
    if fill not in SEGMENT_FILLS:
        msg = f"segment fill must be one of {SEGMENT_FILLS}, got {fill!r}"
        raise PolicyConfigError(msg)
    n = chunk.shape[0]
    if n >= horizon:
        return chunk[:horizon].copy()
    pad = np.repeat(chunk[-1:], horizon - n, axis=0)
    if fill == "still":
        pad[:, :6] = 0.0
    return np.concatenate([chunk, pad], axis=0)
