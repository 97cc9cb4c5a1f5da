"""policy_sampler: samples K candidate segments a^{(i)} ~ Phi(. | s_t, l (+) g) (Algorithm 2, line 3).

Samples step t once it has s_t (physreflect/state) and, in variants that reflect, the Transition of
step t-1 (which carries the guidance token the reflector issued, so l (+) g and the sampling
adjustments are in force before the next sample); variants without reflection sample on s_t
alone. It samples again on every ResampleRequest, and never for a terminal state. Each attempt's seed is a function of
(episode seed, step, attempt), so the graph samples what the in-process runner samples.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from physreflect_msgs.msg import AbstractState, CandidateSet, EpisodeStatus, ResampleRequest, Transition

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.common import (
    RELIABLE_QOS,
    Param,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.nodes.decision_params import DECISION_PARAMS, DecisionNode

PARAMS = (*DECISION_PARAMS, Param("policy_backend", "builtin", "policy backend", choices=("builtin",)))


class PolicySampler(DecisionNode):
    """Candidate sampling for the current episode."""

    def __init__(self, node_name: str = "policy_sampler") -> None:
        super().__init__(node_name, PARAMS)

    def setup(self) -> None:
        """Load the models (DecisionNode.setup), then create publishers and subscriptions."""
        super().setup()
        self.states: dict[tuple[int, int], np.ndarray] = {}  # (episode, step) -> s_t
        self.next_step = 0
        self.sampled: set[tuple[int, int]] = set()
        self.pub = advertise(self, CandidateSet, Topics.CANDIDATES, RELIABLE_QOS)
        subscribe(self, AbstractState, Topics.STATE, self._on_state, RELIABLE_QOS)
        subscribe(self, Transition, Topics.TRANSITION, self._on_transition, RELIABLE_QOS)
        subscribe(self, ResampleRequest, Topics.RESAMPLE, self._on_resample, RELIABLE_QOS)

    def _reject(self, what: str, why: str) -> None:
        self.rejects(what, why)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """Reset the policy and the guidance; keep states of this episode that came early."""
        self.controller.start_episode(msg.seed, msg.instruction)
        # a state of this episode may have arrived before its START; states of others are stale
        self.states = {k: v for k, v in self.states.items() if k[0] == msg.episode_id}
        self.next_step = 0
        self.sampled = set()
        self._try_sample()

    def _on_state(self, msg: AbstractState) -> None:
        s = np.asarray(msg.state, dtype=np.float32)
        if s.size != self.spec.dim:
            self._reject("state", f"expected {self.spec.dim} values, got {s.size}")
            return
        if msg.layout_digest and msg.layout_digest != self.spec.digest:
            self._reject("state", f"layout {msg.layout_digest} is not the model's {self.spec.digest}")
            return
        if not np.all(np.isfinite(s)):
            self._reject("state", "contains NaN or inf")
            return
        if len(self.states) > 1000:  # states of episodes that never started: bound the memory
            self.states.clear()
        if msg.episode_done:
            return  # terminal state: no decision follows
        self.states[(int(msg.episode_id), int(msg.step_id))] = s
        ahead = msg.episode_id == self.episode_id and msg.step_id > self.next_step
        if ahead and not self.controller.variant.reflection:
            # nothing the reflector says can change the next sample: no need to wait for the Transition
            self.states.pop((msg.episode_id, self.next_step), None)
            self.next_step = int(msg.step_id)
        self._try_sample()

    def _on_transition(self, msg: Transition) -> None:
        if not self.controller.variant.reflection:
            return  # the next step was sampled on its state already (see _on_state)
        if msg.episode_id != self.episode_id or msg.step_id != self.next_step:
            return
        from physreflect_ros.core.reflection import Reflection

        token = msg.new_guidance_token
        reflection = Reflection(token, 1.0, "reflector") if token else None
        try:
            self.controller.after_step(bool(msg.stage_advanced), reflection)
        except Exception as exc:  # an unknown token must not stop sampling
            self._reject("transition", f"guidance {token!r}: {exc}")
            self.controller.after_step(bool(msg.stage_advanced), None)
        self.states.pop((msg.episode_id, self.next_step), None)
        self.next_step += 1
        if not msg.done:
            self._try_sample()

    def _on_resample(self, msg: ResampleRequest) -> None:
        if msg.episode_id != self.episode_id or msg.step_id != self.next_step or msg.attempt < 1:
            self._reject("resample request", f"episode {msg.episode_id} step {msg.step_id} attempt {msg.attempt} "
                         f"is not pending (episode {self.episode_id}, step {self.next_step})")
            return
        self._sample(self.next_step, int(msg.attempt))

    def _try_sample(self) -> None:
        if self.episode_id is None or (self.episode_id, self.next_step) not in self.states:
            return
        if (self.next_step, 0) in self.sampled:
            return
        self._sample(self.next_step, 0)

    def _sample(self, step: int, attempt: int) -> None:
        if (step, attempt) in self.sampled:
            return
        state = self.states.get((self.episode_id or 0, step))
        if state is None:
            return
        self.sampled.add((step, attempt))
        t0 = time.perf_counter()
        req = self.controller.sample_request(step, attempt)
        try:
            cands = self.controller.sample(state, req)
        except Exception as exc:  # a policy failure is reported; the driver's watchdog holds the arm
            self.get_logger().error(f"policy failed at step {step} attempt {attempt}: {exc}")
            return
        msg = CandidateSet()
        msg.header.stamp = stamp_now(self)
        msg.header.frame_id = "base"
        msg.episode_id, msg.step_id, msg.attempt = self.episode_id, step, attempt
        msg.k, msg.horizon, msg.action_dim = int(cands.shape[0]), int(cands.shape[1]), int(cands.shape[2])
        msg.actions = as_array(cands, "float32")
        msg.state = as_array(state, "float32")
        msg.instruction, msg.guidance_token = req.instruction, req.guidance_token
        msg.temperature, msg.seed = float(req.temperature), int(req.seed) & 0xFFFFFFFF
        msg.policy_backend = self.params["policy_backend"]
        msg.latency_ms = (time.perf_counter() - t0) * 1e3
        self.pub.publish(msg)

    def stats(self) -> dict[str, Any]:
        """Counters for tests and logs."""
        return {"rejected": self.rejects.total, "episode": self.episode_id, "next_step": self.next_step}


def main(args: list[str] | None = None) -> int:
    """Run the policy sampler node."""
    return run_node(PolicySampler, args)


if __name__ == "__main__":
    raise SystemExit(main())
