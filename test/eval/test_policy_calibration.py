"""tau_delta and tau_E fitted to the policy's own episodes: scale, excluded dims, flag report, end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.core.calibration import flagged as flags
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.eval.policy_calibration import (
    EXCLUDED_SCALE,
    collect_policy_steps,
    fit_tau_delta,
    fit_thresholds,
    flag_report,
    policy_scale,
)

ROOT = Path(__file__).resolve().parents[2]
SPEC = StateSpec(("a", "b", "c", "t0", "t1"), {"pos": (0, 3), "task": (3, 5)})


def test_constant_dims_are_excluded_and_their_block_is_not_tested() -> None:
    rng = np.random.default_rng(0)
    d = np.concatenate([rng.normal(0, [0.01, 0.02, 0.03], (500, 3)), np.zeros((500, 2))], axis=1)
    sc = policy_scale(d)
    assert np.allclose(sc[:3], [0.01, 0.02, 0.03], rtol=0.1) and np.all(sc[3:] == EXCLUDED_SCALE)
    tau = fit_tau_delta(d, SPEC, 0.95)
    assert "task" not in tau.per_block and "pos" in tau.per_block
    # a task one-hot that "changes" by 1 (a prediction error of F on a constant dim) is never a flag
    odd = np.array([[0.0, 0.0, 0.0, 1.0, -1.0]])
    assert not flags(tau, SPEC, odd)[0]
    assert flags(tau, SPEC, np.array([[0.2, 0.0, 0.0, 0.0, 0.0]]))[0], "10 std on a moving dim is a flag"
    # on the calibration data itself at most the nominal share is flagged (Bonferroni over the tests)
    assert flags(tau, SPEC, d).mean() <= 0.05


def test_flag_report_counts_shares_and_flags_without_a_stage_after() -> None:
    episodes = [{"success": True}, {"success": False}]
    ep = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    stage = np.array([0, 0, 1, 0, 0, 0, 0, 0], bool)
    hit = np.array([1, 0, 0, 1, 1, 1, 0, 0], bool)
    r = flag_report(hit, ep, stage, episodes, keep=np.ones(8, bool), window=3)
    assert r["successful"]["flagged_share"] == 0.5 and r["failed"]["flagged_share"] == 0.5
    # success: the flag at 0 is followed by the stage at 2; the one at 3 has nothing after it
    assert r["successful"]["flag_then_no_stage_share"] == 0.5
    assert r["failed"]["flag_then_no_stage_share"] == 1.0
    r = flag_report(hit, ep, stage, episodes, keep=ep == 0)
    assert r["failed"]["steps"] == 0


def test_end_to_end_on_the_committed_models() -> None:
    if not (ROOT / "models" / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.factory import load_bundle, load_controller

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="no_reflection", k=4))
    data = collect_policy_steps(ctrl, ("table_busy",), 11, 2, max_steps=30)
    assert len(data.episodes) == 2 and len(data.states) == sum(e["steps"] for e in data.episodes)
    bundle = load_bundle(ROOT / "models", "full")
    for e in data.episodes:  # 30 steps never finish table_busy: call them successes to have calibration data
        e["success"] = True
    fit = fit_thresholds(data, bundle, quantile=0.9, tau_e_quantile=0.9)
    rep = fit["report"]
    assert fit["tau_e"] > 0 and 0.0 < rep["candidates_accepted_held_out_successful"] <= 1.0
    assert "task.table_busy" in rep["excluded_dims"] or any(d.startswith("task") for d in rep["excluded_dims"])
    assert rep["held_out"]["successful"]["steps"] == data.episodes[1]["steps"]
