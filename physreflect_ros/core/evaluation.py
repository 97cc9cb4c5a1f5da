"""Evaluation helpers: forward/inverse/cycle errors (normalized units) and E_feas AUROC."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from physreflect_ros.core.calibration import auroc
from physreflect_ros.core.errors import ShapeError
from physreflect_ros.core.training import TransitionDataset, feasibility_losses


def evaluate_backbone(
    forward_model: Any, inverse_model: Any, data: TransitionDataset, chunk: int = 8192
) -> dict[str, float]:
    """forward_mse, inverse_mse and cycle_error (normalized units, means over transitions and dims)."""
    sums = np.zeros(3)
    n = len(data)
    if n == 0:
        msg = "evaluate_backbone needs at least one transition, got an empty dataset"
        raise ShapeError(msg)
    with torch.inference_mode():
        for i in range(0, n, chunk):
            s = torch.from_numpy(data.states[i : i + chunk])
            a = torch.from_numpy(data.actions[i : i + chunk])
            sn = torch.from_numpy(data.next_states[i : i + chunk])
            terms = feasibility_losses(forward_model, inverse_model, s, a, sn)
            sums += np.array([float(t) for t in terms]) * s.shape[0]
    f, g, c = sums / n
    return {"forward_mse": float(f), "inverse_mse": float(g), "cycle_error": float(c)}


def forward_mse(forward_model: Any, data: TransitionDataset) -> float:
    """Mean squared error of F's normalized residual prediction."""
    return evaluate_backbone(forward_model, _NullInverse.like(forward_model), data)["forward_mse"]


def inverse_mse(forward_model: Any, inverse_model: Any, data: TransitionDataset) -> float:
    """Mean squared error of G's normalized action reconstruction from true transitions."""
    return evaluate_backbone(forward_model, inverse_model, data)["inverse_mse"]


def cycle_error(forward_model: Any, inverse_model: Any, data: TransitionDataset) -> float:
    """Mean squared ||a - G(s, F(s,a))|| in normalized action units."""
    return evaluate_backbone(forward_model, inverse_model, data)["cycle_error"]


class _NullInverse(torch.nn.Module):
    """Stand-in G for forward-only evaluation (its terms are ignored)."""

    def __init__(self, a_mean: torch.Tensor, a_std: torch.Tensor) -> None:
        super().__init__()
        self.a_mean, self.a_std = a_mean, a_std

    @classmethod
    def like(cls, forward_model: Any) -> _NullInverse:
        return cls(forward_model.a_mean, forward_model.a_std)

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.a_mean) / self.a_std

    def normalized_action(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        return torch.zeros(*s.shape[:-1], self.a_mean.shape[0])


def segment_energies(scorer: Any, states: np.ndarray, segments: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """E_feas (N,) of N (start state (D,), segment (H,A)) pairs."""
    s = np.asarray(states, dtype=np.float32)
    g = np.asarray(segments, dtype=np.float32)
    if s.ndim != 2 or g.ndim != 3 or s.shape[0] != g.shape[0]:
        msg = f"segment_energies expects states (N,D) and segments (N,H,A), got {s.shape} and {g.shape}"
        raise ShapeError(msg)
    parts = [scorer.score(s[i : i + chunk], g[i : i + chunk]).energies for i in range(0, len(s), chunk)]
    return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)


def energy_auroc(
    scorer: Any, feasible: tuple[np.ndarray, np.ndarray], infeasible: tuple[np.ndarray, np.ndarray]
) -> float:
    """AUROC of E_feas for flagging infeasible segments ((states, segments) of each class)."""
    e_ok = segment_energies(scorer, *feasible)
    e_bad = segment_energies(scorer, *infeasible)
    return auroc(e_bad, e_ok)


def energy_auroc_dataset(scorer: Any, data: TransitionDataset, horizon: int) -> float:
    """AUROC of E_feas over a dataset's segments labeled by data.feasible (at the segment start)."""
    if data.feasible is None:
        msg = "energy_auroc_dataset needs a dataset with feasible labels, got feasible=None"
        raise ShapeError(msg)
    starts = data.segment_starts(horizon)
    s0, segs, _ = data.segments(horizon, starts)
    lab = data.feasible[starts]
    return energy_auroc(scorer, (s0[lab], segs[lab]), (s0[~lab], segs[~lab]))
