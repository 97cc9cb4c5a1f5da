"""`physreflect sim` subcommands: help, JSON report schema, render, bench."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from physreflect_ros.cli.main import build_parser, main

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("sub", ["expert", "render", "bench"])
def test_help(sub: str, capsys: pytest.CaptureFixture[str]) -> None:
    """Each sim subcommand has --help."""
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["sim", sub, "--help"])
    assert exc.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_cli_sim_does_not_import_mujoco_at_top() -> None:
    """Registering the sim command must not import mujoco (keeps `physreflect --help` fast)."""
    code = (
        "import sys; from physreflect_ros.cli.main import build_parser; build_parser(); print('mujoco' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def test_expert_json(capsys: pytest.CaptureFixture[str]) -> None:
    """--json prints the documented schema."""
    assert main(["sim", "expert", "--task", "part_assembly", "--episodes", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    r = rep["tasks"]["part_assembly"]
    assert r["episodes"] == 1 and r["success_rate"] == 1.0
    assert set(r["stage_success"]) == {"grasp_peg", "align", "insert", "press_fit", "release"}


def test_render_png(tmp_path: Path) -> None:
    """render writes a PNG (skipped where no offscreen GL is available)."""
    # MUJOCO_GL is read when mujoco is first imported, so render in a fresh process
    out = tmp_path / "scene.png"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [
        sys.executable,
        "-m",
        "physreflect_ros.cli.main",
        "sim",
        "render",
        "--task",
        "shelf_insert",
        "--out",
        str(out),
        "--width",
        "160",
        "--height",
        "120",
    ]
    proc = subprocess.run(cmd, check=False, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    if proc.returncode != 0 and ("OpenGL" in proc.stderr or "EGL" in proc.stderr or "GL" in proc.stderr):
        pytest.skip(f"offscreen rendering unavailable: {proc.stderr[-300:]}")
    assert proc.returncode == 0, proc.stderr
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_runs(capsys: pytest.CaptureFixture[str]) -> None:
    """bench prints physics and control rates."""
    assert main(["sim", "bench", "--task", "shelf_insert", "--episodes", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["arm_only_physics_steps_per_s"] > 0
    assert rep["tasks"]["shelf_insert"]["control_steps_per_s"] > 0
