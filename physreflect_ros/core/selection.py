"""Candidate selection of Algorithm 2 (lines 3-7) and the ablation variants.

full procedure: score the K candidates, take i* = argmin E; if E[i*] > tau_E draw a fresh set
(bounded by max_resamples extra attempts). If no attempt produced a feasible candidate the fallback
decides:
  relax - execute the lowest-energy candidate seen over *all* attempts, flagged infeasible
          (the paper's "or relax tau_E": the threshold is relaxed to the best achievable energy);
  hold  - execute a hold segment (zero motion, gripper command supplied by the caller), flagged;
  policy - execute the policy's own first candidate of the first attempt, flagged: the filter then
          only ever overrides the policy when it has a feasible alternative, and never replaces the
          policy's motion by the set's smallest one (argmin E over 48 candidates is the hesitation).
Which feasible candidate (SelectionConfig.rule):
  argmin         - the lowest-energy one (the paper's Algorithm 2);
  first_feasible - the first one in sampling order with E <= tau_E: rejection sampling from the
                   policy restricted to the feasible set, so the policy's own spread survives. argmin
                   always picks the most "typical" segment, which works like a temperature near 0;
                   the built-in policy needs its sampling noise to get past its hesitation points.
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


class Rule(enum.StrEnum):
    """Which candidate under tau_E is executed."""

    ARGMIN = "argmin"
    FIRST_FEASIBLE = "first_feasible"


class Fallback(enum.StrEnum):
    """What to execute when every attempt stayed above tau_E."""

    RELAX = "relax"
    HOLD = "hold"
    POLICY = "policy"


@dataclass
class SelectionConfig:
    """tau_E, the resampling bound and the fallback policy."""

    tau_e: float = math.inf
    max_resamples: int = 2
    fallback: Fallback = Fallback.RELAX
    feasibility: bool = True  # False: execute the first candidate (base / no_feasibility variants)
    rule: Rule = Rule.ARGMIN

    def __post_init__(self) -> None:
        self.fallback = Fallback(self.fallback)
        try:
            self.rule = Rule(self.rule)
        except ValueError:
            msg = f"SelectionConfig.rule must be one of {[r.value for r in Rule]}, got {self.rule!r}"
            raise ConfigError(msg) from None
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


class Selector:
    """Algorithm 2's sample-score-resample decision, one attempt at a time.

    The in-process loop (select_candidate) and the feasibility_scorer node (which receives each
    attempt as a CandidateSet message) both drive this one object, so the graph and the in-process
    runner choose the same segment for the same candidates.
    """

    def __init__(self, config: SelectionConfig, *, hold: np.ndarray | None = None) -> None:
        self.config = config
        self.hold = hold
        self.energies: list[np.ndarray] = []
        self.attempts = 0
        self._best: tuple[float, int, int, np.ndarray, np.ndarray] | None = None
        self._first: tuple[float, int, int, np.ndarray, np.ndarray] | None = None
        self.result: SelectionResult | None = None

    @property
    def scores_all(self) -> bool:
        """False when only the first candidate is scored (feasibility selection off)."""
        return self.config.feasibility

    def offer(self, candidates: np.ndarray, result: EnergyResult | None) -> SelectionResult | None:
        """Take the next attempt's candidates and their energies; return the decision or None to resample.

        With feasibility off, `result` scores candidates[:1] only (or is None without a scorer).
        """
        if self.result is not None:
            msg = "this selection is already decided; start a new Selector for the next step"
            raise SelectionError(msg)
        attempt = self.attempts
        cands = _checked(candidates, attempt)
        self.attempts += 1
        if not self.config.feasibility:
            self.result = SelectionResult(
                segment=cands[0].copy(),
                index=0,
                attempt=0,
                attempts=1,
                energies=[] if result is None else [result.energies.copy()],
                energy=math.nan if result is None else float(result.energies[0]),
                feasible=True,
                fallback=None,
                predicted_states=None if result is None else result.predicted_states[0].copy(),
            )
            return self.result
        if result is None:
            msg = "feasibility selection is on but no scorer was given"
            raise SelectionError(msg)
        e = np.asarray(result.energies, dtype=np.float64)
        if e.shape != (cands.shape[0],):
            msg = f"attempt {attempt}: expected {cands.shape[0]} energies, got shape {e.shape}"
            raise SelectionError(msg)
        self.energies.append(result.energies.copy())
        # a NaN energy (diverged rollout) must never win the argmin
        e = np.where(np.isfinite(e), e, np.inf)
        i = int(np.argmin(e))
        if self._best is None or e[i] < self._best[0]:
            self._best = (float(e[i]), attempt, i, cands[i].copy(), result.predicted_states[i].copy())
        if self._first is None:
            self._first = (float(e[0]), attempt, 0, cands[0].copy(), result.predicted_states[0].copy())
        if self.config.rule is Rule.FIRST_FEASIBLE and e[i] <= self.config.tau_e:
            i = int(np.nonzero(e <= self.config.tau_e)[0][0])
        if e[i] <= self.config.tau_e:
            self.result = SelectionResult(
                cands[i].copy(), i, attempt, attempt + 1, self.energies, float(e[i]), True, None,
                result.predicted_states[i].copy(),
            )
            return self.result
        if attempt < self.config.max_resamples:
            return None
        return None if self.config.fallback is Fallback.HOLD else self._fall_back()

    def _fall_back(self) -> SelectionResult:
        kept = self._first if self.config.fallback is Fallback.POLICY else self._best
        if kept is None:  # unreachable: offer() sets both before any fallback
            msg = "no attempt was scored"
            raise SelectionError(msg)
        self.result = SelectionResult(
            kept[3], kept[2], kept[1], self.attempts, self.energies, kept[0], False, self.config.fallback, kept[4]
        )
        return self.result

    @property
    def needs_hold(self) -> bool:
        """True when every attempt failed and the hold fallback must be scored and executed."""
        return (
            self.result is None
            and self.config.feasibility
            and self.config.fallback is Fallback.HOLD
            and self.attempts > self.config.max_resamples
        )

    def hold_segment_for(self, horizon: int, action_dim: int) -> np.ndarray:
        """The hold segment the fallback executes (checked against the candidates' shape)."""
        seg = np.asarray(self.hold if self.hold is not None else hold_segment(horizon, action_dim), dtype=np.float32)
        if seg.shape != (horizon, action_dim):
            msg = f"hold segment must have shape {(horizon, action_dim)}, got {seg.shape}"
            raise SelectionError(msg)
        return seg

    def offer_hold(self, segment: np.ndarray, result: EnergyResult) -> SelectionResult:
        """Decide the hold fallback with the hold segment's own energy and prediction."""
        if not self.needs_hold:
            msg = "offer_hold is only valid after every attempt failed under the hold fallback"
            raise SelectionError(msg)
        self.result = SelectionResult(
            np.asarray(segment, dtype=np.float32).copy(), -1, -1, self.attempts, self.energies,
            float(result.energies[0]), False, Fallback.HOLD, result.predicted_states[0].copy(),
        )
        return self.result


def select_candidate(
    state: np.ndarray,
    sampler: Sampler,
    scorer: CandidateScorer | None,
    config: SelectionConfig,
    *,
    hold: np.ndarray | None = None,
) -> SelectionResult:
    """Run Algorithm 2's sample-score-resample loop and return the executed segment."""
    selector = Selector(config, hold=hold)
    attempt = 0
    while True:
        cands = _checked(sampler(attempt), attempt)
        scored = cands if selector.scores_all else cands[:1]
        decided = selector.offer(cands, None if scorer is None else scorer.score(state, scored))
        if decided is not None:
            return decided
        if selector.needs_hold:
            if scorer is None:  # unreachable: feasibility without a scorer raised in offer()
                msg = "no scorer for the hold segment"
                raise SelectionError(msg)
            seg = selector.hold_segment_for(cands.shape[1], cands.shape[2])
            return selector.offer_hold(seg, scorer.score(state, seg[None]))
        attempt += 1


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
        self, tau_e: float, max_resamples: int = 2, fallback: Fallback | str = Fallback.RELAX,
        rule: Rule | str = Rule.ARGMIN,
    ) -> SelectionConfig:
        """SelectionConfig implementing this variant."""
        return SelectionConfig(
            tau_e, max_resamples if self.feasibility_selection else 0, Fallback(fallback), self.feasibility_selection,
            Rule(rule),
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
