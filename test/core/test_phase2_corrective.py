"""Corrective actions -> D_ref: a resolving correction is kept, none is reported, the restore replays the step.

The search logic runs against a fake simulator, policy and scorer (a 1-D world in the first state
dimension), so each criterion can be made to pass or fail on purpose; the last tests restore real
MuJoCo states recorded by the in-process runner.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.corrective import (
    Correction,
    CorrectionConfig,
    DRef,
    FailureCase,
    SimStep,
    build_d_ref,
    find_correction,
)
from physreflect_ros.core.energy import EnergyResult
from physreflect_ros.core.errors import ConfigError, DatasetError
from physreflect_ros.core.guidance import augment, lookup
from physreflect_ros.core.state_spec import StateSpec

SPEC = StateSpec(("x", "y"), {"pos": (0, 1), "other": (1, 2)})
TAU = TauDelta(0.05, {"pos": 0.05, "other": 0.05})
H = 4


class FakeSim:
    """x moves by the action's dx; a stage completes when x crosses 1; x < -1 is an irrecoverable failure."""

    def __init__(self, slip: float = 0.0) -> None:
        self.x = 0.0
        self.slip = slip  # unmodelled extra motion per step (what F does not predict)
        self.restores = 0

    def restore(self, task: str, sim_state: np.ndarray, disturbances: str) -> np.ndarray:
        self.x = float(sim_state[0])
        self.restores += 1
        return np.array([self.x, 0.0], dtype=np.float32)

    def step(self, action: np.ndarray) -> SimStep:
        before = self.x
        self.x += float(action[0]) + self.slip
        return SimStep(np.array([self.x, 0.0], dtype=np.float32), np.asarray(action, dtype=np.float32),
                       stage_advanced=before < 1.0 <= self.x, failed=self.x < -1.0, done=self.x < -1.0,
                       success=False)


class FakePolicy:
    """Candidate i moves by dxs[i] every step; records what it was asked for."""

    default_horizon = H

    def __init__(self, dxs: list[float]) -> None:
        self.dxs = dxs
        self.calls: list[dict] = []

    def sample(self, state: np.ndarray, instruction: str, *, k: int, horizon: int, temperature: float,
               rng: np.random.Generator) -> np.ndarray:
        self.calls.append({"k": k, "horizon": horizon, "temperature": temperature, "instruction": instruction})
        out = np.zeros((k, horizon, 7), dtype=np.float32)
        for i in range(k):
            out[i, :, 0] = self.dxs[i % len(self.dxs)]
        return out


class FakeScorer:
    """F predicts x + dx; the energy prefers candidates listed first (E = index)."""

    def score(self, state: np.ndarray, cands: np.ndarray) -> EnergyResult:
        k, h, _ = cands.shape
        pred = np.zeros((k, h, 2), dtype=np.float32)
        pred[:, :, 0] = state[0] + np.cumsum(cands[:, :, 0], axis=1)
        return EnergyResult(np.arange(k, dtype=np.float32), pred, np.zeros((k, h, 7), np.float32),
                            np.zeros((k, h), np.float32))


def _case(x: float = 0.0, sim_state: np.ndarray | None = None, index: int = 3) -> FailureCase:
    return FailureCase(index=index, s_t=np.array([x, 0.0], np.float32), a_fail=np.zeros(7, np.float32),
                       delta=np.array([0.3, 0.0], np.float32), instruction="open the drawer", task="drawer_cycle",
                       sim_state=np.array([x]) if sim_state is None else sim_state, disturbances="none",
                       group="bag#0", s_next=np.array([x, 0.0], np.float32))


def _find(case: FailureCase, policy: FakePolicy, sim: FakeSim, **cfg: object) -> Correction:
    return find_correction(case, "adjust_magnitude", policy=policy, scorer=FakeScorer(), tau=TAU, spec=SPEC, sim=sim,
                           config=CorrectionConfig(**cfg))  # type: ignore[arg-type]


def test_a_resolving_correction_is_kept_with_its_whole_segment() -> None:
    # F is right only when nothing slips, so only progress can resolve; candidate 2 reaches x >= 1 in 4 steps
    sim = FakeSim(slip=0.1)
    c = _find(_case(0.2), FakePolicy([-0.05, 0.0, 0.25]), sim, max_rollouts=8, rollout_steps=H, criterion="progress")
    assert c.resolved and c.reason == "progress", c
    assert c.segment is not None and c.segment.shape == (H, 7) and np.allclose(c.segment[:, 0], 0.25)
    assert c.attempt == 0 and c.rollouts == 3  # the lowest-energy candidates are rolled out first
    assert c.replay_error == pytest.approx(0.1, abs=1e-6)  # a_fail re-executed: x + slip vs the recorded x


