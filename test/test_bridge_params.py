"""trajectory_bridge parameters (not in the default graph, so checked here): params file in sync with
the declarations, a bad value stops the node naming it, and graph_specs' bridge modes."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.graph.specs import graph_specs
from physreflect_ros.nodes.registry import node_params, params_yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("node", ["trajectory_bridge", "arm_driver"])
def test_params_file_matches_the_declarations(node: str) -> None:
    assert (ROOT / "params" / f"{node}.yaml").read_text() == params_yaml(node), f"params/{node}.yaml is out of date"


def test_every_bridge_parameter_is_described_and_in_range() -> None:
    for p in node_params("trajectory_bridge"):
        assert p.description, p.name
        if p.low is not None:
            assert p.high is not None and p.low <= p.default <= p.high, p.name
        if p.choices is not None:
            assert p.default in p.choices, p.name


@pytest.mark.parametrize(("override", "needle"), [
    ("command_mode:=velocity", "command_mode"),
    ("joint_names:=[a,b]", "joint_names"),
    ("workspace_x_min_m:=0.9", "workspace"),
])
def test_bad_bridge_parameter_exits_2_naming_it(override: str, needle: str, ros_environ: dict[str, str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "physreflect_ros.nodes.trajectory_bridge", "--ros-args", "-p", override],
        env=ros_environ, capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert needle in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]


def test_graph_specs_bridge_modes() -> None:
    native = [s.name for s in graph_specs(record=False)]
    assert "trajectory_bridge" not in native
    sim = {s.name: s for s in graph_specs(task="lid_open", record=False, bridge="sim")}
    assert sim["arm_driver"].parameters == {"task": "lid_open", "interface": "trajectory", "variant": "full"}
    assert sim["trajectory_bridge"].parameters == {"episode_manager": "external", "variant": "full"}
    assert [s.name for s in graph_specs(record=False, bridge=True)] == list(sim)
    robot = {s.name: s for s in graph_specs(task="lid_open", record=False, bridge="robot")}
    assert "arm_driver" not in robot and robot["trajectory_bridge"].parameters == {
        "episode_manager": "bridge", "task": "lid_open", "variant": "full"}
    assert robot["trajectory_bridge"].params_files == [ROOT / "params" / "trajectory_bridge.yaml"]
    with pytest.raises(ValueError, match="bridge"):
        graph_specs(bridge="hardware")
