"""The policy-backend contract: anything that proposes K candidate action segments of shape (H, 7).

Stochastic backends (the built-in mixture policy, a VLA sampled at temperature > 0) satisfy
PolicyBackend directly. A deterministic backend (one action chunk per query, e.g. a VLA decoded
greedily) satisfies DeterministicPolicy and becomes a PolicyBackend through
physreflect_ros.policies.perturbed.PerturbedPolicy, which draws K candidates by Gaussian
perturbation of the nominal chunk and majority-votes the gripper (RoboMonkey-style).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import numpy as np

from physreflect_ros.policies.errors import PolicyInputError

ACTION_DIM = 7  # [dx, dy, dz, droll, dpitch, dyaw, gripper in [0,1]]


@runtime_checkable
class PolicyBackend(Protocol):
    """Samples K candidate segments (K,H,action_dim) float32 for a state and an instruction."""

    @property
    def action_dim(self) -> int: ...

    @property
    def default_k(self) -> int: ...

    @property
    def default_horizon(self) -> int: ...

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
    ) -> np.ndarray: ...

    def reset(self) -> None: ...


@runtime_checkable
class DeterministicPolicy(Protocol):
    """Returns one nominal action segment (H,action_dim) per query."""

    @property
    def action_dim(self) -> int: ...

    @property
    def default_horizon(self) -> int: ...

    def act(
        self,
        state: np.ndarray,
        instruction: str,
        *,
        horizon: int,
        images: Mapping[str, np.ndarray] | None = None,
    ) -> np.ndarray: ...

    def reset(self) -> None: ...


def check_sample_args(k: int, horizon: int, temperature: float) -> None:
    """Raise PolicyInputError for a non-positive k/horizon or a negative/non-finite temperature."""
    if int(k) != k or k < 1:
        msg = f"k (number of candidates) must be an integer >= 1, got {k!r}"
        raise PolicyInputError(msg)
    if int(horizon) != horizon or horizon < 1:
        msg = f"horizon must be an integer >= 1, got {horizon!r}"
        raise PolicyInputError(msg)
    if not np.isfinite(temperature) or temperature < 0:
        msg = f"temperature must be finite and >= 0, got {temperature!r}"
        raise PolicyInputError(msg)


def check_state(state: np.ndarray, state_dim: int | None = None) -> np.ndarray:
    """Validated float32 copy of a (D,) state."""
    s = np.asarray(state, dtype=np.float32)
    if s.ndim != 1 or (state_dim is not None and s.shape[0] != state_dim):
        want = f"({state_dim},)" if state_dim is not None else "(D,)"
        msg = f"state must have shape {want}, got {s.shape}"
        raise PolicyInputError(msg)
    if not np.all(np.isfinite(s)):
        msg = "state must be finite, got NaN/inf entries"
        raise PolicyInputError(msg)
    return s
