"""reflector: delta_t = s_{t+1} - s_hat_{t+1}, guidance when ||delta|| > tau_delta, and the Transition.

Joins, per decision step t, the ActionSegment (a_best, F's prediction s_hat_{t+1}, energy), the
StepReport (what the arm actually did, outcome, diagnostics, simulator state) and the abstract
states s_t and s_{t+1}. It publishes a Guidance when the variant reflects and the discrepancy
exceeds tau_delta (Algorithm 2, lines 12-16), then the step's Transition, which also tells
policy_sampler the token now in force: one record per executed step, the one the bags hold.

Which Reflector maps the failure context to g is the parameter `reflector`: `rule` (the rule
reflector of core.reflection) or `learned` (R_omega from `physreflect train phase2`, loaded from
`reflector_path`; the sampler then draws from the guidance-conditioned policy of the same folder).
"""

from __future__ import annotations

import collections
import math
import time
from typing import Any

import numpy as np
from physreflect_msgs.msg import AbstractState, ActionSegment, EpisodeStatus, Guidance, StepReport, Transition

from physreflect_ros.core.guidance import lookup, token_id
from physreflect_ros.graph.records import transition_record
from physreflect_ros.msgconv import as_array, to_rclpy
from physreflect_ros.nodes.common import (
    RELIABLE_QOS,
    STEP_DATA_SUB_QOS,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.nodes.decision_params import DECISION_PARAMS, DecisionNode

PARAMS = DECISION_PARAMS
MAX_BUFFERED = 200  # per message kind: steps of a stalled graph cannot grow memory without bound


class ReflectorNode(DecisionNode):
    """Discrepancy detection, guidance and the per-step Transition."""

    def __init__(self, node_name: str = "reflector") -> None:
        super().__init__(node_name, PARAMS)

    def setup(self) -> None:
        """Load the models (DecisionNode.setup), then create publishers and subscriptions."""
        super().setup()
        refl = self.controller.reflector
        self.get_logger().info(
            f"reflector: {type(refl).__name__ if refl is not None else 'none (variant does not reflect)'}"
            + (f" from {self.params['reflector_path']}" if self.params["reflector"] == "learned" else ""))
        self.task = ""
        # every well-formed ActionSegment seen per step: the StepReport tells which one the driver ran
        self.segments: dict[tuple[int, int], list[ActionSegment]] = {}
        self.reports: dict[tuple[int, int], StepReport] = {}
        self.states: dict[tuple[int, int], np.ndarray] = {}
        self.done_steps: set[tuple[int, int]] = set()
        self.pub_guidance = advertise(self, Guidance, Topics.GUIDANCE, RELIABLE_QOS)
        self.pub_transition = advertise(self, Transition, Topics.TRANSITION, RELIABLE_QOS)
        # each topic twice: transient local gets the graph's own publishers' history when this node
        # matches late, volatile matches a user's volatile publishers (common.STEP_DATA_QOS). A
        # message both deliver is seen twice: reports and states overwrite, segments are deduplicated
        self.seen_segments: collections.OrderedDict[tuple[Any, ...], None] = collections.OrderedDict()
        for qos in STEP_DATA_SUB_QOS:
            subscribe(self, ActionSegment, Topics.ACTION, self._on_segment, qos)
            subscribe(self, StepReport, Topics.STEP_REPORT, self._on_report, qos)
            subscribe(self, AbstractState, Topics.STATE, self._on_state, qos)

    def _reject(self, what: str, why: str) -> None:
        self.rejects(what, why)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """Drop what was buffered for other episodes."""
        self.task = msg.task
        keep = msg.episode_id
        self.segments = {k: v for k, v in self.segments.items() if k[0] == keep}
        self.reports = {k: v for k, v in self.reports.items() if k[0] == keep}
        self.states = {k: v for k, v in self.states.items() if k[0] == keep}
        # steps of earlier episodes can never be emitted again: without this the set grew by one entry
        # per step for the life of the node (the soak's slow RSS growth)
        self.done_steps = {k for k in self.done_steps if k[0] == keep}
        # segments, reports and states of this episode can arrive before its START status; _try
        # ignored them then, so the steps they complete are emitted now (else the sampler, which waits
        # for step t's Transition before sampling t + 1, and with it the whole episode would stall)
        for key in sorted(self.reports):
            self._try(*key)

    @staticmethod
    def _bounded(store: dict[Any, Any]) -> None:
        while len(store) > MAX_BUFFERED:
            store.pop(next(iter(store)))

    def _on_segment(self, msg: ActionSegment) -> None:
        acts = np.asarray(msg.actions, dtype=np.float32)
        ident = (msg.episode_id, msg.step_id, msg.header.stamp.sec, msg.header.stamp.nanosec,
                 msg.candidate_index, acts.tobytes())
        if ident in self.seen_segments:
            return  # the same message through the other subscription
        self.seen_segments[ident] = None
        while len(self.seen_segments) > 4 * MAX_BUFFERED:
            self.seen_segments.popitem(last=False)
        pred = np.asarray(msg.predicted_next_state, dtype=np.float32)
        key = (msg.episode_id, msg.step_id)
        why = ""
        if msg.action_dim != 7 or msg.horizon < 1 or acts.size != msg.horizon * 7:
            why = f"horizon {msg.horizon} x action_dim {msg.action_dim} does not match {acts.size} values"
        elif not np.all(np.isfinite(acts)) or not np.all(np.isfinite(pred)):
            why = "actions or predicted state contain NaN or inf"
        elif pred.size not in (0, self.spec.dim):
            why = f"predicted_next_state has {pred.size} values, expected 0 or {self.spec.dim}"
        elif key in self.done_steps or len(self.segments.get(key, ())) >= 8:
            why = f"too many ActionSegments for episode {key[0]} step {key[1]}"
        if why:
            self._reject("action segment", why)
            return
        self.segments.setdefault(key, []).append(msg)
        self._bounded(self.segments)
        self._try(msg.episode_id, msg.step_id)

    def _on_report(self, msg: StepReport) -> None:
        n = int(msg.execute_steps)
        if n < 1 or len(msg.applied_actions) != 7 * n or len(msg.commanded_actions) != 7 * n:
            self._reject("step report", f"{n} executed steps do not match the action arrays")
            return
        if len(msg.diagnostic_names) != len(msg.diagnostics):
            self._reject("step report", "diagnostic names and values differ in length")
            return
        self.reports[(msg.episode_id, msg.step_id)] = msg
        self._bounded(self.reports)
        self._try(msg.episode_id, msg.step_id)

    def _on_state(self, msg: AbstractState) -> None:
        s = np.asarray(msg.state, dtype=np.float32)
        if s.size != self.spec.dim or not np.all(np.isfinite(s)):
            self._reject("state", f"expected {self.spec.dim} finite values, got {s.size}")
            return
        self.states[(msg.episode_id, msg.step_id)] = s
        self._bounded(self.states)
        self._try(msg.episode_id, msg.step_id)
        self._try(msg.episode_id, msg.step_id - 1)

    def _try(self, episode: int, step: int) -> None:
        key = (episode, step)
        if step < 0 or key in self.done_steps or episode != self.episode_id:
            return
        rep = self.reports.get(key)
        s_t, s_next = self.states.get(key), self.states.get((episode, step + 1))
        if rep is None or s_t is None or s_next is None:
            return
        seg = self._executed(self.segments.get(key, []), rep)
        if seg is None:
            return
        self.done_steps.add(key)
        self._emit(seg, rep, s_t, s_next)
        for store in (self.segments, self.reports):
            store.pop(key, None)
        self.states.pop(key, None)

    @staticmethod
    def _executed(candidates: list[ActionSegment], rep: StepReport) -> ActionSegment | None:
        """The segment the driver executed: its first actions are the report's commanded actions."""
        cmd = np.asarray(rep.commanded_actions, dtype=np.float32)
        for seg in candidates:
            acts = np.asarray(seg.actions, dtype=np.float32)
            if rep.held and seg.hold:
                return seg
            if acts.size >= cmd.size and np.array_equal(acts[: cmd.size], cmd):
                return seg
        return None

    def _emit(self, seg: ActionSegment, rep: StepReport, s_t: np.ndarray, s_next: np.ndarray) -> None:
        ctrl = self.controller
        pred = np.asarray(seg.predicted_next_state, dtype=np.float32)
        s_hat = pred if pred.size == self.spec.dim else None
        actions = np.asarray(seg.actions, dtype=np.float32).reshape(-1, 7)
        d, reflection = ctrl.reflect(s_t, actions, s_next, s_hat, seg.instruction)
        now = time.time_ns()
        if reflection is not None and d is not None:
            g = Guidance()
            g.header.stamp = stamp_now(self)
            g.episode_id, g.step_id = seg.episode_id, seg.step_id
            entry = lookup(reflection.token)
            g.token, g.token_id, g.text, g.source = entry.token, token_id(entry.token), entry.text, reflection.source
            g.delta, g.delta_norm = as_array(d.delta, "float32"), float(d.norm)
            g.tau_delta = float(ctrl.tau_delta.global_) if ctrl.tau_delta else math.nan
            g.confidence = float(reflection.confidence)
            g.temperature_scale = float(entry.temperature_scale)
            g.k_override = max(1, round(ctrl.config.k * entry.k_scale))
            g.horizon_override = max(1, round(ctrl.config.horizon * entry.horizon_scale))
            g.active_steps = int(entry.active_steps)
            self.pub_guidance.publish(g)
        names = list(rep.diagnostic_names)
        values = np.asarray(rep.diagnostics, dtype=np.float32)
        rec = transition_record(
            stamp_ns=now, episode_id=seg.episode_id, step_id=seg.step_id, task=self.task,
            variant=self.params["variant"], source="policy", s_t=s_t,
            actions=np.asarray(rep.applied_actions, dtype=np.float32),
            commanded_actions=np.asarray(rep.commanded_actions, dtype=np.float32), s_next=s_next, s_hat_next=s_hat,
            delta_norm=d.norm if d else math.nan,
            tau_delta=ctrl.tau_delta.global_ if ctrl.tau_delta else math.nan,
            exceeded=d.exceeded if d else None, energy=float(seg.energy), tau_e=float(seg.tau_e),
            attempts=int(seg.attempts), reflection_triggered=reflection is not None,
            new_guidance_token=reflection.token if reflection is not None else "",
            instruction=seg.instruction, guidance_token=seg.guidance_token, stage_index=rep.stage_index,
            stage_name=rep.stage_name, stage_advanced=rep.stage_advanced, success=rep.success, done=rep.done,
            clamped=rep.clamped, diagnostics=dict(zip(names, values.tolist(), strict=True)),
            sim_state=np.asarray(rep.sim_state_before, dtype=np.float64), layout_digest=self.spec.digest,
        )
        self.pub_transition.publish(to_rclpy(rec, Transition))


def main(args: list[str] | None = None) -> int:
    """Run the reflector node."""
    return run_node(ReflectorNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
