"""Candidate selection of Algorithm 2 (lines 3-7) and the ablation variants.

full procedure: score the K candidates, take i* = argmin E; if E[i*] > tau_E draw a fresh set
(bounded by max_resamples extra attempts). If no attempt produced a feasible candidate the fallback
decides:
  relax - execute the lowest-energy candidate seen over *all* attempts, flagged infeasible
          (the paper's "or relax tau_E": the threshold is relaxed to the best achievable energy);
  hold  - execute a hold segment (zero motion, gripper command supplied by the caller), flagged.
Without feasibility selection (variants base / no_feasibility) the first candidate of the first
draw is executed; it is still scored when a scorer is given, so its predicted next state is
available to the discrepancy check.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from physreflect_ros.core.energy import EnergyResult
from physreflect_ros.core.errors import ConfigError, SelectionError

# attempt index (0 = first draw) -> candidates (K,H,A)
Sampler = Callable[[int], np.ndarray]


class CandidateScorer(Protocol):
    """Anything with FeasibilityScorer.score's signature."""

    def score(self, state: np.ndarray, candidates: np.ndarray) -> EnergyResult: ...


class Fallback(enum.StrEnum):
    """What to execute when every attempt stayed above tau_E."""

    RELAX = "relax"
    HOLD = "hold"


@dataclass
class SelectionConfig:
    """tau_E, the resampling bound and the fallback policy."""

    tau_e: float = math.inf
    max_resamples: int = 2
    fallback: Fallback = Fallback.RELAX
    feasibility: bool = True  # False: execute the first candidate (base / no_feasibility variants)

    def __post_init__(self) -> None:
        self.fallback = Fallback(self.fallback)
        if math.isnan(self.tau_e) or self.tau_e < 0:
            msg = f"SelectionConfig.tau_e must be >= 0 (inf disables the threshold), got {self.tau_e}"
            raise ConfigError(msg)
        if int(self.max_resamples) != self.max_resamples or self.max_resamples < 0:
            msg = f"SelectionConfig.max_resamples must be an integer >= 0, got {self.max_resamples!r}"
            raise ConfigError(msg)


@dataclass
class SelectionResult:
    """What was chosen, and why."""

    segment: np.ndarray  # (H,A) the segment to execute
    index: int  # candidate index within the chosen attempt; -1 for the hold segment
    attempt: int  # attempt the segment came from; -1 for the hold segment
    attempts: int  # number of candidate sets drawn
    energies: list[np.ndarray] = field(default_factory=list)  # energies (K,) of every attempt
    energy: float = math.nan  # energy of the executed segment (nan if unscored)
    feasible: bool = True  # energy <= tau_E (True when feasibility is off and nothing was checked)
    fallback: Fallback | None = None
    predicted_states: np.ndarray | None = None  # (H,D) s_hat_{t+1..t+H} of the executed segment

    @property
    def predicted_next_state(self) -> np.ndarray | None:
        """s_hat_{t+1} of the executed segment, for the discrepancy check of Algorithm 2."""
        return None if self.predicted_states is None else self.predicted_states[0]


