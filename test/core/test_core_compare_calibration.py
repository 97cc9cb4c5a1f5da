"""compare_calibration: paired stratified bootstrap of AUROC / accept-rate differences between two checkpoints."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from physreflect_ros.core.calibration import auroc
from physreflect_ros.core.evaluation import compare_calibration


class _EnergyOfFirstDim:
    """Scorer stand-in: E = scale * segment[0, 0], so energies are chosen through the segments."""

    def __init__(self, scale: float) -> None:
        self.scale = scale

    def score(self, states: np.ndarray, segments: np.ndarray) -> SimpleNamespace:
        return SimpleNamespace(energies=self.scale * np.asarray(segments)[:, 0, 0])


def _bundle(scale: float, tau_e: float) -> SimpleNamespace:
    return SimpleNamespace(build_scorer=lambda: _EnergyOfFirstDim(scale), tau_e=tau_e)


def _segments(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    seg = np.zeros((len(values), 2, 7), dtype=np.float32)
    seg[:, 0, 0] = values
    return np.zeros((len(values), 3), dtype=np.float32), seg


def test_point_values_and_ci_against_direct_computation() -> None:
    rng = np.random.default_rng(1)
    ok_e, bad_e = rng.normal(0.0, 1.0, 300), rng.normal(1.5, 1.0, 80)
    ok, bad = _segments(ok_e), _segments(bad_e)
    a, b = _bundle(1.0, 0.5), _bundle(1.0, 1.0)  # same ranking, different thresholds
    out = compare_calibration(a, b, ok, bad, n_boot=500, seed=0)
    assert out["auroc_a"] == pytest.approx(auroc(bad_e, ok_e)) and out["auroc_diff"] == pytest.approx(0.0)
    # identical energies: every resample gives the same AUROC for both, so the CI is exactly 0
    assert out["auroc_diff_lo"] == pytest.approx(0.0) and out["auroc_diff_hi"] == pytest.approx(0.0)
    fa_a, fa_b = np.mean(bad_e <= 0.5), np.mean(bad_e <= 1.0)
    assert out["false_accept_a"] == pytest.approx(fa_a) and out["false_accept_b"] == pytest.approx(fa_b)
    assert out["false_accept_diff"] == pytest.approx(fa_a - fa_b)
    assert out["false_accept_diff_lo"] <= fa_a - fa_b <= out["false_accept_diff_hi"] < 0
    assert out["feasible_accept_a"] == pytest.approx(np.mean(ok_e <= 0.5))
    assert out["n_feasible"] == 300 and out["n_infeasible"] == 80


def test_a_better_separating_checkpoint_has_a_positive_auroc_ci() -> None:
    rng = np.random.default_rng(2)
    clean_ok, clean_bad = rng.normal(0.0, 1.0, 400), rng.normal(2.0, 1.0, 100)

    def two_dims(clean: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s, seg = _segments(clean + rng.normal(0.0, 2.0, clean.size))  # dim 0: the noisy view
        seg[:, 0, 1] = clean  # dim 1: the clean one
        return s, seg

    class Clean:
        def score(self, states: np.ndarray, segments: np.ndarray) -> SimpleNamespace:
            return SimpleNamespace(energies=np.asarray(segments)[:, 0, 1])

    a = SimpleNamespace(build_scorer=Clean, tau_e=1.0)
    out = compare_calibration(a, _bundle(1.0, 1.0), two_dims(clean_ok), two_dims(clean_bad), n_boot=400, seed=0)
    assert out["auroc_a"] > 0.9 > out["auroc_b"]
    assert 0 < out["auroc_diff_lo"] <= out["auroc_diff"] <= out["auroc_diff_hi"]
