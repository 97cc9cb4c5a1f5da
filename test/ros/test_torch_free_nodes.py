"""Nodes that do not need torch do not import it: the driver, perception, recorder and bridge stay
light (on this machine `import torch` alone takes about 2 s and 210 MB per process); the decision nodes load it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from physreflect_ros.rosenv import pick_domain_id

REPO = Path(__file__).resolve().parents[2]

# runs in a fresh interpreter, so sys.modules shows only what these nodes imported
_SCRIPT = r"""
import json, sys
import rclpy
from physreflect_ros.nodes.arm_driver import ArmDriver
from physreflect_ros.nodes.perception_state import PerceptionState
from physreflect_ros.nodes.recorder import Recorder
from physreflect_ros.nodes.trajectory_bridge import TrajectoryBridge

rclpy.init(domain_id=int(sys.argv[1]))
seen = {}
for cls in (ArmDriver, PerceptionState, Recorder, TrajectoryBridge):
    node = cls()
    if isinstance(node, Recorder):
        node.params["bag_path"] = sys.argv[2]
    if hasattr(node, "setup"):
        node.setup()  # what on_configure allocates: the simulator, the bag
    seen[cls.__name__] = "torch" in sys.modules
    if hasattr(node, "close"):
        node.close()
    node.destroy_node()
# a decision node with the committed checkpoints: the check above can see a torch import
from physreflect_ros.nodes.policy_sampler import PolicySampler
node = PolicySampler()
node.params["models_dir"] = sys.argv[3]
node.setup()
seen["PolicySampler"] = "torch" in sys.modules
node.destroy_node()
rclpy.try_shutdown()
print(json.dumps(seen))
"""


def test_driver_perception_recorder_and_bridge_never_import_torch(tmp_path: Path) -> None:
    """Constructed and configured in one fresh process, none of the four pulls in torch; PolicySampler does."""
    env = {**os.environ, "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    domain = pick_domain_id(os.getpid() + 29)
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(domain), str(tmp_path / "bag"), str(REPO / "models")],
        capture_output=True, text=True, timeout=120, check=False, env=env, cwd=REPO,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    seen = json.loads(out.stdout.strip().splitlines()[-1])
    assert seen == {"ArmDriver": False, "PerceptionState": False, "Recorder": False, "TrajectoryBridge": False,
                    "PolicySampler": True}, seen
