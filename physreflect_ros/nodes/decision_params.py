"""What the nodes that run a piece of the decision step share (sampler, scorer, reflector).

They must agree on the variant, K, H and the rest, so they declare one list (defaults match
params/*.yaml and core.controller.ExecutionConfig) and build the same Controller from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from physreflect_msgs.msg import EpisodeStatus

# declared in graph.params (no rclpy there), so the in-process runner reads params files the same way
from physreflect_ros.graph.params import DECISION_PARAMS, EXECUTION_KEYS, REFLECTORS, VARIANTS
from physreflect_ros.nodes.common import LATCHED_QOS, ManagedNode, RejectLog, Topics, subscribe

__all__ = ["DECISION_PARAMS", "REFLECTORS", "VARIANTS", "DecisionNode", "build_controller", "execution_config"]


def execution_config(params: dict[str, Any]) -> Any:
    """core.controller.ExecutionConfig from the declared parameter values."""
    from physreflect_ros.core.controller import ExecutionConfig

    return ExecutionConfig(variant=params["variant"], **{k: params[k] for k in EXECUTION_KEYS})


def build_controller(params: dict[str, Any], policy: Any = None) -> Any:
    """The Controller every decision node uses (same factory as the in-process runner); `policy`
    replaces the checkpoint's built-in policy (a PolicyBackend, e.g. a policy server).

    reflector learned: the reflector node reflects with R_omega and the sampler (built-in policy)
    samples from the guidance-conditioned policy of the same folder, so both sides agree."""
    from physreflect_ros.graph.factory import load_controller

    learned = params.get("reflector", "rule") == "learned"
    return load_controller(Path(params["models_dir"]), execution_config(params), policy=policy,
                           reflector_path=Path(params["reflector_path"]) if learned else None)


class DecisionNode(ManagedNode):
    """Shared part of policy_sampler, feasibility_scorer and reflector: the Controller, the
    current episode (from EpisodeStatus START) and the reject counter."""

    def make_policy(self) -> Any:
        """The PolicyBackend of the controller; None = the checkpoint's built-in policy."""
        return None

    def setup(self) -> None:
        """Load the checkpoint the variant needs (torch) and follow the episode status."""
        self.controller = build_controller(self.params, self.make_policy())
        self.spec = self.controller.spec
        self.episode_id: int | None = None
        self.rejects = RejectLog(self)
        subscribe(self, EpisodeStatus, Topics.EPISODE_STATUS, self._on_status, LATCHED_QOS)

    def _on_status(self, msg: EpisodeStatus) -> None:
        if msg.episode_id == self.episode_id or msg.done:
            return
        if msg.event == EpisodeStatus.EVENT_STAGE:
            # a node that restarted (or started late) learns the running episode from the latched status
            self.get_logger().info(f"joining episode {msg.episode_id}, under way at step {msg.step_id}")
        elif msg.event != EpisodeStatus.EVENT_START:
            return
        self.episode_id = int(msg.episode_id)
        self.start_episode(msg)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """A new episode started (msg: its EpisodeStatus START)."""
