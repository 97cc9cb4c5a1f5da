"""A camera nobody can render is refused at start-up, by name, instead of a sampler waiting for frames."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from physreflect_ros.graph.launcher import Launcher
from physreflect_ros.graph.specs import graph_specs

CHECK = "from physreflect_ros.graph.readiness import camera_problem; print(repr(camera_problem('table_busy', 32)))"


def _check(gl: str) -> str:
    env = {**os.environ, "MUJOCO_GL": gl}
    out = subprocess.run([sys.executable, "-c", CHECK], check=False, env=env, capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return eval(out.stdout.strip().splitlines()[-1])  # our own repr


def test_egl_renders_headless() -> None:
    assert _check("egl") == ""


@pytest.mark.parametrize("gl", ["osmesa", "glfw"])
def test_a_backend_that_cannot_render_here_is_named_with_the_fix(gl: str) -> None:
    why = _check(gl)
    assert f"MUJOCO_GL={gl}" in why and "MUJOCO_GL=egl" in why and "camera_rate_hz 0" in why, why


def test_graph_nodes_get_egl_unless_the_user_chose(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    specs = graph_specs(task="table_busy", variant="full", models_dir="models", bag_path=tmp_path / "bag")
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    assert Launcher(specs, log_dir=tmp_path / "logs").env["MUJOCO_GL"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert Launcher(specs, log_dir=tmp_path / "logs").env["MUJOCO_GL"] == "osmesa"
