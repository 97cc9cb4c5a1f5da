"""Algorithm 2 selection: argmin, bounded resampling, relax/hold/policy fallbacks, variants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from physreflect_ros.core.energy import EnergyResult
from physreflect_ros.core.errors import ConfigError, SelectionError
from physreflect_ros.core.selection import (
    Fallback,
    SelectionConfig,
    Variant,
    hold_segment,
    select_candidate,
    variant_config,
)


class FirstActionScorer:
    """E = value of a[0, 0]; predicted state = cumulative sum of a[:, 0]."""

    def __init__(self) -> None:
        self.calls = 0

    def score(self, state: np.ndarray, candidates: np.ndarray) -> EnergyResult:
        self.calls += 1
        k, h, a = candidates.shape
        pred = np.cumsum(candidates[:, :, :1], axis=1) + np.asarray(state)[:1]
        return EnergyResult(
            candidates[:, 0, 0].astype(np.float32).copy(),
            pred,
            np.zeros((k, h, a), np.float32),
            np.zeros((k, h), np.float32),
        )


def sets(*energies: list[float]) -> list[np.ndarray]:
    out = []
    for es in energies:
        c = np.zeros((len(es), 2, 7), np.float32)
        c[:, :, 0] = np.asarray(es)[:, None]
        out.append(c)
    return out


def sampler_of(cand_sets: list[np.ndarray]) -> tuple[list[int], object]:
    seen: list[int] = []

    def sample(attempt: int) -> np.ndarray:
        seen.append(attempt)
        return cand_sets[attempt]

    return seen, sample


def test_argmin_when_feasible_first_try() -> None:
    seen, sample = sampler_of(sets([3.0, 1.0, 2.0]))
    r = select_candidate(np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.5))
    assert (r.index, r.attempt, r.attempts, r.feasible, r.fallback) == (1, 0, 1, True, None)
    assert r.energy == 1.0 and seen == [0]
    np.testing.assert_allclose(r.predicted_next_state, [1.0])


def test_resamples_until_feasible() -> None:
    seen, sample = sampler_of(sets([5.0, 4.0], [3.0, 0.5], [0.1]))
    r = select_candidate(np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.0, max_resamples=3))
    assert (r.index, r.attempt, r.attempts, r.feasible) == (1, 1, 2, True)
    assert seen == [0, 1] and len(r.energies) == 2


def test_bounded_then_relax_takes_best_over_all_attempts() -> None:
    seen, sample = sampler_of(sets([5.0, 4.0], [3.0, 2.5], [6.0], [0.0]))
    r = select_candidate(
        np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.0, max_resamples=2, fallback="relax")
    )
    assert seen == [0, 1, 2]  # bounded: the 4th (feasible) set is never drawn
    assert (r.attempt, r.index, r.attempts, r.feasible, r.fallback) == (1, 1, 3, False, Fallback.RELAX)
    assert r.energy == 2.5 and r.segment[0, 0] == 2.5


def test_policy_fallback_executes_the_policys_own_first_candidate() -> None:
    seen, sample = sampler_of(sets([5.0, 4.0], [3.0, 2.5], [6.0]))
    r = select_candidate(
        np.zeros(1), sample, FirstActionScorer(),
        SelectionConfig(tau_e=1.0, max_resamples=2, fallback="policy", rule="first_feasible"),
    )
    assert seen == [0, 1, 2]
    # not the lowest energy seen (2.5, attempt 1): the first attempt's first candidate, flagged infeasible
    assert (r.attempt, r.index, r.attempts, r.feasible, r.fallback) == (0, 0, 3, False, Fallback.POLICY)
    assert r.energy == 5.0 and r.segment[0, 0] == 5.0 and len(r.energies) == 3
    np.testing.assert_allclose(r.predicted_next_state, [5.0])


def test_hold_fallback() -> None:
    _, sample = sampler_of(sets([5.0], [4.0]))
    hold = hold_segment(2, gripper=1.0)
    r = select_candidate(
        np.zeros(1),
        sample,
        FirstActionScorer(),
        SelectionConfig(tau_e=1.0, max_resamples=1, fallback=Fallback.HOLD),
        hold=hold,
    )
    assert (r.index, r.attempt, r.feasible, r.fallback) == (-1, -1, False, Fallback.HOLD)
    np.testing.assert_array_equal(r.segment, hold)
    assert r.segment[:, :6].sum() == 0 and r.predicted_states is not None


def test_nan_energy_never_wins() -> None:
    _, sample = sampler_of(sets([math.nan, 0.5]))
    r = select_candidate(np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.0))
    assert r.index == 1


def test_no_feasibility_takes_first_and_still_predicts() -> None:
    seen, sample = sampler_of(sets([9.0, 0.0]))
    sc = FirstActionScorer()
    r = select_candidate(np.zeros(1), sample, sc, variant_config("no_feasibility").selection_config(tau_e=1.0))
    assert (r.index, r.attempts, r.feasible, seen) == (0, 1, True, [0])
    assert r.predicted_states is not None and sc.calls == 1
    r2 = select_candidate(np.zeros(1), sample, None, SelectionConfig(feasibility=False))
    assert r2.predicted_states is None and math.isnan(r2.energy)


def test_variants_table() -> None:
    assert not variant_config("base").feasibility_selection and not variant_config("base").reflection
    assert variant_config(Variant.NO_REFLECTION).feasibility_selection
    assert not variant_config(Variant.NO_REFLECTION).reflection
    assert variant_config("no_cycle_training").checkpoint_kind == "ct"
    full = variant_config("full")
    assert full.feasibility_selection and full.reflection and full.checkpoint_kind == "full"
    assert variant_config("base").selection_config(1.0, max_resamples=5).max_resamples == 0
    with pytest.raises(ConfigError, match="unknown variant"):
        variant_config("nope")


def test_config_and_sampler_validation() -> None:
    with pytest.raises(ConfigError, match="tau_e"):
        SelectionConfig(tau_e=-1.0)
    with pytest.raises(ConfigError, match="max_resamples"):
        SelectionConfig(max_resamples=-1)
    with pytest.raises(SelectionError, match="expected candidates"):
        select_candidate(np.zeros(1), lambda i: np.zeros((2, 7)), FirstActionScorer(), SelectionConfig())
    with pytest.raises(SelectionError, match="no scorer"):
        select_candidate(np.zeros(1), lambda i: np.zeros((1, 2, 7)), None, SelectionConfig())


def test_first_feasible_rule_keeps_sampling_order() -> None:
    # energies 3, 1.2, 0.5, 1.0 with tau_E 1.5: argmin takes index 2, first_feasible index 1
    cfg = SelectionConfig(tau_e=1.5, rule="first_feasible")
    _, sample = sampler_of(sets([3.0, 1.2, 0.5, 1.0]))
    r = select_candidate(np.zeros(1), sample, FirstActionScorer(), cfg)
    assert (r.index, r.energy, r.feasible) == (1, pytest.approx(1.2), True)
    _, sample = sampler_of(sets([3.0, 1.2, 0.5, 1.0]))
    assert select_candidate(np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.5)).index == 2
    # nothing feasible: resampling and the relax fallback are the same as under argmin
    _, sample = sampler_of(sets([5.0, 4.0], [3.0, 2.5], [6.0]))
    r = select_candidate(np.zeros(1), sample, FirstActionScorer(), SelectionConfig(tau_e=1.0, rule="first_feasible"))
    assert (r.attempt, r.index, r.feasible, r.fallback) == (1, 1, False, Fallback.RELAX)
    with pytest.raises(ConfigError, match="rule"):
        SelectionConfig(rule="random")
