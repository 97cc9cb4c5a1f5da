"""perception_state: the frozen perception front-end P as a node, s_t = P(o_{1:t}, l).

Keeps the observation history of the current episode (from physreflect/observation) and
publishes physreflect/state (AbstractState) for every observation that ends a decision step,
computed by the very function the in-process runner calls (physreflect_ros.sim.perception.perceive).
Malformed observations (wrong array sizes, NaN) are rejected with a logged reason and counted.
No torch import.
"""

from __future__ import annotations

import numpy as np
from physreflect_msgs.msg import AbstractState, ArmObservation
from rclpy.node import Node

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.common import (
    RELIABLE_QOS,
    STEP_DATA_QOS,
    Param,
    RejectLog,
    Topics,
    advertise,
    declare_parameters,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.sim.perception import HISTORY_LEN, STATE_SPEC, Obs, perceive

PARAMS = (
    Param("history", HISTORY_LEN, "observations kept for P (velocity needs two)", low=2, high=64),
)
_SIZES = {"qpos": 7, "qvel": 7, "tcp_pos": 3, "tcp_mat": 9, "wrench": 6}


class PerceptionState(Node):
    """Observation history -> abstract state."""

    def __init__(self, node_name: str = "perception_state") -> None:
        super().__init__(node_name)
        self.params = declare_parameters(self, PARAMS)
        self.history: list[Obs] = []
        self.episode_id: int | None = None
        self.rejects = RejectLog(self)
        self._last_key: tuple[int, int, int] | None = None
        self._last_state: AbstractState | None = None
        self.pub = advertise(self, AbstractState, Topics.STATE, STEP_DATA_QOS)
        subscribe(self, ArmObservation, Topics.OBSERVATION, self._on_obs, RELIABLE_QOS)
        spec = STATE_SPEC
        self._names = list(spec.field_names)
        self._blocks = list(spec.blocks)
        self._starts = [a for a, _ in spec.blocks.values()]
        self._stops = [b for _, b in spec.blocks.values()]

    def _reject(self, why: str) -> None:
        self.rejects("observation", why)

    def _on_obs(self, m: ArmObservation) -> None:
        key = (int(m.episode_id), int(m.step_id), int(m.decision_step))
        if m.decision_step >= 0 and key == self._last_key and self._last_state is not None:
            # the driver re-sends a step's observation while it holds (a node restarted or joined late):
            # the same state again, freshly stamped; the history already holds this observation
            self._last_state.header.stamp = stamp_now(self)
            self.pub.publish(self._last_state)
            return
        arrays = {k: np.asarray(getattr(m, k), dtype=np.float64) for k in (*_SIZES, "objects", "goals", "present")}
        for k, n in _SIZES.items():
            if arrays[k].size != n:
                self._reject(f"{k} must have {n} values, got {arrays[k].size}")
                return
        slots = arrays["present"].size
        if arrays["objects"].size != 3 * slots or arrays["goals"].size != 3 * slots:
            self._reject(f"objects/goals must be {slots}x3 for {slots} present flags, got "
                         f"{arrays['objects'].size} and {arrays['goals'].size} values")
            return
        if not all(np.all(np.isfinite(a)) for a in arrays.values()):
            self._reject("observation contains NaN or inf")
            return
        obs = Obs(
            step=int(m.step_id), time=float(m.sim_time), task=m.task, qpos=arrays["qpos"], qvel=arrays["qvel"],
            tcp_pos=arrays["tcp_pos"], tcp_mat=arrays["tcp_mat"].reshape(3, 3),
            gripper_opening=float(m.gripper_opening), gripper_command=float(m.gripper_command),
            wrench=arrays["wrench"], objects=arrays["objects"].reshape(slots, 3),
            goals=arrays["goals"].reshape(slots, 3), present=arrays["present"], articulation=float(m.articulation),
            articulation_present=bool(m.articulation_present), stage=int(m.stage), n_stages=int(m.n_stages),
        )
        if m.episode_id != self.episode_id or m.step_id == 0:
            self.history = []
            self.episode_id = m.episode_id
        self.history = ([*self.history, obs])[-int(self.params["history"]):]
        if m.decision_step < 0:
            return  # inside a multi-action segment: history only, no decision here
        s = perceive(self.history, m.instruction)
        out = AbstractState()
        out.header.stamp = stamp_now(self)
        out.header.frame_id = "base"
        out.episode_id, out.step_id = m.episode_id, int(m.decision_step)
        out.task, out.instruction = m.task, m.instruction
        out.stage_index, out.stage_name = int(m.stage), ""
        out.episode_done = bool(m.episode_done)
        out.state = as_array(s, "float32")
        if out.step_id == 0:  # the layout once per episode; the digest in every message
            out.field_names, out.block_names = self._names, self._blocks
            out.block_starts, out.block_stops = self._starts, self._stops
        out.layout_digest = STATE_SPEC.digest
        self._last_key, self._last_state = key, out
        self.pub.publish(out)


def main(args: list[str] | None = None) -> int:
    """Run the perception node."""
    return run_node(PerceptionState, args)


if __name__ == "__main__":
    raise SystemExit(main())
