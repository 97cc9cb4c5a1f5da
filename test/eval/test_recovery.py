"""The recovery study's pieces: the takeover in run_episode, the study's config, its summary and command."""

from __future__ import annotations

import itertools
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


@needs_models
def test_a_recorded_takeover_keeps_the_token_states_and_the_experts_actions() -> None:
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.core.guidance import TOKENS
    from physreflect_ros.graph.factory import load_controller

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="full", k=2, max_resamples=0))
    for seed in range(20):
        res = _push_episode(ctrl, Takeover("flag", 9, record=True), seed)
        if res.takeover_log:
            break
    else:
        pytest.fail("no flag in the first 80 steps of 20 push scenes")
    assert len(res.takeover_log) == res.takeovers
    total = 0
    for w in res.takeover_log:
        assert w["token"] in TOKENS, "the full variant's reflector names a token at every flag"
        assert len(w["states"]) == len(w["commanded"]) <= 9
        assert w["a_fail"].shape == (7,) and w["delta"].shape == w["states"][0].shape
        total += len(w["states"])
    assert total == res.expert_steps
    assert res.takeover_log[0]["start"] >= 1


@needs_models
def test_collected_corrections_are_the_experts_next_actions_in_each_window(tmp_path: Path) -> None:
    from physreflect_ros.core.guidance import lookup
    from physreflect_ros.eval.recovery import CorrectionsConfig, RecoveryJob, collect_job, window_steps

    cfg = CorrectionsConfig(("drawer_cycle",), (0,), 1, horizon=8, max_steps=120,
                            models=str(ROOT / "models"), reflector=None, execution=(("k", 2),))
    out = None
    for ep in range(10):
        out = collect_job(RecoveryJob("drawer_cycle", "collect", 0, ep), cfg)
        if out["rows"]:
            break
    assert out is not None and out["rows"], "no flag in 10 push scenes"
    rows = out["rows"]
    starts = sorted({r["step"] - j for r in rows for j in range(window_steps(r["token"], 0)) if r["step"] - j >= 0})
    assert starts
    for r in rows:
        assert r["a_succ"].shape == (8, 7) and r["s_t"].shape == (49,)
        assert window_steps(r["token"], 0) == lookup(r["token"]).active_steps
    # consecutive rows of one window: the label of the second is the first's shifted by one step
    pairs = [(a, b) for a, b in itertools.pairwise(rows) if b["step"] == a["step"] + 1]
    assert pairs
    a, b = pairs[0]
    np.testing.assert_array_equal(a["a_succ"][1:], b["a_succ"][:-1])
    assert out["keep"] and all(k.shape == (49,) for k in out["keep"])
    assert window_steps("regrasp", 3) == 3
    with pytest.raises(ConfigError, match="re-planning expert"):
        CorrectionsConfig(("shelf_insert",))
    with pytest.raises(ConfigError, match="keep_every"):
        CorrectionsConfig(("lid_open",), keep_every=0)


@needs_models
def test_train_recovery_refuses_what_it_cannot_do(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from physreflect_ros.cli.main import main

    models = str(ROOT / "models")
    assert main(["train", "recovery", "--models", models, "--reflector", str(tmp_path / "none"),
                 "--out", str(tmp_path / "o")]) == 2
    assert "no learned reflector" in capsys.readouterr().err
    refl = ROOT / "models" / "reflector"
    assert main(["train", "recovery", "--models", models, "--reflector", str(refl), "--out", str(refl)]) == 2
    assert "reflector's own folder" in capsys.readouterr().err
    assert main(["train", "recovery", "--models", models, "--reflector", str(refl), "--tasks", "table_busy",
                 "--out", str(tmp_path / "o")]) == 2
    assert "re-planning expert" in capsys.readouterr().err
    assert main(["train", "recovery", "--models", models, "--reflector", str(refl), "--seeds", "zero",
                 "--out", str(tmp_path / "o")]) == 2
    assert "--seeds must be" in capsys.readouterr().err
    assert not (tmp_path / "o").exists(), "nothing is written when the command refuses"


@needs_models
def test_train_recovery_end_to_end_on_two_episodes(tmp_path: Path) -> None:
    from physreflect_ros.cli.main import main
    from physreflect_ros.core.corrective import DRef
    from physreflect_ros.sim.perception import STATE_SPEC

    out = tmp_path / "rec"
    rc = main(["train", "recovery", "--models", str(ROOT / "models"), "--reflector", str(ROOT / "models" / "reflector"),
               "--tasks", "drawer_cycle", "--episodes", "2", "--max-steps", "120", "--epochs", "2",
               "--params", str(_k2(tmp_path)), "--out", str(out)])
    assert rc == 0
    for name in ("reflector.pt", "d_ref.npz", "keep_states.npz", "episodes.jsonl", "metrics.json", "loss_curves.png"):
        assert (out / name).is_file(), name
    d_ref = DRef.load_npz(out / "d_ref.npz", STATE_SPEC)
    m = json.loads((out / "metrics.json").read_text())["final"]
    assert m["policy"]["d_ref_size"] == len(d_ref) > 0 and d_ref.a_succ.shape[1:] == (8, 7)
    assert m["collection"]["episodes"] == 2 and m["collection"]["rows"] == len(d_ref)
    assert (out / "reflector.pt").read_bytes() == (ROOT / "models" / "reflector" / "reflector.pt").read_bytes()
    assert (out / "policy.pt").is_file() == m["policy"]["fine_tuned"]


def _k2(tmp_path: Path) -> Path:
    p = tmp_path / "k2.yaml"
    p.write_text("".join(f"{node}:\n  ros__parameters:\n    k: 2\n    max_resamples: 0\n"
                         for node in ("policy_sampler", "feasibility_scorer", "reflector")))
    return p
