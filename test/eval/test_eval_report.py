"""eval.report on synthetic records: the answers follow the numbers, whichever way they go."""

from __future__ import annotations

from pathlib import Path

import pytest

from physreflect_ros.eval.report import analyze, render_markdown, write_all

TASKS = ["drawer_cycle", "shelf_insert"]
N = 12


def _rec(task: str, variant: str, e: int, success: bool, above: int = 0, disc: int = 0) -> dict:
    steps = 10
    ps = {"energy": [1.0] * steps, "delta_norm": [0.5] * steps, "feasible": [1] * (steps - above) + [0] * above,
          "discrepancy": [1] * disc + [0] * (steps - disc), "stage_advanced": [0] * (steps - 1) + [int(success)],
          "clamped": [0] * steps, "attempts": [1] * steps, "reflection": [0] * steps}
    return {"task": task, "variant": variant, "seed": 1000, "episode": e, "sim_seed": 7 + e, "success": success,
            "failed": False, "steps": steps, "stage_names": ["a", "b"], "stages_done": [True, success],
            "resamples": 0, "reflections": 0, "discrepancies": disc, "infeasible_steps": 0,
            "above_tau_e_steps": above, "scored_steps": steps, "clamped_steps": 0, "wall_s": 0.5,
            "decision_ms": {"mean": 2.0, "median": 2.0, "p95": 3.0, "n": steps}, "per_step": ps,
            "tau_e": 1.5, "tau_delta": 1.0}


def _config(variants: list[str]) -> dict:
    return {"tasks": TASKS, "variants": variants, "seeds": [1000], "episodes": N, "out": "results/x", "models": "m",
            "disturb": "none", "max_steps": 0, "mode": "in_process", "workers": 1, "expert": False}


def _meta(variants: list[str]) -> dict:
    return {"command": "physreflect eval ...", "config": _config(variants), "checkpoints": {"full": "ab" * 32},
            "machine": {"platform": "test", "cpu_count": 2}, "git": {}, "sessions": [{"wall_s": 3.0, "run": 1}]}


def test_answers_follow_a_clear_improvement() -> None:
    recs = []
    for t in TASKS:
        for e in range(N):
            recs.append(_rec(t, "base", e, success=e < 2, above=8, disc=5))
            recs.append(_rec(t, "no_reflection", e, success=e < 6, above=2, disc=5))
            recs.append(_rec(t, "full", e, success=e < 10, above=2, disc=5))
    res = analyze(recs, _config(["base", "no_reflection", "full"]), n_boot=2000)
    q3 = res["questions"]["q3_combination"][0]["metrics"]["success"]
    assert q3["diff"] == pytest.approx(8 / 12) and q3["verdict"] == "higher" and q3["lo"] > 0
    q1 = res["questions"]["q1_feasibility"][0]["metrics"]["above_tau_e_rate"]
    assert q1["diff"] == pytest.approx(-0.6) and q1["verdict"] == "lower"
    assert res["questions"]["q1_feasibility"][1]["missing"]  # no no_feasibility in this run
    md = render_markdown(res, _meta(["base", "no_reflection", "full"]), [])
    assert "The combination (full vs base) improved average task success." in md
    assert "Feasibility selection (no_reflection vs base) reduced the share" in md
    assert "full vs no_feasibility: not answered" in md
    assert "Caveat" not in md  # base succeeds in 2/12 = 16.7 %, above the floor caveat's 15 %


def test_answers_follow_a_clear_deterioration_and_a_null_result() -> None:
    recs = []
    for t in TASKS:
        for e in range(N):
            recs.append(_rec(t, "base", e, success=e < 10))
            recs.append(_rec(t, "full", e, success=e < 1))
            recs.append(_rec(t, "no_feasibility", e, success=e < 10))  # identical to base
    res = analyze(recs, _config(["base", "no_feasibility", "full"]), n_boot=2000)
    md = render_markdown(res, _meta(["base", "no_feasibility", "full"]), [])
    assert "The combination (full vs base) reduced average task success." in md
    d = res["vs_base"]["no_feasibility"]["average"]
    assert (d["diff"], d["lo"], d["hi"], d["verdict"]) == (0.0, 0.0, 0.0, "not significant")
    # base succeeds in 10/12: no floor caveat; full's 1/12 is what the caveat would be about, but base is the reference
    assert "Caveat" not in md


def test_write_all_files(tmp_path: Path) -> None:
    recs = [_rec(t, v, e, success=(e + len(v)) % 3 == 0) for t in TASKS for v in ("base", "full") for e in range(N)]
    doc = write_all(tmp_path, recs, _meta(["base", "full"]), n_boot=500)
    assert sorted(doc["files"]["csv"]) == ["counts.csv", "questions.csv", "stages.csv", "success.csv", "vs_base.csv",
                                           "vs_full.csv"]
    assert len(doc["files"]["figures"]) == 4
    for name in doc["files"]["figures"]:
        assert (tmp_path / name).stat().st_size > 1000
