"""PerturbedPolicy: K diverse candidates from a deterministic policy (RoboMonkey-style).

Candidate 0 is the nominal chunk itself (so K=1 or temperature=0 reproduces the wrapped policy);
candidates 1..K-1 add zero-mean Gaussian noise with per-dimension std sigma * temperature to the
continuous dims. The gripper is binary in intent, so instead of jittering it independently per
candidate (which would make candidates disagree on grasp timing for no physical reason) each
candidate's noisy gripper is thresholded at 0.5 and the majority vote over the K candidates at each
step is written into every candidate.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from physreflect_ros.policies.base import DeterministicPolicy, check_sample_args
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError


@dataclass
class PerturbationConfig:
    """Noise scale per action dim (action units) and bounds for clipping."""

    sigma: Sequence[float] = (0.01, 0.01, 0.01, 0.05, 0.05, 0.05, 0.2)
    low: Sequence[float] = (-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0)
    high: Sequence[float] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    gripper_index: int | None = 6
    default_k: int = 16

    def __post_init__(self) -> None:
        self.sigma = tuple(float(x) for x in self.sigma)
        self.low = tuple(float(x) for x in self.low)
        self.high = tuple(float(x) for x in self.high)
        n = len(self.sigma)
        if len(self.low) != n or len(self.high) != n:
            msg = f"sigma/low/high must have equal lengths, got {n}, {len(self.low)}, {len(self.high)}"
            raise PolicyConfigError(msg)
        if any(s < 0 or not np.isfinite(s) for s in self.sigma):
            msg = f"sigma must be finite and >= 0, got {self.sigma}"
            raise PolicyConfigError(msg)
        if any(lo > hi for lo, hi in zip(self.low, self.high, strict=True)):
            msg = f"low must be <= high per dim, got low={self.low} high={self.high}"
            raise PolicyConfigError(msg)
        if self.gripper_index is not None and not 0 <= self.gripper_index < n:
            msg = f"gripper_index must be in [0,{n}) or None, got {self.gripper_index}"
            raise PolicyConfigError(msg)
        if self.default_k < 1:
            msg = f"default_k must be >= 1, got {self.default_k}"
            raise PolicyConfigError(msg)


class PerturbedPolicy:
    """PolicyBackend wrapping a DeterministicPolicy by Gaussian perturbation + gripper majority vote."""

    def __init__(self, inner: DeterministicPolicy, config: PerturbationConfig | None = None) -> None:
        self.inner = inner
        self.config = config or PerturbationConfig()
        if len(self.config.sigma) != inner.action_dim:
            msg = f"PerturbationConfig has {len(self.config.sigma)} dims, wrapped policy has {inner.action_dim}"
            raise PolicyConfigError(msg)
        self._sigma = np.asarray(self.config.sigma, dtype=np.float32)
        self._low = np.asarray(self.config.low, dtype=np.float32)
        self._high = np.asarray(self.config.high, dtype=np.float32)

    @property
    def action_dim(self) -> int:
        """Action dimension of the wrapped policy."""
        return int(self.inner.action_dim)

    @property
    def default_k(self) -> int:
        """Default number of candidates."""
        return self.config.default_k

    @property
    def default_horizon(self) -> int:
        """Horizon of the wrapped policy."""
        return int(self.inner.default_horizon)

    def reset(self) -> None:
        """Reset the wrapped policy's episode state."""
        self.inner.reset()

    def sample(
        self,
        state: np.ndarray,
        instruction: str,
        *,
        k: int,
        horizon: int,
        temperature: float = 1.0,
        images: Mapping[str, np.ndarray] | None = None,
        rng: np.random.Generator | None = None,
    ) -> np.ndarray:
        """K candidates (K,H,A): nominal first, then perturbed copies, gripper majority-voted."""
        check_sample_args(k, horizon, temperature)
        nominal = np.asarray(self.inner.act(state, instruction, horizon=horizon, images=images), dtype=np.float32)
        if nominal.shape != (horizon, self.action_dim):
            msg = f"wrapped policy returned shape {nominal.shape}, expected ({horizon}, {self.action_dim})"
            raise PolicyInputError(msg)
        gen = rng if rng is not None else np.random.default_rng()
        noise = gen.standard_normal((k, horizon, self.action_dim)).astype(np.float32)
        noise *= self._sigma * np.float32(temperature)
        noise[0] = 0.0
        cand = nominal[None] + noise
        gi = self.config.gripper_index
        if gi is not None:
            votes = (cand[:, :, gi] >= 0.5).mean(axis=0)  # (H,) fraction voting "closed"
            # ties go to the nominal command so an even split never flips the wrapped policy's intent
            closed = np.where(votes == 0.5, nominal[:, gi] >= 0.5, votes > 0.5)
            cand[:, :, gi] = np.where(closed, self._high[gi], self._low[gi])[None]
        return np.clip(cand, self._low, self._high).astype(np.float32)
