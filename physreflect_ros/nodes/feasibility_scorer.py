"""feasibility_scorer: E_feas of every candidate and the selection of Algorithm 2 (lines 4-9).

For each CandidateSet: the consistency energies (core FeasibilityScorer) -> EnergyReport; the
core Selector decides: execute the lowest-energy feasible candidate (ActionSegment, with F's
predicted next state for the reflector), ask policy_sampler for another attempt
(ResampleRequest, bounded by max_resamples), or fall back (relax / hold / policy). Mis-sized, NaN or
out-of-sequence candidate sets are rejected with a logged reason and counted.
"""

from __future__ import annotations

import math
import time

import numpy as np
from physreflect_msgs.msg import ActionSegment, CandidateSet, EnergyReport, EpisodeStatus, ResampleRequest

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.common import (
    RELIABLE_QOS,
    STEP_DATA_QOS,
    EarlyMessages,
    Param,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.nodes.decision_params import DECISION_PARAMS, DecisionNode

PARAMS = (
    *DECISION_PARAMS,
    Param("publish_all_predictions", False, "EnergyReport carries s_hat of every candidate (else the chosen one)"),
)


class FeasibilityScorerNode(DecisionNode):
    """Scores candidates and selects the segment to execute."""

    def __init__(self, node_name: str = "feasibility_scorer") -> None:
        super().__init__(node_name, PARAMS)

    def setup(self) -> None:
        """Load the models (DecisionNode.setup), then create publishers and subscriptions."""
        self.early = EarlyMessages()  # before super().setup(): its status subscription calls start_episode
        super().setup()
        self.selector = None
        self.key: tuple[int, int] | None = None  # (episode, step) of the open selection
        self.decided: set[tuple[int, int]] = set()
        self.pub_energy = advertise(self, EnergyReport, Topics.ENERGY, RELIABLE_QOS)
        self.pub_action = advertise(self, ActionSegment, Topics.ACTION, STEP_DATA_QOS)
        self.pub_resample = advertise(self, ResampleRequest, Topics.RESAMPLE, RELIABLE_QOS)
        subscribe(self, CandidateSet, Topics.CANDIDATES, self._on_candidates, RELIABLE_QOS)

    def _reject(self, why: str) -> None:
        self.rejects("candidate set", why)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """Forget the previous episode's selections; score the candidates of this one that came early."""
        self.selector, self.key = None, None
        self.decided = set()
        mine, others = self.early.release(int(msg.episode_id))
        for m in others:
            self._reject(f"unknown episode id {m.episode_id} (held, never started)")
        for m in mine:
            self._on_candidates(m)

    def _on_candidates(self, msg: CandidateSet) -> None:
        t0 = time.perf_counter()
        if self.episode_id is None or msg.episode_id != self.episode_id:
            if self.early.hold(msg):  # the sampler answered a new episode's state before its START reached us
                self.get_logger().info(f"candidates of episode {msg.episode_id} held until its START")
                return
            self._reject(f"unknown episode id {msg.episode_id} (running {self.episode_id})")
            return
        acts = np.asarray(msg.actions, dtype=np.float32)
        state = np.asarray(msg.state, dtype=np.float32)
        if msg.k < 1 or msg.horizon < 1 or msg.action_dim != 7 or acts.size != msg.k * msg.horizon * 7:
            self._reject(f"K={msg.k} H={msg.horizon} action_dim={msg.action_dim} do not match {acts.size} values")
            return
        if state.size != self.spec.dim:
            self._reject(f"state has {state.size} values, the model expects {self.spec.dim}")
            return
        if not (np.all(np.isfinite(acts)) and np.all(np.isfinite(state))):
            self._reject("actions or state contain NaN or inf")
            return
        key = (int(msg.episode_id), int(msg.step_id))
        if key in self.decided:
            self._reject(f"step {msg.step_id} is already decided")
            return
        if msg.attempt == 0:
            self.selector, self.key = self.controller.new_selector(), key
        elif self.key != key or self.selector is None or self.selector.attempts != msg.attempt:
            self._reject(f"attempt {msg.attempt} of step {msg.step_id} is out of sequence")
            return
        cands = acts.reshape(msg.k, msg.horizon, 7)
        selector = self.selector
        res = self.controller.score(state, cands, selector)
        decided = selector.offer(cands, res)
        if decided is None and selector.needs_hold:
            decided = self.controller.finish_hold(state, selector, msg.horizon, 7)
        latency = (time.perf_counter() - t0) * 1e3
        self._publish_energy(msg, res, decided, latency)
        if decided is None:
            req = ResampleRequest()
            req.header.stamp = stamp_now(self)
            req.episode_id, req.step_id, req.attempt = msg.episode_id, msg.step_id, msg.attempt + 1
            e = np.asarray(res.energies) if res is not None else np.array([math.nan])
            req.min_energy, req.tau_e = float(np.nanmin(e)), float(self.controller.tau_e)
            req.reason = f"min_energy {req.min_energy:.4g} > tau_E {req.tau_e:.4g}"
            self.pub_resample.publish(req)
            return
        self.decided.add(key)
        self.selector, self.key = None, None
        out = ActionSegment()
        out.header.stamp = stamp_now(self)
        out.header.frame_id = "base"
        out.episode_id, out.step_id = msg.episode_id, msg.step_id
        seg = np.asarray(decided.segment, dtype=np.float32)
        out.horizon, out.action_dim = int(seg.shape[0]), 7
        out.actions = as_array(seg, "float32")
        out.execute_steps = min(int(self.params["execute_steps"]), int(seg.shape[0]))
        out.hold = decided.fallback is not None and decided.fallback.value == "hold"
        out.energy = float(decided.energy)
        out.candidate_index, out.attempt, out.attempts = int(decided.index), max(0, decided.attempt), decided.attempts
        out.feasible, out.tau_e = bool(decided.feasible), float(self.controller.tau_e)
        out.fallback = "" if decided.fallback is None else decided.fallback.value
        out.instruction, out.guidance_token = msg.instruction, msg.guidance_token
        pred = self.controller.predicted_next(decided.predicted_states)
        out.predicted_next_state = as_array(np.zeros(0) if pred is None else pred, "float32")
        self.pub_action.publish(out)

    def _publish_energy(self, msg: CandidateSet, res: object, decided: object, latency: float) -> None:
        rep = EnergyReport()
        rep.header.stamp = stamp_now(self)
        rep.episode_id, rep.step_id, rep.attempt = msg.episode_id, msg.step_id, msg.attempt
        rep.k, rep.horizon, rep.state_dim = msg.k, msg.horizon, self.spec.dim
        energies = np.zeros(0, dtype=np.float32) if res is None else np.asarray(res.energies, dtype=np.float32)  # type: ignore[attr-defined]
        rep.energies = as_array(energies, "float32")
        rep.min_energy = float(np.nanmin(energies)) if energies.size else math.nan
        rep.tau_e = float(self.controller.tau_e)
        rep.feasible = bool(energies.size and rep.min_energy <= rep.tau_e)
        rep.resample_requested = decided is None
        if decided is not None:
            rep.chosen_index = int(decided.index) if decided.attempt == msg.attempt else -1  # type: ignore[attr-defined]
            rep.fallback = "" if decided.fallback is None else decided.fallback.value  # type: ignore[attr-defined]
        else:
            rep.chosen_index = -1
        if res is not None:
            preds = np.asarray(res.predicted_states, dtype=np.float32)  # type: ignore[attr-defined]
            if not self.params["publish_all_predictions"]:
                # the chosen candidate's rollout only (scored sets hold one row when selection is off)
                i = rep.chosen_index if 0 <= rep.chosen_index < preds.shape[0] else 0
                preds = preds[i : i + 1] if decided is not None else preds[:0]
            rep.predicted_states = as_array(preds, "float32")
            rep.predicted_count = int(preds.shape[0])
        rep.variant = self.params["variant"]
        rep.latency_ms = float(latency)
        self.pub_energy.publish(rep)


def main(args: list[str] | None = None) -> int:
    """Run the feasibility scorer node."""
    return run_node(FeasibilityScorerNode, args)


if __name__ == "__main__":
    raise SystemExit(main())
