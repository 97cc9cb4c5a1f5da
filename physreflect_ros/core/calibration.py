"""Thresholds of Algorithm 2 from held-out data, and AUROC.

tau_E: the q-quantile (default 0.95) of E_feas over *executed expert segments* of held-out episodes,
so that ~95% of known-good segments pass and anything rarer than that is resampled.
tau_delta: the q-quantile of the post-execution discrepancy ||s_{t+1} - F(s_t, a_t)|| over held-out
successful transitions, both for the whole state (global) and per StateSpec block (so a block with
small units, e.g. a contact flag, is not drowned out by positions). Norms are L2, optionally after
dividing each dimension by a scale (e.g. the state-delta std) to make blocks unit-free.
Quantiles use numpy's default linear interpolation.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import torch

from physreflect_ros.core.errors import ConfigError, ShapeError
from physreflect_ros.core.state_spec import StateSpec


def _quantile_arg(q: float) -> float:
    if not 0.0 < q <= 1.0:
        msg = f"quantile must be in (0, 1], got {q}"
        raise ConfigError(msg)
    return float(q)


def calibrate_tau_e(energies: np.ndarray, quantile: float = 0.95) -> float:
    """tau_E as the given quantile of held-out expert-segment energies."""
    q = _quantile_arg(quantile)
    e = np.asarray(energies, dtype=np.float64).reshape(-1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        msg = "calibrate_tau_e needs at least one finite energy, got none"
        raise ShapeError(msg)
    return float(np.quantile(e, q))


@dataclass
class TauDelta:
    """Discrepancy tolerances: global L2 norm and per named state block."""

    global_: float
    per_block: dict[str, float] = field(default_factory=dict)
    scale: list[float] | None = None  # per-dim divisor applied before the norms (None = raw units)
    quantile: float = 0.95

    def __post_init__(self) -> None:
        vals = [self.global_, *self.per_block.values()]
        if any(not np.isfinite(v) or v < 0 for v in vals):
            msg = f"TauDelta tolerances must be finite and >= 0, got global={self.global_} blocks={self.per_block}"
            raise ConfigError(msg)

    def norms(self, delta: np.ndarray, spec: StateSpec) -> tuple[float, dict[str, float]]:
        """Global and per-block norms of one discrepancy (D,)."""
        d = np.asarray(delta, dtype=np.float64).reshape(-1)
        if d.shape[0] != spec.dim:
            msg = f"discrepancy must have {spec.dim} entries, got {d.shape[0]}"
            raise ShapeError(msg)
        if self.scale is not None:
            d = d / np.asarray(self.scale, dtype=np.float64)
        return float(np.linalg.norm(d)), {k: float(np.linalg.norm(d[spec.block(k)])) for k in spec.blocks}

    def exceeded(self, delta: np.ndarray, spec: StateSpec) -> tuple[bool, list[str]]:
        """Whether a discrepancy exceeds the tolerance, and which parts ('global' or block names) did."""
        g, blocks = self.norms(delta, spec)
        parts = ["global"] if g > self.global_ else []
        parts += [k for k, v in blocks.items() if k in self.per_block and v > self.per_block[k]]
        return bool(parts), parts

    def to_dict(self) -> dict[str, object]:
        """Plain-data form."""
        return {
            "global": self.global_,
            "per_block": dict(self.per_block),
            "scale": self.scale,
            "quantile": self.quantile,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> TauDelta:
        """Inverse of to_dict."""
        scale = data.get("scale")
        return cls(
            float(data["global"]),  # type: ignore[arg-type]
            {str(k): float(v) for k, v in dict(data.get("per_block", {})).items()},  # type: ignore[call-overload]
            None if scale is None else [float(x) for x in scale],  # type: ignore[attr-defined]
            float(data.get("quantile", 0.95)),  # type: ignore[arg-type]
        )


def calibrate_tau_delta(
    discrepancies: np.ndarray,
    spec: StateSpec,
    quantile: float = 0.95,
    scale: np.ndarray | None = None,
) -> TauDelta:
    """tau_delta from held-out discrepancies (N,D): quantiles of the global and per-block L2 norms.

    A step is flagged when the global norm OR any block exceeds its tolerance, so each of the
    1 + n_blocks tolerances is set at the Bonferroni-corrected quantile 1 - (1 - quantile) / (1 +
    n_blocks): then at most a (1 - quantile) fraction of held-out successful steps is flagged. With
    plain per-test quantiles, 11 blocks at 95% each flagged about 40% of in-distribution steps.
    """
    q_nominal = _quantile_arg(quantile)
    q = 1.0 - (1.0 - q_nominal) / (1 + len(spec.blocks))
    d = np.asarray(discrepancies, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != spec.dim or d.shape[0] == 0:
        msg = f"discrepancies must be (N>=1, {spec.dim}), got {d.shape}"
        raise ShapeError(msg)
    sc = None
    if scale is not None:
        sc = np.asarray(scale, dtype=np.float64).reshape(-1)
        if sc.shape[0] != spec.dim or np.any(sc <= 0):
            msg = f"scale must be {spec.dim} positive values, got shape {sc.shape}"
            raise ShapeError(msg)
        d = d / sc
    g = float(np.quantile(np.linalg.norm(d, axis=1), q))
    blocks = {k: float(np.quantile(np.linalg.norm(d[:, spec.block(k)], axis=1), q)) for k in spec.blocks}
    return TauDelta(g, blocks, None if sc is None else sc.tolist(), q_nominal)


def one_step_discrepancies(
    forward_model: torch.nn.Module, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray
) -> np.ndarray:
    """delta_t = s_{t+1} - F(s_t, a_t) for arrays of transitions (N,D)."""
    with torch.inference_mode():
        pred = forward_model(
            torch.as_tensor(states, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)
        )
    return np.asarray(next_states, dtype=np.float32) - pred.numpy()


def average_ranks(values: np.ndarray) -> np.ndarray:
    """1-based ranks of a 1-D array, ties sharing their average rank."""
    _, inv, counts = np.unique(np.asarray(values), return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return (ends - counts + (counts + 1) / 2.0)[inv]


def auroc(positive_scores: np.ndarray, negative_scores: np.ndarray) -> float:
    """P(score_pos > score_neg) + 0.5 P(tie): the Mann-Whitney AUROC (higher score = positive)."""
    pos = np.asarray(positive_scores, dtype=np.float64).reshape(-1)
    neg = np.asarray(negative_scores, dtype=np.float64).reshape(-1)
    if pos.size == 0 or neg.size == 0:
        msg = f"auroc needs both classes, got {pos.size} positive and {neg.size} negative scores"
        raise ShapeError(msg)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(neg))):
        msg = "auroc scores must be finite, got NaN/inf"
        raise ShapeError(msg)
    # average 1-based ranks, so tied scores count one half each
    ranks = average_ranks(np.concatenate((pos, neg)))
    r_pos = ranks[: pos.size].sum()
    return float((r_pos - pos.size * (pos.size + 1) / 2.0) / (pos.size * neg.size))


def recalibrate_tau_delta(
    previous: TauDelta, spec: StateSpec, discrepancies: np.ndarray, quantile: float | None = None
) -> TauDelta:
    """tau_delta again, from discrepancies (N,D) of successful transitions recorded under the
    deployment's own conditions (one_step_discrepancies of the checkpoint's F on them).

    Training calibrates on noise-free simulated steps; a deployment with sensor noise and actuator
    jitter then flags nearly every step. Recorded successful steps of that deployment (teleop or
    expert runs on the robot, or simulated runs with its noise model) give the tolerance it needs.
    The per-dim scale of the previous calibration is kept, so norms stay comparable.
    """
    d = np.asarray(discrepancies, dtype=np.float64)
    if not np.all(np.isfinite(d)):  # shapes are checked by calibrate_tau_delta
        msg = "recalibration data gives non-finite discrepancies (NaN or inf in the recorded states)"
        raise ConfigError(msg)
    scale = None if previous.scale is None else np.asarray(previous.scale, dtype=np.float64)
    return calibrate_tau_delta(d, spec, previous.quantile if quantile is None else quantile, scale)


def flagged_fraction(tau: TauDelta, spec: StateSpec, discrepancies: np.ndarray) -> float:
    """Fraction of discrepancy rows (N,D) that tau flags (global norm or any calibrated block)."""
    d = np.asarray(discrepancies, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != spec.dim:
        msg = f"discrepancies must be (N, {spec.dim}), got {d.shape}"
        raise ShapeError(msg)
    if len(d) == 0:
        return float("nan")
    return float(flagged(tau, spec, d).mean())


def flagged(tau: TauDelta, spec: StateSpec, discrepancies: np.ndarray) -> np.ndarray:
    """(N,) bool: which discrepancy rows (N,D) tau flags (global norm or any calibrated block)."""
    d = np.asarray(discrepancies, dtype=np.float64)
    if tau.scale is not None:
        d = d / np.asarray(tau.scale, dtype=np.float64)
    hit = np.linalg.norm(d, axis=1) > tau.global_
    for k, v in tau.per_block.items():
        hit |= np.linalg.norm(d[:, spec.block(k)], axis=1) > v
    return hit
