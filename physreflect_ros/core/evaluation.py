"""Evaluation helpers: forward/inverse/cycle errors (normalized units) and E_feas AUROC."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from physreflect_ros.core.calibration import auroc
from physreflect_ros.core.dataset import TransitionDataset
from physreflect_ros.core.errors import ShapeError
from physreflect_ros.core.models import feasibility_losses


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


def threshold_report(
    scorer: Any,
    tau_e: float,
    feasible: tuple[np.ndarray, np.ndarray],
    infeasible: tuple[np.ndarray, np.ndarray],
) -> dict[str, float]:
    """AUROC and what tau_E does on labelled segments (positives: feasible, negatives: infeasible).

    false_accept_rate: infeasible segments with E <= tau_E (they would be executed);
    false_reject_rate: feasible segments with E > tau_E (they would trigger a resample);
    precision_at_tau_e: of the accepted segments, the feasible fraction (classes weighted equally,
    so it does not depend on how many negatives were generated); balanced_accuracy_at_tau_e.
    """
    e_ok = segment_energies(scorer, *feasible)
    e_bad = segment_energies(scorer, *infeasible)
    far = float(np.mean(e_bad <= tau_e))
    frr = float(np.mean(e_ok > tau_e))
    tar = 1.0 - frr
    prec = tar / (tar + far) if tar + far > 0 else float("nan")
    return {
        "auroc": auroc(e_bad, e_ok),
        "false_accept_rate": far,
        "false_reject_rate": frr,
        "precision_at_tau_e": float(prec),
        "balanced_accuracy_at_tau_e": float(0.5 * (tar + 1.0 - far)),
        "energy_median_feasible": float(np.median(e_ok)),
        "energy_median_infeasible": float(np.median(e_bad)),
    }


# ------------------------------------------------------------------------------ held-out eval set


@dataclass
class EvalSet:
    """Held-out D_hq transitions plus labelled segments for the E_feas AUROC (one .npz).

    pos_*: executed expert segments (H,A) of the held-out episodes with their start states;
    neg_*: perturbed segments the simulator labelled infeasible (kind / reason / task per row);
    pf_*:  perturbed segments whose outcome tripped no threshold (reported, not used as negatives).
    """

    heldout: TransitionDataset
    horizon: int
    pos_states: np.ndarray
    pos_segments: np.ndarray
    neg_states: np.ndarray
    neg_segments: np.ndarray
    neg_kinds: np.ndarray
    neg_reasons: np.ndarray
    neg_tasks: np.ndarray
    pf_states: np.ndarray
    pf_segments: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> str:
        """One line: sizes."""
        return (
            f"{len(self.heldout)} held-out transitions, {len(self.pos_states)} expert segments, "
            f"{len(self.neg_states)} infeasible and {len(self.pf_states)} perturbed-feasible segments "
            f"(H={self.horizon})"
        )

    def save(self, path: str | Path) -> None:
        """Write as a compressed .npz (no pickles)."""
        h = self.heldout
        np.savez_compressed(
            path,
            states=h.states, actions=h.actions, next_states=h.next_states, episode_ids=h.episode_ids,
            step_ids=h.step_ids, instruction_ids=np.asarray(h.instruction_ids),
            instructions=np.asarray(h.instructions, dtype=np.str_), horizon=np.asarray(self.horizon),
            pos_states=self.pos_states, pos_segments=self.pos_segments, neg_states=self.neg_states,
            neg_segments=self.neg_segments, neg_kinds=self.neg_kinds.astype(np.str_),
            neg_reasons=self.neg_reasons.astype(np.str_), neg_tasks=self.neg_tasks.astype(np.str_),
            pf_states=self.pf_states, pf_segments=self.pf_segments, meta_json=np.asarray(json.dumps(self.meta)),
        )

    @classmethod
    def load(cls, path: str | Path) -> EvalSet:
        """Read a file written by save."""
        with np.load(path, allow_pickle=False) as z:
            held = TransitionDataset(
                z["states"], z["actions"], z["next_states"], z["episode_ids"], z["step_ids"], z["instruction_ids"],
                tuple(z["instructions"].tolist()),
            )
            return cls(
                held, int(z["horizon"]), z["pos_states"], z["pos_segments"], z["neg_states"], z["neg_segments"],
                z["neg_kinds"], z["neg_reasons"], z["neg_tasks"], z["pf_states"], z["pf_segments"],
                json.loads(str(z["meta_json"])),
            )


def evaluate_checkpoint(checkpoint: str | Path, es: EvalSet) -> dict[str, Any]:
    """Flat metrics of a checkpoint on an eval set (forward_mse, inverse_mse, cycle_error, auroc, ...)."""
    from physreflect_ros.core.checkpoint import load_checkpoint

    b = load_checkpoint(checkpoint)
    fwd, inv = b.build_forward(), b.build_inverse()
    scorer = b.build_scorer()
    out: dict[str, Any] = {"variant": b.variant, "tau_e": float(b.tau_e)}
    out.update(evaluate_backbone(fwd, inv, es.heldout))
    pos, neg = (es.pos_states, es.pos_segments), (es.neg_states, es.neg_segments)
    out.update(threshold_report(scorer, b.tau_e, pos, neg))
    e_ok = segment_energies(scorer, *pos)
    e_bad = segment_energies(scorer, *neg)
    for r in sorted({p for s in es.neg_reasons for p in str(s).split("+") if p}):
        m = np.asarray([r in str(s).split("+") for s in es.neg_reasons])
        out[f"auroc_reason_{r}"] = auroc(e_bad[m], e_ok)
    for k in sorted({str(k) for k in es.neg_kinds}):
        m = es.neg_kinds == k
        out[f"auroc_kind_{k}"] = auroc(e_bad[m], e_ok)
    if len(es.pf_states):
        e_pf = segment_energies(scorer, es.pf_states, es.pf_segments)
        out["auroc_vs_perturbed_feasible"] = auroc(e_bad, e_pf)
        out["accept_rate_perturbed_feasible"] = float(np.mean(e_pf <= b.tau_e))
    out.update(
        {"n_transitions": len(es.heldout), "n_feasible": len(e_ok), "n_infeasible": len(e_bad),
         "n_perturbed_feasible": len(es.pf_states), "horizon": es.horizon}
    )
    return out


def add_to_metrics(path: str | Path, ev: dict[str, Any], train_wall_s: float, total_wall_s: float) -> None:
    """Put the eval results and wall times into a metrics.json written by train_phase1."""
    p = Path(path)
    data = json.loads(p.read_text()) if p.is_file() else {}
    data["eval"] = ev
    data["wall_s"] = {"train": round(train_wall_s, 1), "total_with_eval_set": round(total_wall_s, 1)}
    p.write_text(json.dumps(data, indent=2, default=float))


def _calibration_stats(e_ok: np.ndarray, e_bad: np.ndarray, tau_e: float) -> tuple[float, float, float]:
    return auroc(e_bad, e_ok), float(np.mean(e_bad <= tau_e)), float(np.mean(e_ok <= tau_e))


def compare_calibration(
    a: Any,
    b: Any,
    feasible: tuple[np.ndarray, np.ndarray],
    infeasible: tuple[np.ndarray, np.ndarray],
    *,
    n_boot: int = 2000,
    seed: int = 0,
) -> dict[str, float]:
    """Checkpoint a vs b on the same labelled segments, with paired stratified-bootstrap 95% CIs.

    a, b: CheckpointBundles. For each: AUROC, false-accept rate (infeasible with E <= its own tau_E)
    and feasible-accept rate. Every resample draws feasible and infeasible rows with replacement
    (each class separately) and scores both checkpoints on the same rows.
    """
    if n_boot < 1:
        msg = f"compare_calibration needs n_boot >= 1, got {n_boot}"
        raise ShapeError(msg)
    e = {}
    for tag, bundle in (("a", a), ("b", b)):
        scorer = bundle.build_scorer()
        e[tag] = (segment_energies(scorer, *feasible), segment_energies(scorer, *infeasible), float(bundle.tau_e))
    names = ("auroc", "false_accept", "feasible_accept")
    point = {tag: _calibration_stats(*e[tag]) for tag in ("a", "b")}
    rng = np.random.default_rng(seed)
    n_ok, n_bad = len(e["a"][0]), len(e["a"][1])
    diffs = np.empty((n_boot, 3))
    for i in range(n_boot):
        io, ib = rng.integers(0, n_ok, n_ok), rng.integers(0, n_bad, n_bad)
        sa = _calibration_stats(e["a"][0][io], e["a"][1][ib], e["a"][2])
        sb = _calibration_stats(e["b"][0][io], e["b"][1][ib], e["b"][2])
        diffs[i] = np.subtract(sa, sb)
    out: dict[str, float] = {"n_feasible": float(n_ok), "n_infeasible": float(n_bad)}
    for j, name in enumerate(names):
        lo, hi = np.percentile(diffs[:, j], [2.5, 97.5])
        out[f"{name}_a"], out[f"{name}_b"] = point["a"][j], point["b"][j]
        out[f"{name}_diff"] = point["a"][j] - point["b"][j]
        out[f"{name}_diff_lo"], out[f"{name}_diff_hi"] = float(lo), float(hi)
    return out
