"""A launcher that is SIGKILLed leaves no node running: its nodes notice and shut down themselves."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]

PARENT = """
import sys, time
from pathlib import Path
from physreflect_ros.graph.launcher import Launcher, NodeSpec
root = Path(sys.argv[3])
spec = NodeSpec("perception_state", "physreflect_ros.nodes.perception_state",
                params_files=[root / "params" / "perception_state.yaml"])
launcher = Launcher([spec], log_dir=Path(sys.argv[1]), domain_id=int(sys.argv[2]), echo=lambda _m: None)
launcher.start()
print(launcher.nodes[0].proc.pid, flush=True)
time.sleep(600)
"""


def _running(pid: int) -> bool:
    """True while pid exists and is not a zombie (an orphan's zombie waits for init to reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, IndexError):
        return False
    return state != "Z"


def test_nodes_end_when_their_launcher_is_killed(tmp_path: Path, ros_environ: dict[str, str]) -> None:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    domain = pick_domain_id(os.getpid() + 91)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path / "logs"), str(domain), str(ROOT)],
                              env=ros_environ, stdout=subprocess.PIPE, text=True)
    child = 0
    try:
        assert parent.stdout is not None
        child = int(parent.stdout.readline())
        log = tmp_path / "logs" / "perception_state.log"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not log.is_file():
            time.sleep(0.1)
        time.sleep(4.0)  # imports and rclpy.init (after which the node watches its launcher) take ~1-2 s
        assert _running(child), f"the node did not start:\n{log.read_text() if log.is_file() else ''}"
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and _running(child):
            time.sleep(0.2)
        assert not _running(child), "the node kept running after its launcher was killed"
    finally:
        if parent.poll() is None:
            parent.kill()
        if child and _running(child):
            os.kill(child, signal.SIGKILL)
