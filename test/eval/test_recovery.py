"""The recovery study's pieces: the takeover in run_episode, the study's config, its summary and command."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.eval.recovery import RecoveryConfig, summarize
from physreflect_ros.graph.episode import Takeover, run_episode

ROOT = Path(__file__).resolve().parents[2]
needs_models = pytest.mark.skipif(not (ROOT / "models" / "full" / "checkpoint.pt").is_file(),
                                  reason="the committed models are missing")


def test_takeover_and_config_refuse_bad_values() -> None:
    with pytest.raises(ValueError, match="trigger"):
        Takeover("telepathy", 10)
    with pytest.raises(ValueError, match="steps"):
        Takeover("push", 0)
    with pytest.raises(ConfigError, match="re-planning expert"):
        RecoveryConfig(("table_busy",))
    with pytest.raises(ConfigError, match="unknown mode"):
        RecoveryConfig(("drawer_cycle",), modes=("psychic",))
    jobs = RecoveryConfig(("drawer_cycle", "lid_open"), episodes=3).jobs()
    assert len(jobs) == 24 and len({j.sim_seed for j in jobs}) == 6, "every mode runs the same 6 scenes"


def _push_episode(ctrl, takeover: Takeover | None, seed: int):
    return run_episode("drawer_cycle", seed, controller=ctrl, disturbances="push", max_steps=80,
                       record_sim_state=False, takeover=takeover)


@needs_models
def test_the_expert_takes_over_after_each_push_and_hands_back() -> None:
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.factory import load_controller

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="base", k=2))
    # the first scene (of a few) with a push in its first 80 steps
    for seed in range(20):
        plain = _push_episode(ctrl, None, seed)
        pushes = [e["step"] for e in plain.events if e.get("kind") == "push"]
        if pushes and pushes[0] < 60:
            break
    else:
        pytest.fail("no push in the first 60 steps of 20 scenes")
    assert plain.takeovers == 0 and plain.expert_steps == 0
    res = _push_episode(ctrl, Takeover("push", 7), seed)
    assert res.takeovers >= 1 and 0 < res.expert_steps <= 7 * res.takeovers
    assert res.expert_steps < res.steps, "the policy acts again after the takeover"
    # same scene and same pushes up to the first takeover: the episodes differ only after it
    first = next(e for e in res.events if e.get("kind") == "push")
    assert first["step"] == pushes[0]
    with pytest.raises(ValueError, match="re-planning expert"):
        run_episode("table_busy", 0, controller=ctrl, max_steps=3, takeover=Takeover("push", 5))
    with pytest.raises(ValueError, match="policy episode"):
        run_episode("drawer_cycle", 0, source="expert", max_steps=3, takeover=Takeover("push", 5))


def test_summary_pairs_scenes_and_reports_the_headroom_realized() -> None:
    def rec(mode: str, ep: int, ok: bool, takeovers: int = 0) -> dict:
        return {"task": "lid_open", "mode": mode, "episode": ep, "success": ok, "steps": 100, "takeovers": takeovers,
                "expert_steps": 10 * takeovers, "pushes": 2}

    records = ([rec("base", e, e < 2) for e in range(10)] + [rec("push", e, e < 6, 2) for e in range(10)]
               + [rec("flag", e, e < 4, 1) for e in range(10)])
    s = summarize(records, ["lid_open"], ["base", "push", "flag"])
    row = s["tasks"]["lid_open"]
    assert row["base"]["success"] == 0.2 and row["push"]["success"] == 0.6
    assert row["push"]["vs_base"]["diff"] == pytest.approx(0.4) and row["push"]["vs_base"]["n_pairs"] == 10
    assert row["flag"]["headroom_realized"] == pytest.approx(0.5)
    assert row["push"]["expert_step_share"] == pytest.approx(0.2)
    assert s["tasks"]["all"]["push"]["n"] == 10


@needs_models
def test_bench_recovery_command_writes_its_episodes(tmp_path: Path, capsys) -> None:
    from physreflect_ros.cli.main import main

    out = tmp_path / "rec"
    assert main(["bench", "recovery", "--tasks", "lid_open", "--episodes", "1", "--max-steps", "20",
                 "--workers", "1", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert set(summary["tasks"]["lid_open"]) >= {"base", "push", "flag", "expert"}
    lines = (out / "episodes.jsonl").read_text().splitlines()
    assert len(lines) == 4 and {json.loads(x)["mode"] for x in lines} == {"base", "push", "flag", "expert"}
    assert np.isfinite(summary["config"]["wall_s"])
    assert main(["bench", "recovery", "--tasks", "shelf_insert"]) == 2
