"""Discrepancy detection and the Reflector R: (s_t, a_best, delta_t, l) -> g (paper Sec. III-B).

`discrepancy` is Algorithm 2 lines 12-14: delta_t = s_{t+1} - s_hat_{t+1} and whether it exceeds
tau_delta (global norm or any calibrated block). `RuleReflector` is the first, transparent
reflector: it names the state block whose discrepancy most exceeds its tolerance and maps it to a
guidance token (table below). The learned reflector of Phase II implements the same protocol.

  block exceeding most   token              why
  wrench                 reduce_force       contact force differs from what F expected
  obj0 / gripper / grasp regrasp            the held object moved relative to the hand (slip)
                         (modify_approach   when nothing was held: the approach pushed the object)
  obj1 / articulation    realign            the handle / lid / socket did not move as predicted
  ee_pos (z dominant)    adjust_height      the hand ended higher/lower than predicted (contact)
  ee_pos / ee_rot6       adjust_magnitude   the hand moved less/more than commanded
  ee_vel                 slow_down          unexpected speed
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.errors import ShapeError
from physreflect_ros.core.guidance import lookup
from physreflect_ros.core.state_spec import StateSpec


@dataclass(frozen=True)
class Discrepancy:
    """delta_t and how it compares with tau_delta."""

    delta: np.ndarray  # (D,) s_{t+1} - s_hat_{t+1}, raw state units
    norm: float  # global norm (scaled units when tau_delta has a scale)
    block_norms: dict[str, float]
    exceeded: bool
    parts: tuple[str, ...]  # 'global' and/or block names that exceeded


def discrepancy(s_next: np.ndarray, s_hat_next: np.ndarray, tau: TauDelta, spec: StateSpec) -> Discrepancy:
    """Compare the observed next state with F's prediction."""
    a = np.asarray(s_next, dtype=np.float32).reshape(-1)
    b = np.asarray(s_hat_next, dtype=np.float32).reshape(-1)
    if a.shape != b.shape or a.shape[0] != spec.dim:
        msg = f"discrepancy needs two states of {spec.dim} entries, got {a.shape} and {b.shape}"
        raise ShapeError(msg)
    delta = a - b
    norm, blocks = tau.norms(delta, spec)
    exceeded, parts = tau.exceeded(delta, spec)
    return Discrepancy(delta, norm, blocks, exceeded, tuple(parts))


@dataclass(frozen=True)
class Reflection:
    """A guidance decision."""

    token: str
    confidence: float  # in [0, 1]
    source: str  # "rule", "reflector", "physics_teacher", "llm_teacher"


class Reflector(Protocol):
    """Maps a failure context to a vocabulary token."""

    def reflect(self, s_t: np.ndarray, a_best: np.ndarray, d: Discrepancy, instruction: str) -> Reflection: ...


class RuleReflector:
    """Names the most-exceeded state block and maps it to a token (module docstring)."""

    def __init__(self, spec: StateSpec, tau: TauDelta) -> None:
        self.spec = spec
        self.tau = tau

    def _held(self, s_t: np.ndarray) -> bool:
        if "grasp" in self.spec.blocks:
            return bool(s_t[self.spec.block("grasp")][0] > 0.5)
        return False

    def reflect(self, s_t: np.ndarray, a_best: np.ndarray, d: Discrepancy, instruction: str) -> Reflection:
        """Guidance for one failure context."""
        ratios = {
            name: d.block_norms[name] / max(self.tau.per_block.get(name, 0.0), 1e-6)
            for name in d.block_norms
            if name in self.tau.per_block
        }
        if not ratios:
            return Reflection("adjust_magnitude", 0.5, "rule")
        block = max(ratios, key=lambda k: ratios[k])
        ratio = ratios[block]
        if block == "wrench":
            token = "reduce_force"
        elif block in ("obj0", "gripper", "grasp"):
            token = "regrasp" if self._held(s_t) else "modify_approach"
        elif block in ("obj1", "articulation"):
            token = "realign"
        elif block == "ee_pos":
            sl = self.spec.block("ee_pos")
            dz = abs(float(d.delta[sl][2])) if sl.stop - sl.start >= 3 else 0.0
            token = "adjust_height" if dz >= 0.7 * float(np.linalg.norm(d.delta[sl])) else "adjust_magnitude"
        elif block == "ee_vel":
            token = "slow_down"
        else:
            token = "adjust_magnitude"
        lookup(token)
        # confidence grows with how clearly one block dominates the excess
        confidence = float(np.clip(1.0 - 1.0 / max(ratio, 1.0), 0.05, 0.99))
        return Reflection(token, confidence, "rule")
