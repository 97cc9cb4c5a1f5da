"""Per-dimension affine normalization of states, actions and state deltas (stored with models)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from physreflect_ros.core.errors import ConfigError, ShapeError

# the gripper command lives in [0, 1]; a fixed (0.5, 0.5) map sends it to [-1, 1] whatever the data,
# so a dataset where the gripper never moves does not blow its normalized value up to +-1e3
GRIPPER_MEAN = 0.5
GRIPPER_STD = 0.5


def _f32(x: object, name: str, dim: int | None = None) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float32).reshape(-1)
    if dim is not None and arr.shape[0] != dim:
        msg = f"{name}: expected {dim} values, got {arr.shape[0]}"
        raise ShapeError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f"{name}: expected finite values, got {arr.tolist()}"
        raise ShapeError(msg)
    return arr


@dataclass
class NormStats:
    """Means and stds of states, actions and one-step state deltas (s_{t+1} - s_t)."""

    state_mean: np.ndarray
    state_std: np.ndarray
    action_mean: np.ndarray
    action_std: np.ndarray
    delta_mean: np.ndarray
    delta_std: np.ndarray

    def __post_init__(self) -> None:
        self.state_mean = _f32(self.state_mean, "state_mean")
        d = self.state_mean.shape[0]
        self.state_std = _f32(self.state_std, "state_std", d)
        self.action_mean = _f32(self.action_mean, "action_mean")
        a = self.action_mean.shape[0]
        self.action_std = _f32(self.action_std, "action_std", a)
        self.delta_mean = _f32(self.delta_mean, "delta_mean", d)
        self.delta_std = _f32(self.delta_std, "delta_std", d)
        for name in ("state_std", "action_std", "delta_std"):
            v = getattr(self, name)
            if np.any(v <= 0):
                msg = f"{name}: expected strictly positive stds, got min {float(v.min())}"
                raise ConfigError(msg)

    @property
    def state_dim(self) -> int:
        """Length of the state vector."""
        return int(self.state_mean.shape[0])

    @property
    def action_dim(self) -> int:
        """Length of one action."""
        return int(self.action_mean.shape[0])

    @classmethod
    def identity(cls, state_dim: int, action_dim: int = 7) -> NormStats:
        """Zero means and unit stds (useful for hand-built models in tests)."""
        zs, za = np.zeros(state_dim), np.zeros(action_dim)
        return cls(zs, np.ones(state_dim), za, np.ones(action_dim), zs, np.ones(state_dim))

    @classmethod
    def fit(
        cls,
        states: np.ndarray,
        actions: np.ndarray,
        next_states: np.ndarray,
        *,
        gripper_index: int | None = 6,
        min_std: float = 1e-3,
    ) -> NormStats:
        """Fit statistics to transitions; stds are floored at min_std, the gripper uses the fixed [0,1] map."""
        if min_std <= 0:
            msg = f"min_std must be > 0, got {min_std}"
            raise ConfigError(msg)
        s = np.asarray(states, dtype=np.float64)
        a = np.asarray(actions, dtype=np.float64)
        sn = np.asarray(next_states, dtype=np.float64)
        if s.ndim != 2 or a.ndim != 2 or sn.shape != s.shape or a.shape[0] != s.shape[0]:
            msg = (
                f"NormStats.fit expects states (N,D), actions (N,A), next_states (N,D); "
                f"got {s.shape}, {a.shape}, {sn.shape}"
            )
            raise ShapeError(msg)
        if s.shape[0] < 2:
            msg = f"NormStats.fit needs at least 2 transitions, got {s.shape[0]}"
            raise ShapeError(msg)
        d = sn - s
        a_mean, a_std = a.mean(0), np.maximum(a.std(0), min_std)
        if gripper_index is not None:
            if not -a.shape[1] <= gripper_index < a.shape[1]:
                msg = f"gripper_index {gripper_index} outside action dim {a.shape[1]}"
                raise ConfigError(msg)
            a_mean[gripper_index], a_std[gripper_index] = GRIPPER_MEAN, GRIPPER_STD
        return cls(s.mean(0), np.maximum(s.std(0), min_std), a_mean, a_std, d.mean(0), np.maximum(d.std(0), min_std))

    def to_dict(self) -> dict[str, list[float]]:
        """Plain-data form (lists of floats) for checkpoints and JSON."""
        return {k: getattr(self, k).astype(float).tolist() for k in _FIELDS}

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> NormStats:
        """Inverse of to_dict."""
        missing = [k for k in _FIELDS if k not in data]
        if missing:
            msg = f"NormStats.from_dict: missing keys {missing}, got {sorted(data)}"
            raise ConfigError(msg)
        return cls(**{k: np.asarray(data[k], dtype=np.float32) for k in _FIELDS})


_FIELDS = ("state_mean", "state_std", "action_mean", "action_std", "delta_mean", "delta_std")
