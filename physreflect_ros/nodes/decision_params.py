"""What the nodes that run a piece of the decision step share (sampler, scorer, reflector).

They must agree on the variant, K, H and the rest, so they declare one list (defaults match
params/*.yaml and core.controller.ExecutionConfig) and build the same Controller from it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from physreflect_msgs.msg import EpisodeStatus

from physreflect_ros.nodes.common import LATCHED_QOS, ManagedNode, Param, RejectLog, Topics, subscribe

VARIANTS = ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")
REFLECTORS = ("rule", "learned")

DECISION_PARAMS = (
    Param("models_dir", "models", "folder holding full/ and ct/ checkpoints (relative to the working directory)"),
    Param("variant", "full", "ablation variant of the loop", choices=VARIANTS),
    Param("k", 16, "candidates per sampling attempt (K)", low=1, high=1024),
    Param("horizon", 8, "actions per candidate segment (H)", low=1, high=64),
    Param("execute_steps", 1, "actions executed per decision (receding horizon)", low=1, high=64),
    Param("temperature", 1.0, "sampling temperature", low=0.01, high=10.0),
    Param("max_resamples", 2, "resampling attempts when min E > tau_E", low=0, high=20),
    Param("fallback", "relax", "what to execute when no attempt is feasible", choices=("relax", "hold")),
    Param("tau_e_scale", 1.0, "multiply the checkpoint's tau_E", low=0.01, high=100.0),
    Param("selection", "argmin", "which candidate under tau_E: argmin (Algorithm 2) or first_feasible",
          choices=("argmin", "first_feasible")),
    Param("reflector", "rule", "guidance from the rule reflector or the learned R_omega of `train phase2`",
          choices=REFLECTORS),
    Param("reflector_path", "models/reflector",
          "train phase2 output folder (reflector.pt, policy.pt) used when reflector is learned"),
    Param("autostart", True, "configure (load the models) and activate on start (no lifecycle manager needed)"),
)


def execution_config(params: dict[str, Any]) -> Any:
    """core.controller.ExecutionConfig from the declared parameter values."""
    from physreflect_ros.core.controller import ExecutionConfig

    return ExecutionConfig(
        variant=params["variant"], k=params["k"], horizon=params["horizon"], execute_steps=params["execute_steps"],
        temperature=params["temperature"], max_resamples=params["max_resamples"], fallback=params["fallback"],
        tau_e_scale=params["tau_e_scale"], selection=params["selection"],
    )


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
        if msg.event == EpisodeStatus.EVENT_START and msg.episode_id != self.episode_id:
            self.episode_id = int(msg.episode_id)
            self.start_episode(msg)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """A new episode started (msg: its EpisodeStatus START)."""
