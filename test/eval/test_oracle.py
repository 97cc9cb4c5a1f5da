"""The selection study's pieces: outcome scores, the tie rule, the modes, E against labels, snapshots."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.eval.oracle import (
    LabelledState,
    OracleJob,
    Snapshot,
    StudyConfig,
    best_index,
    choose,
    energy_vs_labels,
    label_candidates,
    run_study_episode,
    score_outcomes,
    spearman,
)

ROOT = Path(__file__).resolve().parents[2]


def test_scores_rank_stage_then_speed_then_failure() -> None:
    s = score_outcomes(np.array([1, 1, 0, 0, 0]), np.array([2, 6, -1, -1, -1]), np.zeros(5, bool),
                       np.array([0, 0, 0, 1, 0], bool), np.array([0, 0, 0, 0, 3]), window=8)
    assert s[0] > s[1] > s[2] > s[4] > s[3]
    assert best_index(np.array([0.0, 1.0, 1.0])) == 1, "ties keep the policy's order"
    assert best_index(np.zeros(4)) == 0


def test_modes_choose_as_documented() -> None:
    e = np.array([5.0, 1.0, np.nan, 3.0])
    assert choose("base", e, 2.0, None) == 0
    assert choose("argmin", e, 2.0, None) == 1
    assert choose("rule", e, 4.0, None) == 1, "first candidate in order under tau_E"
    assert choose("rule", e, 0.5, None) == 0, "none passes: the policy's own first"
    assert choose("oracle", e, 0.5, np.array([0.0, 0.0, 0.0, 2.0])) == 3
    with pytest.raises(ValueError, match="unknown mode"):
        choose("psychic", e, 1.0, None)


def test_energy_against_labels() -> None:
    good_low = [LabelledState(np.array([1.0, 2.0, 3.0]), np.zeros(3), np.array([1.0, 0.0, 0.0]), 0)] * 3
    r = energy_vs_labels(good_low)
    assert r["auroc"] == 1.0 and r["informative_states"] == 3 and r["spearman_mean"] > 0.8
    ties = [LabelledState(np.array([1.0, 2.0]), np.zeros(2), np.zeros(2), 0)]
    assert energy_vs_labels(ties)["informative_states"] == 0
    assert spearman(np.array([1.0, 2, 3]), np.array([3.0, 2, 1])) == pytest.approx(-1.0)


def test_study_config_refuses_bad_values() -> None:
    with pytest.raises(ConfigError, match="unknown mode"):
        StudyConfig(("table_busy",), modes=("telepathy",))
    with pytest.raises(ConfigError, match="lookahead"):
        StudyConfig(("table_busy",), lookahead=0)
    jobs = StudyConfig(("table_busy",), episodes=2).jobs()
    assert jobs[0].mode == "oracle" and len(jobs) == 8
    assert OracleJob("table_busy", "base", 1, 0).sim_seed == OracleJob("table_busy", "oracle", 1, 0).sim_seed


def test_snapshot_restores_the_state_and_the_perception_history() -> None:
    from physreflect_ros.sim.env import make_env

    env = make_env("drawer_cycle", 3, None)
    env.reset()
    for _ in range(3):
        env.step(np.array([0.01, 0, 0, 0, 0, 0, 0.0]))
    snap, s0 = Snapshot(env), env.abstract_state()
    after = [env.step(np.array([0.0, 0.01, 0, 0, 0, 0, 0.0])) and env.abstract_state() for _ in range(3)]
    snap.restore(env)
    assert np.array_equal(env.abstract_state(), s0), "velocity comes from the history: it must be restored too"
    again = [env.step(np.array([0.0, 0.01, 0, 0, 0, 0, 0.0])) and env.abstract_state() for _ in range(3)]
    assert all(np.array_equal(a, b) for a, b in zip(after, again, strict=True))


def test_oracle_labels_and_episode_on_the_committed_models() -> None:
    if not (ROOT / "models" / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.factory import load_controller
    from physreflect_ros.sim.env import make_env

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="no_reflection", k=4))
    env = make_env("table_busy", 7, None)
    env.reset()
    ctrl.start_episode(7, env.instruction)
    copies = [make_env("table_busy", 7, None) for _ in range(4)]
    for c in copies:
        c.reset()
    cands = ctrl.sample(env.abstract_state(), ctrl.sample_request(0, 0))

    def label() -> np.ndarray:
        return label_candidates(copies, Snapshot(env), cands, ctrl.policy, env.instruction, execute_steps=1,
                                lookahead=3, temperature=1.0, seed=5, limit=env.max_steps)

    a, b = label(), label()
    assert a.shape == (4,) and np.array_equal(a, b), "labels are a function of the state and the seed"
    same = np.repeat(cands[:1], 4, axis=0)
    s = label_candidates(copies, Snapshot(env), same, ctrl.policy, env.instruction, execute_steps=1, lookahead=3,
                         temperature=1.0, seed=5, limit=env.max_steps)
    assert np.all(s == s[0]), "common random numbers: the same candidate scores the same in every copy"
    assert env.step_count == 0, "labelling must not move the real episode"
    ep = run_study_episode(OracleJob("table_busy", "oracle", 7, 0), ctrl, lookahead=2, max_steps=5)
    assert ep.steps == 5 and len(ep.labelled) == 5 and ep.labelled[0].score.shape == (4,)


def test_labels_round_trip_and_rescore(tmp_path: Path) -> None:
    if not (ROOT / "models" / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.eval.oracle import load_labels, rescore, save_labels
    from physreflect_ros.graph.factory import load_controller

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="no_reflection", k=3))
    ep = run_study_episode(OracleJob("shelf_insert", "oracle", 2, 0), ctrl, lookahead=2, max_steps=3)
    save_labels(tmp_path / "labels" / "x.npz", ep)
    back = load_labels(tmp_path)["shelf_insert"]
    assert len(back) == 3 and np.array_equal(back[0].score, ep.labelled[0].score)
    again = rescore(back, ctrl.scorer)
    assert np.allclose(again[0].energy, ep.labelled[0].energy), "the same scorer gives the same energies"
    with pytest.raises(ConfigError, match="no labels"):
        load_labels(tmp_path / "empty")


def test_a_study_resumes_in_its_folder_and_refuses_other_settings(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    if not (ROOT / "models" / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    import json

    from physreflect_ros.cli.main import main

    out = tmp_path / "study"
    base = ["bench", "selection", "--tasks", "shelf_insert", "--seed", "3", "--modes", "base,oracle", "--lookahead",
            "1", "--max-steps", "2", "--workers", "1", "--models", str(ROOT / "models"), "--out", str(out), "--json"]
    assert main([*base, "--episodes", "1"]) == 0
    first = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(first) == 2 and (out / "labels" / "shelf_insert_3_0.npz").is_file()
    capsys.readouterr()
    # more episodes in the same folder: the two finished ones are kept, only the new ones run
    assert main([*base, "--episodes", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    lines = [json.loads(x) for x in (out / "episodes.jsonl").read_text().splitlines()]
    assert len(lines) == 4 and lines[:2] == first and {r["episode"] for r in lines[2:]} == {1}
    assert summary["config"]["resumed_episodes"] == 2 and summary["tasks"]["all"]["oracle"]["n"] == 2
    assert summary["tasks"]["all"]["energy_vs_labels"]["states"] == 4, "the resumed oracle episode's labels count"
    # a record cut off mid-write by an interruption: dropped, and its episode runs again
    log = out / "episodes.jsonl"
    log.write_text(log.read_text()[:-20])
    assert main([*base, "--episodes", "2"]) == 0
    again = [json.loads(x) for x in log.read_text().splitlines()]
    assert len(again) == 4 and again[:3] == lines[:3] and capsys.readouterr().out
    # other settings in the same folder: refused, nothing written
    assert main([*base[:9], "2", *base[10:], "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "holds a study run with other settings" in err and "lookahead: 1 there, 2 now" in err, err
    assert len((out / "episodes.jsonl").read_text().splitlines()) == 4
