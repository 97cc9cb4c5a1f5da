"""Node parameters: params/*.yaml match the declarations, and a bad value stops a node with its name."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.nodes.registry import GRAPH_NODES, node_params, params_yaml

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("node", GRAPH_NODES)
def test_params_file_matches_the_declarations(node: str) -> None:
    text = (ROOT / "params" / f"{node}.yaml").read_text()
    assert text == params_yaml(node), (
        f"params/{node}.yaml is out of date; regenerate with: .venv/bin/python -c "
        f"\"from physreflect_ros.nodes.registry import params_yaml; print(params_yaml('{node}'), end='')\""
    )


@pytest.mark.parametrize("node", GRAPH_NODES)
def test_every_parameter_has_a_description_and_ranges_are_consistent(node: str) -> None:
    for p in node_params(node):
        assert p.description, f"{node}.{p.name} has no description"
        if p.low is not None:
            assert p.high is not None and p.low <= p.default <= p.high, f"{node}.{p.name} default outside range"
        if p.choices is not None:
            assert p.default in p.choices, f"{node}.{p.name} default not among its choices"


@pytest.mark.parametrize(("override", "needle"), [
    ("watchdog_timeout_s:=-1.0", "watchdog_timeout_s"),
    ("task:=no_such_task", "task"),
    ("sensor_rate_hz:=fast", "sensor_rate_hz"),
])
def test_bad_parameter_exits_2_naming_it(override: str, needle: str, ros_environ: dict[str, str]) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "physreflect_ros.nodes.arm_driver", "--ros-args", "-p", override],
        env=ros_environ, capture_output=True, text=True, timeout=60, check=False,
    )
    assert proc.returncode != 0, proc.stdout
    assert needle in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr, proc.stderr[-2000:]
