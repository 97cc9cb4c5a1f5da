"""Phase II from the command line: collect-failures -> replay -> train phase2 -> LearnedReflector in the loop.

A tiny end-to-end run on the committed models (one task, two short disturbed episodes, a handful of
corrections, a few epochs), then the learned reflector through load_controller, the decision nodes'
parameters and `train phase2-eval`; plus --help and bad arguments of the new commands.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
TASK = "drawer_cycle"


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    root = tmp_path_factory.mktemp("phase2")
    # strong: with tau_delta fitted to the policy's clean successful runs, mild noise alone flags too
    # few of 30 steps to train on (1); strong's pushes and slips flag 8 of 30
    assert main(["collect-failures", "--task", TASK, "--episodes", "2", "--disturb", "strong", "--max-steps", "20",
                 "--models", str(MODELS), "--out", str(root / "bags"), "--no-progress"]) == 0
    assert main(["replay", str(root / "bags"), "--out", str(root / "d_fail"), "--flagged", "--no-progress"]) == 0
    assert main(["train", "phase2", "--d-fail", str(root / "d_fail"), "--models", str(MODELS), "--out",
                 str(root / "reflector"), "--corrections", "4", "--attempts", "1", "--max-rollouts", "2",
                 "--continue-steps", "2", "--epochs", "3", "--holdout", "0.5", "--no-progress"]) == 0
    return root


def test_collected_bags_name_their_variant_and_disturbance_level(pipeline: Path) -> None:
    from physreflect_ros.bag.reader import read_metadata

    meta = read_metadata(pipeline / "bags" / TASK)
    assert meta is not None
    info = json.loads(meta["custom_data"]["physreflect.collect"])
    assert info["variant"] == "no_reflection" and info["disturbances"] == "strong"
    summary = json.loads((pipeline / "bags" / "collect_failures.json").read_text())
    assert summary["tasks"][TASK]["episodes"] == 2


def test_d_fail_keeps_states_layout_and_next_states(pipeline: Path) -> None:
    from physreflect_ros.core.phase2 import load_d_fail
    from physreflect_ros.sim.perception import STATE_SPEC

    d = load_d_fail(pipeline / "d_fail")
    n = len(d["s_t"])
    assert n >= 10 and len(d["sim_state"]) == n and all(s.size > 5 for s in d["sim_state"])
    assert set(d["layout_digest"].tolist()) == {STATE_SPEC.digest}
    assert np.all(np.isfinite(d["s_next"]))


def test_flagged_replay_takes_exactly_the_recorded_discrepancy_verdicts(pipeline: Path) -> None:
    from rosbags.rosbag2 import Reader

    from physreflect_ros.bag.typestore import typestore

    store = typestore()
    flagged, above_global = set(), set()
    with Reader(pipeline / "bags" / TASK) as r:  # rosbags' own reader, not ours
        conns = [c for c in r.connections if c.msgtype == "physreflect_msgs/msg/Transition"]
        for _c, _t, raw in r.messages(connections=conns):
            m = store.deserialize_cdr(raw, "physreflect_msgs/msg/Transition")
            if m.discrepancy:
                flagged.add((m.episode_id, m.step_id))
            if m.delta_norm > m.tau_delta:
                above_global.add((m.episode_id, m.step_id))
    rows = [json.loads(line) for line in (pipeline / "d_fail" / "index.jsonl").read_text().splitlines()]
    assert {(r["episode_id"], r["step_id"]) for r in rows} == flagged
    assert above_global <= flagged  # the global test is one of the parts of the verdict


def test_train_phase2_writes_models_metrics_and_d_ref(pipeline: Path) -> None:
    out = pipeline / "reflector"
    for name in ("reflector.pt", "metrics.json", "loss_curves.png", "d_ref.npz", "d_ref_report.json"):
        assert (out / name).is_file(), name
    final = json.loads((out / "metrics.json").read_text())["final"]
    rep = json.loads((out / "d_ref_report.json").read_text())
    assert rep["attempted"] == 4 and rep["replay_error_max"] == 0.0  # every restored step replayed exactly
    assert final["d_ref"]["resolved"] == rep["resolved"] == final["policy"]["d_ref_size"]
    assert (out / "policy.pt").is_file() == final["policy"]["fine_tuned"]
    h = final["reflector_heldout_vs_physics"]
    assert h["n"] == final["heldout_size"] > 0 and 0.0 <= h["accuracy"] <= 1.0


def test_reusing_d_ref_and_refusing_another_layout(pipeline: Path, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    assert main(["train", "phase2", "--d-fail", str(pipeline / "d_fail"), "--models", str(MODELS), "--out",
                 str(tmp_path / "again"), "--d-ref", str(pipeline / "reflector" / "d_ref.npz"), "--epochs", "1",
                 "--holdout", "0.5", "--no-progress"]) == 0
    assert "corrections from" in capsys.readouterr().out
    bad = tmp_path / "d_fail"
    shutil.copytree(pipeline / "d_fail", bad)
    for shard in bad.glob("part_*.npz"):
        with np.load(shard) as z:
            parts = dict(z)
        parts["layout_digest"] = np.full(len(parts["s_t"]), "ffffffffffffffff")
        np.savez(shard, **parts)
    assert main(["train", "phase2", "--d-fail", str(bad), "--models", str(MODELS), "--out", str(tmp_path / "x"),
                 "--corrections", "0", "--no-progress"]) == 1
    assert "refusing" in capsys.readouterr().err


def test_learned_reflector_through_load_controller_and_the_runner(pipeline: Path) -> None:
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.core.guidance import TOKENS
    from physreflect_ros.core.phase2 import LearnedReflector
    from physreflect_ros.core.reflection import RuleReflector
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_controller

    out = pipeline / "reflector"
    ctrl = load_controller(MODELS, ExecutionConfig(variant="full"), reflector_path=out)
    assert isinstance(ctrl.reflector, LearnedReflector)
    if (out / "policy.pt").is_file():
        from physreflect_ros.core.phase2_training import load_guided_policy

        assert type(ctrl.policy) is type(load_guided_policy(out / "policy.pt", ctrl.spec))
    recs: list[dict] = []
    res = run_episode(TASK, 3, controller=ctrl, disturbances="strong", max_steps=20,
                      sink=lambda _t, _ty, p, _s: recs.append(p))
    assert res.reflections > 0, "no discrepancy fired in 20 disturbed steps"
    assert {r["new_guidance_token"] for r in recs if r["reflection_triggered"]} <= set(TOKENS)
    # the -R ablation ignores the reflector but runs the same policy (a Phase II one too); the rule
    # reflector by default
    plain = load_controller(MODELS, ExecutionConfig(variant="no_reflection"), reflector_path=out)
    assert plain.reflector is None and type(plain.policy) is type(ctrl.policy)
    assert isinstance(load_controller(MODELS, ExecutionConfig(variant="full")).reflector, RuleReflector)


def test_decision_node_parameters_select_the_learned_reflector(pipeline: Path) -> None:
    from physreflect_ros.core.phase2 import LearnedReflector
    from physreflect_ros.core.reflection import RuleReflector
    from physreflect_ros.nodes.decision_params import DECISION_PARAMS, build_controller

    params = {p.name: p.default for p in DECISION_PARAMS}
    params["models_dir"] = str(MODELS)
    assert isinstance(build_controller(params).reflector, RuleReflector)
    params.update(reflector="learned", reflector_path=str(pipeline / "reflector"))
    assert isinstance(build_controller(params).reflector, LearnedReflector)


def test_phase2_eval_reports_both_recovery_rates_and_refuses_another_reflector(
        pipeline: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "p2eval"
    argv = ["train", "phase2-eval", "--models", str(MODELS), "--reflector", str(pipeline / "reflector"), "--tasks",
            TASK, "--episodes", "1", "--max-steps", "6", "--disturb", "mild", "--bootstrap", "200", "--out", str(out),
            "--no-progress"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    assert "reflection-guided resampling" in text and "simple resampling" in text
    doc = json.loads((out / "phase2_eval.json").read_text())
    for v in ("full", "no_reflection"):
        s = doc["variants"][v]
        assert s["episodes"] == 1 and s["discrepancy_events"] >= s["recovered_events"] >= 0
    records = [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert {r["variant"] for r in records} == {"full", "no_reflection"}
    assert json.loads((out / "config.json").read_text())["fingerprint"]["reflector"] == str(pipeline / "reflector")
    # the same folder with the rule reflector would mix two different 'full' rows: refused
    assert main(["eval", "--tasks", TASK, "--variants", "full", "--episodes", "1", "--seeds", "1000", "--max-steps",
                 "6", "--disturb", "mild", "--no-expert", "--models", str(MODELS), "--out", str(out),
                 "--no-progress"]) == 2
    assert "reflector" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [
    ["collect-failures", "--help"], ["train", "phase2", "--help"], ["train", "phase2-eval", "--help"],
])
def test_help(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0
    assert "usage:" in capsys.readouterr().out


def test_eval_help_lists_the_reflector_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["eval", "--help"])
    assert "--reflector" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "needle"), [
    (["collect-failures", "--task", "no_such_task", "--out", "{tmp}/b"], "unknown task"),
    (["collect-failures", "--episodes", "0", "--out", "{tmp}/b"], "--episodes"),
    (["collect-failures", "--models", "{tmp}/nothing", "--out", "{tmp}/b"], "no checkpoint"),
    (["train", "phase2", "--d-fail", "{tmp}", "--epochs", "0"], "--epochs"),
    (["train", "phase2", "--d-fail", "{tmp}", "--holdout", "1.5"], "--holdout"),
    (["train", "phase2-eval", "--reflector", "{tmp}/none", "--out", "{tmp}/e"], "reflector.pt"),
    (["replay", "{tmp}", "--out", "{tmp}/d", "--flagged", "--tau-delta", "1"], "--flagged"),
])
def test_bad_arguments_exit_2_naming_the_problem(argv: list[str], needle: str, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main([a.replace("{tmp}", str(tmp_path)) for a in argv]) == 2
    assert needle in capsys.readouterr().err


def test_bad_disturbance_level_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["collect-failures", "--disturb", "hurricane"])
    assert exc.value.code == 2 and "hurricane" in capsys.readouterr().err


def test_missing_d_fail_is_an_error_not_a_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    assert main(["train", "phase2", "--d-fail", str(tmp_path), "--models", str(MODELS), "--out",
                 str(tmp_path / "o"), "--no-progress"]) == 1
    assert "no D_fail shards" in capsys.readouterr().err
