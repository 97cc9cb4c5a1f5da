"""tau_E / tau_delta quantiles and AUROC against hand-computed values."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.core.calibration import TauDelta, auroc, calibrate_tau_delta, calibrate_tau_e
from physreflect_ros.core.errors import ConfigError, ShapeError
from physreflect_ros.core.state_spec import StateSpec


def test_tau_e_quantile() -> None:
    e = np.arange(1, 101, dtype=float)  # 1..100
    assert calibrate_tau_e(e, 0.95) == pytest.approx(95.05)  # numpy linear interpolation
    assert calibrate_tau_e(e, 1.0) == 100.0
    assert calibrate_tau_e([1.0, np.inf, 3.0], 0.5) == 2.0  # non-finite energies ignored
    with pytest.raises(ConfigError):
        calibrate_tau_e(e, 0.0)
    with pytest.raises(ShapeError):
        calibrate_tau_e([np.nan])


def test_tau_delta_global_and_blocks() -> None:
    spec = StateSpec(("a", "b", "c"), {"pos": (0, 2), "flag": (2, 3)})
    d = np.array([[3, 4, 0], [0, 0, 2], [6, 8, 0]], dtype=float)  # global norms 5, 2, 10
    td = calibrate_tau_delta(d, spec, quantile=0.5)
    # 3 tests (global + 2 blocks): each at the Bonferroni quantile 1 - 0.5/3 = 5/6; numpy's linear
    # interpolation over 3 sorted values puts it at position 5/3: global [2,5,10] -> 5 + 2/3*5
    assert td.global_ == pytest.approx(25 / 3)
    assert td.per_block == pytest.approx({"pos": 25 / 3, "flag": 4 / 3})  # pos [0,5,10], flag [0,0,2]
    assert td.quantile == 0.5  # the nominal level is what is recorded
    ex, parts = td.exceeded(np.array([0, 0, 1.5]), spec)
    assert ex and parts == ["flag"]
    ex, parts = td.exceeded(np.array([9, 0, 0.0]), spec)
    assert parts == ["global", "pos"]
    scaled = calibrate_tau_delta(d, spec, quantile=0.5, scale=np.array([1, 1, 2.0]))
    assert scaled.per_block["flag"] == pytest.approx(2 / 3) and scaled.exceeded(np.array([0, 0, 1.5]), spec)[0]
    assert TauDelta.from_dict(td.to_dict()) == td
    with pytest.raises(ShapeError):
        calibrate_tau_delta(np.zeros((2, 4)), spec)


def test_auroc_hand_values() -> None:
    assert auroc([3, 4], [1, 2]) == 1.0
    assert auroc([1, 2], [3, 4]) == 0.0
    # pairs (pos, neg): (1,1) tie .5, (1,2) 0, (3,1) 1, (3,2) 1 -> 2.5 / 4
    assert auroc([1, 3], [1, 2]) == pytest.approx(0.625)
    assert auroc([5, 5, 5], [5, 5]) == 0.5
    rng = np.random.default_rng(0)
    p, n = rng.normal(1, 1, 50), rng.normal(0, 1, 40)
    brute = np.mean([(x > y) + 0.5 * (x == y) for x in p for y in n])
    assert auroc(p, n) == pytest.approx(brute)
    with pytest.raises(ShapeError):
        auroc([], [1.0])


def test_tau_delta_flags_at_most_the_nominal_fraction_of_held_out_steps() -> None:
    names = tuple(f"x{i}" for i in range(22))
    spec = StateSpec(names, {f"b{k}": (2 * k, 2 * k + 2) for k in range(11)})
    rng = np.random.default_rng(3)
    calib, fresh = rng.normal(size=(20000, 22)), rng.normal(size=(20000, 22))
    td = calibrate_tau_delta(calib, spec, quantile=0.95)
    rate = np.mean([td.exceeded(row, spec)[0] for row in fresh[:4000]])
    assert rate <= 0.06, f"{rate:.3f} of in-distribution steps flagged (nominal 0.05)"


def test_flagged_fraction_matches_exceeded_row_by_row() -> None:
    from physreflect_ros.core.calibration import flagged_fraction

    spec = StateSpec(("a", "b", "c"), {"pos": (0, 2), "flag": (2, 3)})
    rng = np.random.default_rng(0)
    d = rng.normal(size=(200, 3))
    td = calibrate_tau_delta(d, spec, quantile=0.9, scale=np.array([1.0, 2.0, 0.5]))
    by_row = np.mean([td.exceeded(row, spec)[0] for row in d])
    assert flagged_fraction(td, spec, d) == pytest.approx(by_row)
    assert flagged_fraction(td, spec, d) <= 0.1 + 1e-9  # Bonferroni: at most the nominal share
    with pytest.raises(ShapeError):
        flagged_fraction(td, spec, d[:, :2])


def test_recalibrate_keeps_scale_and_rejects_empty_or_nan() -> None:
    from physreflect_ros.core.calibration import recalibrate_tau_delta

    spec = StateSpec(("a", "b"), {"pos": (0, 2)})
    prev = TauDelta(1.0, {"pos": 1.0}, [2.0, 2.0], 0.95)
    disc = np.tile(np.array([[6.0, 8.0]]), (100, 1))  # delta norm 10, scaled by 2: 5
    td = recalibrate_tau_delta(prev, spec, disc)
    assert td.scale == [2.0, 2.0] and td.global_ == pytest.approx(5.0) and td.quantile == 0.95
    assert recalibrate_tau_delta(prev, spec, disc, quantile=0.5).quantile == 0.5
    with pytest.raises(ShapeError):
        recalibrate_tau_delta(prev, spec, disc[:0])
    bad = disc.copy()
    bad[3, 0] = np.nan
    with pytest.raises(ConfigError):
        recalibrate_tau_delta(prev, spec, bad)
