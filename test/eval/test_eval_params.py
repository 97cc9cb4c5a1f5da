"""The in-process eval applies params/<node>.yaml and `--params FILE` as the graph's decision nodes do."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from physreflect_ros.core.controller import ExecutionConfig
from physreflect_ros.eval.errors import EvalConfigError
from physreflect_ros.eval.records import Job
from physreflect_ros.eval.runner import EvalConfig, run_job
from physreflect_ros.graph.params import (
    DECISION_NODES,
    EXECUTION_KEYS,
    ParamsFileError,
    execution_params,
)

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"


def _file(tmp_path: Path, body: dict[str, dict[str, object]], name: str = "mine.yaml") -> Path:
    import yaml

    path = tmp_path / name
    path.write_text(yaml.safe_dump({n: {"ros__parameters": v} for n, v in body.items()}))
    return path


def _all(values: dict[str, object]) -> dict[str, dict[str, object]]:
    return dict.fromkeys(DECISION_NODES, values)


def test_defaults_in_params_equal_the_execution_config_defaults() -> None:
    execution, rest = execution_params()
    defaults = ExecutionConfig()
    assert set(execution) == set(EXECUTION_KEYS)
    for k, v in execution.items():
        assert getattr(defaults, k) == v, f"params/ says {k}={v!r}, ExecutionConfig {getattr(defaults, k)!r}"
    assert rest["reflector"] == "rule"


def test_a_file_overrides_every_decision_node_and_the_wildcard_applies(tmp_path: Path) -> None:
    execution, _ = execution_params([_file(tmp_path, _all({"k": 4, "max_resamples": 0, "fallback": "policy"}))])
    assert (execution["k"], execution["max_resamples"], execution["fallback"]) == (4, 0, "policy")
    # '/**' reaches every node; a node that does not declare a key ignores it (arm_driver has no 'k')
    wild = _file(tmp_path, {"/**": {"temperature": 0.5, "selection": "first_feasible"}}, "wild.yaml")
    execution, _ = execution_params([wild])
    assert execution["temperature"] == 0.5 and execution["selection"] == "first_feasible"


@pytest.mark.parametrize(("body", "match"), [
    ({"policy_sampler": {"k": 4}}, "disagree on 'k'"),
    (_all({"kk": 4}), r"unknown parameter\(s\) \['kk'\]"),
    ({"arm_driver": {"k": 4}}, r"arm_driver: unknown parameter\(s\) \['k'\]"),
    ({"/**": {"nobody_declares_me": 1}}, "declared by no node"),
    (_all({"k": 0}), r"'k' must be in \[1, 1024\]"),
    (_all({"temperature": 2}), "'temperature' must be of type float"),
    (_all({"fallback": "pray"}), "'fallback' must be one of"),
])
def test_bad_files_are_refused_by_name(tmp_path: Path, body: dict, match: str) -> None:
    with pytest.raises(ParamsFileError, match=match):
        execution_params([_file(tmp_path, body)])


def test_malformed_and_missing_files_are_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("policy_sampler: [1, 2\n")
    with pytest.raises(ParamsFileError, match="not valid YAML"):
        execution_params([bad])
    bad.write_text("policy_sampler:\n  k: 4\n")
    with pytest.raises(ParamsFileError, match="ros__parameters"):
        execution_params([bad])
    with pytest.raises(ParamsFileError, match="cannot read"):
        execution_params([tmp_path / "absent.yaml"])
    with pytest.raises(EvalConfigError, match=r"absent\.yaml"):
        EvalConfig(params_files=(tmp_path / "absent.yaml",))


def test_a_server_backend_is_refused_in_process(tmp_path: Path) -> None:
    f = _file(tmp_path, {"policy_sampler": {"policy_backend": "openvla"}})
    with pytest.raises(EvalConfigError, match="--graph"):
        EvalConfig(params_files=(f,))
    assert EvalConfig(params_files=(f,), mode="graph").execution["k"] == 16


def test_a_params_file_changes_the_in_process_decisions(tmp_path: Path) -> None:
    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    f = _file(tmp_path, _all({"max_resamples": 0, "k": 4}))
    default = EvalConfig(models=MODELS, max_steps=12, out=tmp_path / "a")
    mine = dataclasses.replace(default, params_files=(f,), out=tmp_path / "b")
    assert mine.to_dict()["execution"]["k"] == 4 and mine.to_dict()["params_files"] == [str(f)]
    job = Job("drawer_cycle", "full", 3, 0)
    a, b = run_job(job, default.to_dict()), run_job(job, mine.to_dict())
    assert max(b["per_step"]["attempts"]) == 1, "max_resamples 0 allows one attempt per step"
    assert a["per_step"] != b["per_step"], "K=4 and no resampling must change the decisions"


def test_camera_track_bounds_come_from_perception_state_params_in_process_too(tmp_path: Path) -> None:
    from physreflect_ros.graph.params import camera_track_params
    from physreflect_ros.sim.env import make_env

    assert camera_track_params() == {"occluded_max_s": 30.0, "held_max_s": 10.0}  # params/perception_state.yaml
    f = _file(tmp_path, {"perception_state": {"occluded_max_s": 5.0}})
    cfg = EvalConfig(params_files=(f,), perception="camera", out=tmp_path / "c")
    assert cfg.camera == {"occluded_max_s": 5.0, "held_max_s": 10.0} and cfg.to_dict()["camera"] == cfg.camera
    assert EvalConfig(params_files=(f,), out=tmp_path / "p").camera == {}  # privileged: no camera
    env = make_env("shelf_insert", 1, perception="camera", camera_track=cfg.camera)
    assert env.camera_perception is not None and env.camera_perception.tracker.occluded_max_s == 5.0
    env.close()
    bad = _file(tmp_path, {"perception_state": {"held_max_s": -1.0}}, "bad.yaml")
    with pytest.raises(EvalConfigError, match="'held_max_s' must be a number in"):
        EvalConfig(params_files=(bad,), perception="camera", out=tmp_path / "b")
    with pytest.raises(EvalConfigError, match="perception must be privileged or camera"):
        EvalConfig(perception="lidar", out=tmp_path / "x")
