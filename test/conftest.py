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


@pytest.fixture(scope="session", autouse=True)
def _fast_dds_shared_memory() -> None:
    """Start from a /dev/shm without the Fast DDS files of processes killed before (shm_guard)."""
    from physreflect_ros import shm_guard

    shm_guard.clean_stale()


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


# A multi-process test that never ends must not hold CI until its 90-minute limit with nothing said.
# pytest.ini's faulthandler_timeout (600 s) prints every thread's stack past that bound; a graph
# test then ends the run here, with exit code 1, so `make test` fails with the stacks in its log.
# The longest graph test takes about 2 minutes on 2 loaded cores.
GRAPH_TEST_EXIT_S = 630


def _terminal_fd(config: pytest.Config) -> int:
    """The file descriptor pytest's faulthandler writes to (the terminal's stderr, not the capture)."""
    try:
        from _pytest.faulthandler import fault_handler_stderr_fd_key

        return int(config.stash[fault_handler_stderr_fd_key])
    except (ImportError, KeyError):
        return 2


@pytest.fixture(autouse=True)
def _graph_test_bound(request: pytest.FixtureRequest) -> object:
    """Past GRAPH_TEST_EXIT_S, a graph test ends the whole run (exit 1) after its stacks were printed."""
    if request.node.get_closest_marker("graph") is None:
        yield
        return
    import threading

    fd = _terminal_fd(request.config)

    def _exit() -> None:
        os.write(fd, f"\n{request.node.nodeid} ran past {GRAPH_TEST_EXIT_S} s: ending the test run (exit 1)\n".encode())
        os._exit(1)

    timer = threading.Timer(GRAPH_TEST_EXIT_S, _exit)
    timer.daemon = True
    timer.start()
    try:
        yield
    finally:
        timer.cancel()
