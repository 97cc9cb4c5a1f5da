"""`physreflect eval --graph`: one tiny evaluation through the node graph over DDS equals the in-process one,
with a `--params` file that changes the decisions applied the same way in both modes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.eval.records import Job, read_episodes
from physreflect_ros.eval.runner import run_job
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"
MAX_STEPS = 10


def test_graph_eval_writes_the_same_records_as_in_process(tmp_path: Path, ros_environ: dict[str, str]) -> None:
    if not (MODELS / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models/full checkpoint is missing")
    out = tmp_path / "graph"
    # K, the resampling bound, the rule and the fallback: what a user tries in one mode and runs in the other
    params = tmp_path / "mine.yaml"
    params.write_text("".join(f"{n}:\n  ros__parameters:\n    k: 6\n    max_resamples: 1\n"
                              f"    selection: first_feasible\n    fallback: policy\n"
                              for n in ("policy_sampler", "feasibility_scorer", "reflector")))
    env = {**ros_environ, "ROS_DOMAIN_ID": str(pick_domain_id(os.getpid() + 17 * 11))}
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run(
        [str(exe), "eval", "--graph", "--tasks", "drawer_cycle", "--variants", "full", "--episodes", "1",
         "--seeds", "3", "--max-steps", str(MAX_STEPS), "--no-expert", "--no-progress", "--no-plots",
         "--models", str(MODELS), "--out", str(out), "--params", str(params), "--json"],
        env=env, capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, f"eval --graph exited {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}"
    assert json.loads(proc.stdout)["timing"]["full"]["episodes"] == 1
    recs = read_episodes(out / "episodes.jsonl").records
    assert len(recs) == 1, recs
    g = recs[0]
    assert g["mode"] == "graph" and g["steps"] == MAX_STEPS and g["decision_ms"] is None
    assert g["step_period_ms"]["n"] == MAX_STEPS - 1
    cfg = json.loads((out / "config.json").read_text())["last_config"]
    assert cfg["execution"]["k"] == 6 and cfg["execution"]["fallback"] == "policy", cfg["execution"]
    ref = run_job(Job("drawer_cycle", "full", 3, 0), cfg)
    for key in ("sim_seed", "success", "steps", "stages_done", "resamples", "reflections", "discrepancies",
                "clamped_steps", "above_tau_e_steps", "instruction"):
        assert g[key] == ref[key], f"{key}: graph {g[key]!r}, in-process {ref[key]!r}"
    for key, values in ref["per_step"].items():
        if key in ("energy", "delta_norm"):  # float32 on the wire, float64 in-process
            assert g["per_step"][key] == pytest.approx(values, rel=1e-5), key
        else:
            assert g["per_step"][key] == values, key