def test_the_discrepancy_criterion_needs_delta_within_tau() -> None:
    sim = FakeSim(slip=0.0)  # F predicts every candidate exactly
    c = _find(_case(0.0), FakePolicy([0.1]), sim, criterion="discrepancy")
    assert c.resolved and c.reason == "discrepancy" and c.first_delta_norm == pytest.approx(0.0, abs=1e-6)
    c2 = _find(_case(0.0), FakePolicy([0.1]), FakeSim(slip=0.2), criterion="discrepancy")
    assert not c2.resolved


def test_no_resolving_candidate_is_reported_not_kept() -> None:
    sim = FakeSim(slip=0.2)
    c = _find(_case(0.0), FakePolicy([0.0, -0.01]), sim, attempts=3, max_rollouts=2, rollout_steps=2)
    assert not c.resolved and c.segment is None
    assert c.rollouts == 6 and "none of 6 rollouts" in c.reason


def test_a_rollout_that_fails_the_task_is_not_a_correction() -> None:
    # the candidate's delta is within tau (F predicts it exactly), but it drives x below -1: skipped under 'any'
    sim = FakeSim(slip=0.0)
    c = _find(_case(-0.9), FakePolicy([-0.5, 0.0]), sim, max_rollouts=1, rollout_steps=2, criterion="any")
    assert not c.resolved


def test_sampling_uses_l_plus_g_and_the_tokens_adjustments() -> None:
    pol = FakePolicy([0.0])
    find_correction(_case(), "realign", policy=pol, scorer=FakeScorer(), tau=TAU, spec=SPEC, sim=FakeSim(0.2),
                    config=CorrectionConfig(k=16, horizon=8, temperature=1.0, attempts=1, max_rollouts=1))
    g = lookup("realign")
    call = pol.calls[0]
    assert call["instruction"] == augment("open the drawer", "realign")
    assert call["k"] == round(16 * g.k_scale) and call["temperature"] == pytest.approx(g.temperature_scale)
    assert call["horizon"] >= H  # the label is always a whole native segment


def test_missing_sim_state_is_reported() -> None:
    c = _find(_case(sim_state=np.zeros(0)), FakePolicy([0.5]), FakeSim())
    assert not c.resolved and c.reason == "no simulator state recorded"


def test_build_d_ref_keeps_only_resolved_and_counts_by_token(tmp_path: Path) -> None:
    cases = [_case(0.8, index=0), _case(-0.5, index=1), _case(sim_state=np.zeros(0), index=2)]
    d_ref, rep, found = build_d_ref(cases, ["regrasp", "slow_down", "regrasp"], policy=FakePolicy([0.3]),
                                    scorer=FakeScorer(), tau=TAU, spec=SPEC, sim=FakeSim(slip=0.2),
                                    config=CorrectionConfig(max_rollouts=1, rollout_steps=1, criterion="progress"))
    assert [c.resolved for c in found] == [True, False, False]
    assert len(d_ref) == 1 and d_ref.rows.tolist() == [0] and d_ref.tokens == ["regrasp"]
    assert rep.attempted == 3 and rep.resolved == 1 and rep.no_sim_state == 1 and rep.resolve_rate == 0.5
    assert rep.by_token["regrasp"] == {"attempted": 1, "resolved": 1}
    assert rep.by_reason == {"progress": 1, "unresolved": 1, "no simulator state recorded": 1}
    path = tmp_path / "d_ref.npz"
    d_ref.save_npz(path)
    back = DRef.load_npz(path, SPEC)
    assert back.tokens == d_ref.tokens and np.array_equal(back.a_succ, d_ref.a_succ)
    other = StateSpec(("x", "z"), {"pos": (0, 1), "other": (1, 2)})
    with pytest.raises(DatasetError, match="refusing"):
        DRef.load_npz(path, other)


@pytest.mark.parametrize(("field", "value"), [("criterion", "maybe"), ("attempts", 0), ("rollout_steps", 0),
                                              ("continue_steps", -1), ("temperature", 0.0)])
def test_bad_correction_config_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ConfigError, match=field):
        CorrectionConfig(**{field: value})  # type: ignore[arg-type]