def _checked(cands: np.ndarray, attempt: int) -> np.ndarray:
    arr = np.asarray(cands, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[0] < 1:
        msg = f"sampler attempt {attempt}: expected candidates (K,H,A) with K >= 1, got shape {arr.shape}"
        raise SelectionError(msg)
    return arr


def hold_segment(horizon: int, action_dim: int = 7, gripper: float | None = None, gripper_index: int = 6) -> np.ndarray:
    """Zero-motion segment (H,A); the gripper entry keeps the given command (0 if None)."""
    seg = np.zeros((horizon, action_dim), dtype=np.float32)
    if gripper is not None:
        seg[:, gripper_index] = gripper
    return seg


def select_candidate(
    state: np.ndarray,
    sampler: Sampler,
    scorer: CandidateScorer | None,
    config: SelectionConfig,
    *,
    hold: np.ndarray | None = None,
) -> SelectionResult:
    """Run Algorithm 2's sample-score-resample loop and return the executed segment."""
    first = _checked(sampler(0), 0)
    if not config.feasibility:
        res = scorer.score(state, first[:1]) if scorer is not None else None
        return SelectionResult(
            segment=first[0].copy(),
            index=0,
            attempt=0,
            attempts=1,
            energies=[] if res is None else [res.energies.copy()],
            energy=math.nan if res is None else float(res.energies[0]),
            feasible=True,
            fallback=None,
            predicted_states=None if res is None else res.predicted_states[0].copy(),
        )
    if scorer is None:
        msg = "feasibility selection is on but no scorer was given"
        raise SelectionError(msg)
    energies: list[np.ndarray] = []
    best: tuple[float, int, int, np.ndarray, np.ndarray] | None = None
    cands = first
    for attempt in range(config.max_resamples + 1):
        if attempt > 0:
            cands = _checked(sampler(attempt), attempt)
        res = scorer.score(state, cands)
        e = np.asarray(res.energies, dtype=np.float64)
        energies.append(res.energies.copy())
        # a NaN energy (diverged rollout) must never win the argmin
        e = np.where(np.isfinite(e), e, np.inf)
        i = int(np.argmin(e))
        if best is None or e[i] < best[0]:
            best = (float(e[i]), attempt, i, cands[i].copy(), res.predicted_states[i].copy())
        if e[i] <= config.tau_e:
            return SelectionResult(
                cands[i].copy(),
                i,
                attempt,
                attempt + 1,
                energies,
                float(e[i]),
                True,
                None,
                res.predicted_states[i].copy(),
            )
    if best is None:  # unreachable: the loop runs at least once
        msg = "no attempt was scored"
        raise SelectionError(msg)
    attempts = config.max_resamples + 1
    if config.fallback is Fallback.RELAX:
        return SelectionResult(best[3], best[2], best[1], attempts, energies, best[0], False, Fallback.RELAX, best[4])
    seg = hold if hold is not None else hold_segment(cands.shape[1], cands.shape[2])
    seg = np.asarray(seg, dtype=np.float32)
    if seg.shape != cands.shape[1:]:
        msg = f"hold segment must have shape {cands.shape[1:]}, got {seg.shape}"
        raise SelectionError(msg)
    hres = scorer.score(state, seg[None])
    return SelectionResult(
        seg.copy(),
        -1,
        -1,
        attempts,
        energies,
        float(hres.energies[0]),
        False,
        Fallback.HOLD,
        hres.predicted_states[0].copy(),
    )


class Variant(enum.StrEnum):
    """Ablation variants of the execution loop."""

    BASE = "base"
    NO_REFLECTION = "no_reflection"
    NO_FEASIBILITY = "no_feasibility"
    NO_CYCLE_TRAINING = "no_cycle_training"
    FULL = "full"


@dataclass(frozen=True)
class VariantConfig:
    """Which mechanisms a variant runs and which checkpoint kind it loads."""

    variant: Variant
    feasibility_selection: bool
    reflection: bool
    checkpoint_kind: str  # "full" (trained with L_cyc) or "ct" (lambda_cyc = 0)
    single_candidate: bool  # draw K=1 (no selection happens, so more candidates would be wasted)

    def __post_init__(self) -> None:
        if self.checkpoint_kind not in ("full", "ct"):
            msg = f"VariantConfig.checkpoint_kind must be 'full' or 'ct', got {self.checkpoint_kind!r}"
            raise ConfigError(msg)

    def selection_config(
        self, tau_e: float, max_resamples: int = 2, fallback: Fallback | str = Fallback.RELAX
    ) -> SelectionConfig:
        """SelectionConfig implementing this variant."""
        return SelectionConfig(
            tau_e, max_resamples if self.feasibility_selection else 0, Fallback(fallback), self.feasibility_selection
        )


VARIANTS: dict[Variant, VariantConfig] = {
    Variant.BASE: VariantConfig(Variant.BASE, False, False, "full", True),
    Variant.NO_REFLECTION: VariantConfig(Variant.NO_REFLECTION, True, False, "full", False),
    Variant.NO_FEASIBILITY: VariantConfig(Variant.NO_FEASIBILITY, False, True, "full", True),
    Variant.NO_CYCLE_TRAINING: VariantConfig(Variant.NO_CYCLE_TRAINING, True, True, "ct", False),
    Variant.FULL: VariantConfig(Variant.FULL, True, True, "full", False),
}


def variant_config(variant: Variant | str) -> VariantConfig:
    """VariantConfig of a variant name."""
    try:
        return VARIANTS[Variant(variant)]
    except ValueError:
        msg = f"unknown variant {variant!r}; known: {[v.value for v in Variant]}"
        raise ConfigError(msg) from None
