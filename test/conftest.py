"""Test-wide setup: DDS on loopback with a domain id of this run's own, before anything imports rclpy."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "test"))
sys.path.insert(0, str(ROOT / "test" / "ros"))

from physreflect_ros.rosenv import apply_ros_env  # noqa: E402

# make test exports a per-run domain; a bare `pytest` gets one derived from its PID
apply_ros_env()


@pytest.fixture
def ros_environ() -> dict[str, str]:
    """Environment for child processes: loopback discovery and this run's domain id."""
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.fixture(scope="session")
def tiny_models(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """full/ and ct/ checkpoints trained in seconds (tiny_models.py), shared by the graph tests."""
    from tiny_models import build_tiny_models

    return build_tiny_models(tmp_path_factory.mktemp("models"))