def test_d_ref_that_does_not_fit_a_model_is_refused_by_name(tmp_path: Path) -> None:
    rows = DRef(np.zeros((2, 2)), np.zeros((2, 7)), np.zeros((2, 2)), ["l", "l"], ["regrasp", "slow_down"],
                np.zeros((2, H, 7)), np.array(["g", "g"]), np.array([0, 1]), SPEC.digest)
    rows.check_fits(SPEC, horizon=H, a_dim=7)
    with pytest.raises(DatasetError, match="the guided corrections holds no rows"):
        DRef(np.zeros((0, 2)), np.zeros((0, 7)), np.zeros((0, 2)), [], [], np.zeros((0, H, 7)), np.array([]),
             np.array([]), SPEC.digest).check_fits(SPEC, what="the guided corrections")
    wide = StateSpec(("x", "y", "z"), {"all": (0, 3)})
    with pytest.raises(DatasetError, match=r"states of 2 dims, layout .*StateSpec has 3 dims"):
        rows.check_fits(wide)
    foreign = DRef(rows.s_t, rows.a_fail, rows.delta, rows.instructions, rows.tokens, rows.a_succ, rows.groups,
                   rows.rows, "0" * 16)
    with pytest.raises(DatasetError, match="layout 000000000000"):
        foreign.check_fits(SPEC)
    with pytest.raises(DatasetError, match=r"\(4, 7\) \(steps, action dims\); the policy's horizon is 8"):
        rows.check_fits(SPEC, horizon=8)
    with pytest.raises(DatasetError, match=r"8-step segments of 6 dims"):
        rows.check_fits(SPEC, horizon=8, a_dim=6)
    # a file that records no layout cannot prove it fits
    blank = DRef(rows.s_t, rows.a_fail, rows.delta, rows.instructions, rows.tokens, rows.a_succ, rows.groups,
                 rows.rows, "")
    blank.save_npz(tmp_path / "blank.npz")
    assert len(DRef.load_npz(tmp_path / "blank.npz")) == 2
    with pytest.raises(DatasetError, match="records no state layout"):
        DRef.load_npz(tmp_path / "blank.npz", SPEC)


def test_d_ref_refuses_tokens_outside_the_vocabulary() -> None:
    with pytest.raises(DatasetError, match="vocabulary"):
        DRef(np.zeros((1, 2)), np.zeros((1, 7)), np.zeros((1, 2)), ["l"], ["push_harder"], np.zeros((1, H, 7)),
             np.array(["g"]), np.array([0]))


# ---------------------------------------------------------------------------------------------------
# real simulator


def _other_state() -> np.ndarray:
    from physreflect_ros.sim.env import make_env

    return make_env("lid_open", 3, "strong").get_sim_state()


def test_restoring_a_recorded_mujoco_step_replays_it_exactly() -> None:
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.sim.restore import SimRestorer

    recs: list[dict] = []
    run_episode("drawer_cycle", 15, source="noisy_expert", disturbances="strong", max_steps=25,
                sink=lambda _t, _ty, p, _s: recs.append(p))
    assert len(recs) >= 6, f"the episode ended after {len(recs)} steps"
    sim = SimRestorer()
    sim.restore("lid_open", _other_state(), "strong")
    for rec in recs[::-3]:  # several steps, restored backwards, after another task's env was used
        sim.restore("drawer_cycle", rec["sim_state"], "strong")
        out = sim.step(rec["actions"][:7])
        assert np.array_equal(out.state, rec["s_next"]), f"step {rec['step_id']}: replay differs"
        assert out.stage_advanced == rec["stage_advanced"]
    # the wrong disturbance level does not replay the recorded physics (why the level travels with D_fail)
    rec = recs[-1]
    sim.restore("drawer_cycle", rec["sim_state"], "none")
    assert not np.array_equal(sim.step(rec["actions"][:7]).state, rec["s_next"])


def test_correction_search_on_real_policy_failures() -> None:
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_bundle, load_controller
    from physreflect_ros.sim.restore import SimRestorer

    models = Path(__file__).resolve().parents[2] / "models"
    if not (models / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    ctrl = load_controller(models, ExecutionConfig(variant="no_reflection"))
    # the first policy episode (of a few; which one depends on the committed checkpoint) with a
    # flagged step gives the failures; with tau_delta fitted to the policy's successful runs the
    # first flags come at the handle, 58-103 steps in
    flagged: list[dict] = []
    for seed in range(5, 11):
        recs: list[dict] = []
        run_episode("drawer_cycle", seed, controller=ctrl, max_steps=120,
                    sink=lambda _t, _ty, p, _s, out=recs: out.append(p))
        flagged = [r for r in recs if r["discrepancy"]][:2]
        if flagged:
            break
    assert flagged, "six policy episodes produced no discrepancy"
    cases = [FailureCase(i, r["s_t"], r["actions"][:7], r["delta"], r["instruction"], "drawer_cycle", r["sim_state"],
                         "none", "e0", r["s_next"]) for i, r in enumerate(flagged)]
    bundle = load_bundle(models, "full")
    assert bundle.tau_delta is not None
    d_ref, rep, found = build_d_ref(cases, ["adjust_magnitude"] * len(cases), policy=bundle.build_policy(),
                                    scorer=bundle.build_scorer(), tau=bundle.tau_delta, spec=bundle.state_spec,
                                    sim=SimRestorer(), config=CorrectionConfig(max_rollouts=3, attempts=1))
    assert rep.attempted == len(cases) and rep.replay_error_max == 0.0  # the restore reproduced each step
    assert len(d_ref) == sum(c.resolved for c in found) == rep.resolved
    for c in found:
        if c.resolved:
            assert c.segment is not None and c.segment.shape == (8, 7) and math.isfinite(c.energy)
