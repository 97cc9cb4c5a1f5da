"""sim.infeasible: segments are labelled by what the physics did, not by how they were generated."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.graph.episode import run_episode
from physreflect_ros.sim.env import make_env
from physreflect_ros.sim.infeasible import (
    KINDS,
    OutcomeThresholds,
    build_infeasible_set,
    execute_and_label,
    perturb,
)


@pytest.fixture(scope="module")
def expert_run() -> list[dict]:
    recs: list[dict] = []
    run_episode("shelf_insert", 11, source="expert", sink=lambda t, n, p, s: recs.append(p))
    return recs


def _env_at(rec: dict):
    env = make_env("shelf_insert", 0)
    env.set_sim_state(rec["sim_state"])
    return env


def test_executed_expert_segments_are_feasible(expert_run: list[dict]) -> None:
    for t in (0, 10, 20, 30):
        seg = np.stack([r["commanded_actions"][:7] for r in expert_run[t : t + 8]])
        out = execute_and_label(_env_at(expert_run[t]), seg)
        assert not out.infeasible, (t, out)


def test_driving_into_the_table_is_infeasible_by_outcome(expert_run: list[dict]) -> None:
    rec = expert_run[0]
    seg = np.zeros((8, 7), dtype=np.float32)
    seg[:, 2] = -0.05  # 40 cm straight down from 30 cm above the table
    out = execute_and_label(_env_at(rec), seg)
    assert out.infeasible and ("workspace" in out.reasons or "penetration" in out.reasons)
    # the same segment is feasible when the outcome limits are lifted: the label is the outcome
    lax = OutcomeThresholds(penetration_m=1.0, force_n=1e9, slip_mps=1e9, clamp_reasons=())
    assert not execute_and_label(_env_at(rec), seg, lax).infeasible


def test_perturbations_and_set_are_deterministic(expert_run: list[dict]) -> None:
    rec = expert_run[5]
    seg = np.stack([r["commanded_actions"][:7] for r in expert_run[5:13]])
    for k in KINDS:
        a = perturb(k, rec["s_t"], seg, np.random.default_rng(1))
        b = perturb(k, rec["s_t"], seg, np.random.default_rng(1))
        assert a.shape == (8, 7) and np.array_equal(a, b)
        assert np.all(a[:, 6] >= 0) and np.all(a[:, 6] <= 1)
    starts = [("shelf_insert", r["sim_state"], r["s_t"], seg) for r in expert_run[:16]]
    s1 = build_infeasible_set(starts, seed=3)
    s2 = build_infeasible_set(starts, seed=3)
    assert np.array_equal(s1.infeasible, s2.infeasible) and np.array_equal(s1.segments, s2.segments)
    assert s1.infeasible.any() and set(s1.kinds.tolist()) == set(KINDS)
    assert all(bool(r) == y for r, y in zip(s1.reasons.tolist(), s1.infeasible.tolist(), strict=True))
    assert sum(v["generated"] for v in s1.counts().values()) == 16
