"""The process launcher without ROS: death reports, stop/restart/ignore policies, clean stop."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from physreflect_ros.graph.launcher import Launcher, LaunchError, NodeSpec

DYING = """
import sys, time
print("starting", flush=True)
time.sleep(0.3)
print("about to fail: simulated fault", flush=True)
sys.exit(3)
"""
LIVING = """
import signal, sys, time
signal.signal(signal.SIGINT, lambda *a: sys.exit(0))
print("up", flush=True)
while True:
    time.sleep(0.05)
"""


def _launcher(tmp_path: Path, on_death: str, max_restarts: int = 2) -> Launcher:
    (tmp_path / "dying_node.py").write_text(DYING)
    (tmp_path / "living_node.py").write_text(LIVING)
    specs = [NodeSpec("living", "living_node"), NodeSpec("dying", "dying_node")]
    launcher = Launcher(specs, log_dir=tmp_path / "logs", domain_id=42, on_death=on_death,
                        max_restarts=max_restarts, echo=lambda _m: None)
    launcher.env["PYTHONPATH"] = str(tmp_path)
    return launcher


def _poll_for(launcher: Launcher, seconds: float) -> bool:
    end = time.monotonic() + seconds
    ok = True
    while time.monotonic() < end and ok:
        ok = launcher.poll()
        time.sleep(0.05)
    return ok


def test_death_is_reported_with_exit_code_and_last_lines_and_stops(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path, "stop")
    launcher.start()
    try:
        assert _poll_for(launcher, 5.0) is False
    finally:
        codes = launcher.stop()
    assert len(launcher.deaths) == 1
    report = launcher.deaths[0]
    assert "dying" in report and "exit code 3" in report and "simulated fault" in report
    assert codes["living"] == 0  # stopped cleanly by SIGINT
    assert launcher.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
    assert "about to fail" in (tmp_path / "logs" / "dying.log").read_text()


def test_restart_policy_restarts_a_bounded_number_of_times(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path, "restart", max_restarts=2)
    launcher.start()
    try:
        keep = _poll_for(launcher, 6.0)
    finally:
        launcher.stop()
    dying = next(n for n in launcher.nodes if n.spec.name == "dying")
    assert dying.restarts == 2
    assert len(launcher.deaths) == 3  # first run + two restarts
    assert keep is False  # a required node that keeps dying stops the graph after the restarts


def test_ignore_policy_keeps_the_graph_running(tmp_path: Path) -> None:
    launcher = _launcher(tmp_path, "ignore")
    launcher.start()
    try:
        assert _poll_for(launcher, 2.0) is True
        assert launcher.nodes[0].alive
    finally:
        launcher.stop()


def test_bad_policy_and_duplicate_names_are_refused(tmp_path: Path) -> None:
    with pytest.raises(LaunchError, match="on_death"):
        Launcher([NodeSpec("a", "m")], log_dir=tmp_path, on_death="explode")
    with pytest.raises(LaunchError, match="unique"):
        Launcher([NodeSpec("a", "m"), NodeSpec("a", "m")], log_dir=tmp_path)


def test_the_driver_is_told_which_variant_the_decision_nodes_run(tmp_path: Path) -> None:
    from physreflect_ros.graph.specs import graph_specs

    def shown(**kw: Any) -> dict[str, str]:
        return {s.name: str(s.parameters.get("variant", "")) for s in graph_specs(bag_path=tmp_path / "b", **kw)
                if s.name in ("arm_driver", "trajectory_bridge", "policy_sampler")}

    assert shown(variant="no_reflection") == {"arm_driver": "no_reflection", "policy_sampler": "no_reflection"}
    # not given: what params/policy_sampler.yaml (then --params files) makes the decision nodes run
    assert shown()["arm_driver"] == "full"
    mine = tmp_path / "mine.yaml"
    mine.write_text("policy_sampler:\n  ros__parameters:\n    variant: base\n")
    assert shown(extra_params_files=[mine], bridge="sim")["trajectory_bridge"] == "base"
