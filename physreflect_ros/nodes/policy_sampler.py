"""policy_sampler: samples K candidate segments a^{(i)} ~ Phi(. | s_t, l (+) g) (Algorithm 2, line 3).

Samples step t once it has s_t (physreflect/state) and, in variants that reflect, the Transition of
step t-1 (which carries the guidance token the reflector issued, so l (+) g and the sampling
adjustments are in force before the next sample); variants without reflection sample on s_t
alone. That wait is bounded: when s_t has been here for TRANSITION_WAIT_S without the Transition of
step t-1 (a reflector that matched late and lost it, or is gone), the sampler says so by name and
samples s_t without that step's guidance, so a lost message never holds the arm for good. It
samples again on every ResampleRequest, and never for a terminal state. Each attempt's seed is a
function of (episode seed, step, attempt), so the graph samples what the in-process runner samples.

Policy servers (policy_backend openvla, openvla_oft, http; physreflect_ros/policies/remote): the
sampler subscribes to the camera topics the backend needs (best effort), waits for a frame taken
after the state (image_max_age_s relaxes that), and calls the server on a worker thread so no
callback blocks on the network; the result comes back through a guard condition and is published
from the executor. A failed call (refused, timeout, HTTP error, "error", bad shape, NaN, breaker
open) publishes nothing, so the arm driver's watchdog holds position; the attempt is retried once a
second until it succeeds or the episode moves on. Publishes physreflect/policy_latency
(std_msgs/Float64, ms, after every successful call) and diagnostics (diagnostic_msgs/DiagnosticArray,
1 Hz: breaker state, counters, latency, last error).
"""

from __future__ import annotations

import json
import math
import queue
import re
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from physreflect_msgs.msg import AbstractState, CandidateSet, EpisodeStatus, ResampleRequest, Transition
from sensor_msgs.msg import Image
from std_msgs.msg import Float64

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.common import (
    RELIABLE_QOS,
    SENSOR_QOS,
    Param,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.nodes.decision_params import DECISION_PARAMS, DecisionNode
from physreflect_ros.policies.remote.actions import GRIPPER_CONVENTIONS, SEGMENT_FILLS
from physreflect_ros.policies.remote.config import BACKENDS, HTTP_ENCODINGS, HTTP_RETURNS, WRIST_SOURCES

DIAGNOSTICS_TOPIC = "diagnostics"  # the ROS convention (/diagnostics without a namespace)
IMAGE_TOPICS = {"overhead": Topics.IMAGE_OVERHEAD, "wrist": Topics.IMAGE_WRIST}
WAIT_REPORT_S = 1.0  # a wait for a camera frame longer than this (s; the driver's default watchdog) is reported
# reflecting variants: how long s_t may wait for step t-1's Transition (the reflector answers in ~10 ms)
TRANSITION_WAIT_S = 5.0

REMOTE_PARAMS = (
    Param("policy_backend", "builtin", "policy backend: builtin = the checkpoint's policy; openvla, openvla_oft, "
          "http = a policy server (http: mapped by the http_* parameters)", choices=BACKENDS),
    Param("policy_url", "http://127.0.0.1:8000", "base URL of the policy server (POSTs go to URL + /act); keep it "
          "on loopback and reach a GPU host through an SSH tunnel"),
    Param("policy_timeout_s", 2.0, "timeout of one request to the policy server (s)", low=0.01, high=600.0),
    Param("policy_retries", 1, "extra attempts after a refused, timed-out or HTTP 5xx request", low=0, high=10),
    Param("policy_backoff_s", 0.1, "wait before the first retry, doubled for each further one (s)", low=0.0,
          high=60.0),
    Param("breaker_failures", 3, "failed calls in a row that open the circuit breaker (calls then fail fast)",
          low=1, high=1000),
    Param("breaker_cooldown_s", 5.0, "how long the open breaker fails calls before it lets a probe through (s)",
          low=0.0, high=3600.0),
    Param("unnorm_key", "", "openvla: dataset statistics the server de-normalizes actions with ('' = its default)"),
    Param("image_size", 256, "side of the square camera image sent to the server (px)", low=16, high=1024),
    Param("image_max_age_s", 0.0, "use a camera image taken at most this long before the state (s); 0 = only "
          "images newer than the state", low=0.0, high=60.0),
    Param("action_scale_pos", 1.0, "our m per server position unit", low=0.001, high=1000.0),
    Param("action_scale_rot", 1.0, "our rad per server rotation unit", low=0.001, high=1000.0),
    Param("gripper_convention", "openvla", "server gripper: openvla [0,1] 1 = open; closed_high [0,1] 1 = closed; "
          "signed [-1,1] +1 = closed", choices=GRIPPER_CONVENTIONS),
    Param("segment_fill", "repeat", "how a reply shorter than H is extended: repeat the last action, or still "
          "(zero motion, last gripper)", choices=SEGMENT_FILLS),
    Param("perturb_sigma_m", 0.005, "std of the candidate noise on dx, dy, dz around a greedy server's action (m)",
          low=0.0, high=0.2),
    Param("perturb_sigma_rad", 0.03, "std of the candidate noise on droll, dpitch, dyaw (rad)", low=0.0, high=1.0),
    Param("perturb_sigma_gripper", 0.2, "std of the gripper noise before the majority vote", low=0.0, high=1.0),
    Param("proprio_blocks", "ee_pos,ee_axisangle,gripper", "openvla_oft: state blocks sent as proprio, in order "
          "(ee_axisangle is derived from ee_rot6)"),
    Param("oft_wrist_source", "overhead", "openvla_oft: wrist image from the overhead camera (the simulated arm "
          "has no wrist camera), the wrist camera topic, or none", choices=WRIST_SOURCES),
    Param("http_path", "/act", "http: path appended to policy_url"),
    Param("http_request_template", "", "http: request JSON whose \"${name}\" values are filled in; '' = "
          "instruction, state and image"),
    Param("http_response_path", "actions", "http: dot path of the actions in the reply ('' = the whole reply)"),
    Param("http_encoding", "json", "http: arrays as nested lists (json) or json-numpy objects", choices=HTTP_ENCODINGS),
    Param("http_returns", "chunk", "http: the reply holds one action, a chunk (N,7), or K candidates (K,N,7)",
          choices=HTTP_RETURNS),
)
PARAMS = (*DECISION_PARAMS, *REMOTE_PARAMS)


@dataclass
class _Result:
    """What the worker thread hands back for one sampling attempt."""

    episode: int
    step: int
    attempt: int
    state: np.ndarray
    request: Any
    candidates: np.ndarray | None
    error: str
    latency_ms: float


class PolicySampler(DecisionNode):
    """Candidate sampling for the current episode."""

    def __init__(self, node_name: str = "policy_sampler") -> None:
        super().__init__(node_name, PARAMS)
        # built with the parameters, not in setup: a bad URL or mapping is a parameter error (exit 2
        # naming it) and the backend holds no resources until its first call (no socket stays open)
        from physreflect_ros.nodes.common import ParameterError
        from physreflect_ros.policies.errors import PolicyConfigError
        from physreflect_ros.policies.remote import RemotePolicy, make_backend

        try:
            self.remote: RemotePolicy | None = make_backend(self.params["policy_backend"], self.params)
        except PolicyConfigError as exc:
            msg = f"{self.get_name()}: policy backend {self.params['policy_backend']!r}: {exc}"
            raise ParameterError(msg) from exc

    def make_policy(self) -> Any:
        """The policy server backend the parameters name (None for builtin: the checkpoint's policy)."""
        return self.remote

    def setup(self) -> None:
        """Load the models (DecisionNode.setup), then create publishers and subscriptions."""
        super().setup()
        self.states: dict[tuple[int, int], np.ndarray] = {}  # (episode, step) -> s_t
        self.state_stamps: dict[tuple[int, int], int] = {}  # (episode, step) -> header stamp of s_t (ns)
        self.next_step = 0
        self.sampled: set[tuple[int, int]] = set()
        self.pub = advertise(self, CandidateSet, Topics.CANDIDATES, RELIABLE_QOS)
        subscribe(self, AbstractState, Topics.STATE, self._on_state, RELIABLE_QOS)
        subscribe(self, Transition, Topics.TRANSITION, self._on_transition, RELIABLE_QOS)
        subscribe(self, ResampleRequest, Topics.RESAMPLE, self._on_resample, RELIABLE_QOS)
        self.images: dict[str, tuple[int, np.ndarray]] = {}  # camera -> (stamp ns, (H,W,3) uint8)
        self._waiting: tuple[int, int] | None = None  # (step, attempt) held back for a camera image
        self._failed: tuple[int, int, int] | None = None  # (episode, step, attempt) whose call failed
        self._image_problem = ""
        self._waiting_since = 0.0
        self._last_error = ""
        self._ahead_since: float | None = None  # when s_{t+1} arrived while step t's Transition is awaited
        self._first_cands: CandidateSet | None = None  # the current step's attempt-0 candidates
        self.resent_candidates = 0
        self.transitions_skipped = 0
        self.create_timer(0.25, self._check_transition_wait)
        if self.remote is None:
            return
        for key in self.remote.image_keys:
            subscribe(self, Image, IMAGE_TOPICS.get(key, f"camera/{key}/image_raw"),
                      lambda msg, key=key: self._on_image(key, msg), SENSOR_QOS)
        self.pub_latency = advertise(self, Float64, Topics.POLICY_LATENCY, RELIABLE_QOS)
        self.pub_diag = advertise(self, DiagnosticArray, DIAGNOSTICS_TOPIC, RELIABLE_QOS)
        # the server call runs on a worker thread; its result wakes the executor through a guard condition
        self._jobs: queue.Queue[tuple[Any, ...] | None] = queue.Queue()
        self._results: queue.Queue[_Result] = queue.Queue()
        self._wake = self.create_guard_condition(self._on_results)
        self._worker = threading.Thread(target=self._work, name="policy_server_calls", daemon=True)
        self._worker.start()
        self.create_timer(1.0, self._tick)
        self.get_logger().info(f"policy backend {self.remote.name} at {self.remote.client.url} "
                               f"(cameras: {', '.join(self.remote.image_keys) or 'none'})")

    def teardown(self) -> None:
        """Stop the worker thread (a call in flight ends by its own timeout)."""
        if getattr(self, "remote", None) is not None and hasattr(self, "_jobs"):
            self._jobs.put(None)

    def _reject(self, what: str, why: str) -> None:
        self.rejects(what, why)

    def start_episode(self, msg: EpisodeStatus) -> None:
        """Reset the policy and the guidance; keep states of this episode that came early."""
        self.controller.start_episode(msg.seed, msg.instruction)
        # a state of this episode may have arrived before its START; states of others are stale
        self.states = {k: v for k, v in self.states.items() if k[0] == msg.episode_id}
        self.state_stamps = {k: v for k, v in self.state_stamps.items() if k[0] == msg.episode_id}
        self.next_step = 0
        self.sampled = set()
        self._waiting, self._failed = None, None
        self._ahead_since = None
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
            self.state_stamps.clear()
        if msg.episode_done:
            return  # terminal state: no decision follows
        key = (int(msg.episode_id), int(msg.step_id))
        first = self._first_cands
        if (first is not None and key == (self.episode_id, self.next_step) and (self.next_step, 0) in self.sampled
                and (first.episode_id, first.step_id) == key):
            # the same step's state again: the driver holds and re-sends it, so whoever should have acted on our
            # candidates (a feasibility_scorer that restarted) did not get them: send them again
            first.header.stamp = stamp_now(self)
            self.pub.publish(first)
            self.resent_candidates += 1
        self.states[key] = s
        self.state_stamps[key] = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        ahead = msg.episode_id == self.episode_id and msg.step_id > self.next_step
        if ahead and not self.controller.variant.reflection:
            # nothing the reflector says can change the next sample: no need to wait for the Transition
            self.states.pop((msg.episode_id, self.next_step), None)
            self.state_stamps.pop((msg.episode_id, self.next_step), None)
            self.next_step = int(msg.step_id)
        elif ahead and self._ahead_since is None:
            self._ahead_since = time.monotonic()
        self._try_sample()

    def _check_transition_wait(self) -> None:
        """Sample s_{t+1} without step t's guidance once its Transition is TRANSITION_WAIT_S late (named)."""
        if self._ahead_since is None or self.episode_id is None or not self.controller.variant.reflection:
            return
        waited = time.monotonic() - self._ahead_since
        if waited < TRANSITION_WAIT_S:
            return
        step = self.next_step
        later = sorted(k[1] for k in self.states if k[0] == self.episode_id and k[1] > step)
        if not later:
            self._ahead_since = None
            return
        self.transitions_skipped += 1
        self._reject("transition", f"none for step {step} of episode {self.episode_id} after {waited:.1f} s, "
                     f"though the state of step {later[0]} is here: sampling it without step {step}'s guidance "
                     f"(is the reflector running, and matched on {Topics.TRANSITION}?)")
        self.controller.after_step(False, None)
        self.states.pop((self.episode_id, step), None)
        self.state_stamps.pop((self.episode_id, step), None)
        self.next_step = later[0]
        self._ahead_since = time.monotonic() if len(later) > 1 else None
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
        self.state_stamps.pop((msg.episode_id, self.next_step), None)
        self.next_step += 1
        later = any(k[0] == self.episode_id and k[1] > self.next_step for k in self.states)
        self._ahead_since = time.monotonic() if later else None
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
        key = (self.episode_id or 0, step)
        state = self.states.get(key)
        if state is None:
            return
        images = None
        if self.remote is not None:
            images = self._usable_images(self.state_stamps.get(key, 0))
            if images is None:
                # waiting for the next frame is the normal path (image_max_age_s = 0): _tick reports a long wait
                if self._waiting != (step, attempt):
                    self._waiting, self._waiting_since = (step, attempt), time.monotonic()
                return
            self._waiting = None
        self.sampled.add((step, attempt))
        req = self.controller.sample_request(step, attempt)
        if self.remote is not None:
            self._jobs.put((self.episode_id, step, attempt, state, req, images))
            return
        t0 = time.perf_counter()
        try:
            cands = self.controller.sample(state, req)
        except Exception as exc:  # a policy failure is reported; the driver's watchdog holds the arm
            self.get_logger().error(f"policy failed at step {step} attempt {attempt}: {exc}")
            return
        self._publish(step, attempt, state, req, cands, latency_ms=(time.perf_counter() - t0) * 1e3)

    def _publish(self, step: int, attempt: int, state: np.ndarray, req: Any, cands: np.ndarray, *,
                 latency_ms: float) -> None:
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
        msg.latency_ms = latency_ms
        if attempt == 0:
            self._first_cands = msg  # re-sent if the driver re-sends this step's state while it holds
        self.pub.publish(msg)

    # policy servers ---------------------------------------------------------------------------
    def _on_image(self, key: str, msg: Image) -> None:
        from physreflect_ros.policies.errors import PolicyInputError
        from physreflect_ros.policies.remote.images import image_from_buffer

        try:
            img = image_from_buffer(msg.data, int(msg.height), int(msg.width), msg.encoding, int(msg.step))
        except PolicyInputError as exc:
            self._reject(f"{key} image", str(exc))
            return
        self.images[key] = (int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec), img)
        if self._waiting is not None:
            self._sample(*self._waiting)

    def _usable_images(self, state_ns: int) -> dict[str, np.ndarray] | None:
        """Frames of every camera the backend needs, taken after the state (minus image_max_age_s)."""
        keys = self.remote.image_keys if self.remote is not None else ()
        out: dict[str, np.ndarray] = {}
        max_age_ns = int(self.params["image_max_age_s"] * 1e9)
        for key in keys:
            topic = IMAGE_TOPICS.get(key, f"camera/{key}/image_raw")
            got = self.images.get(key)
            if got is None:
                self._image_problem = (f"no camera image on {topic} yet (the arm driver publishes it when its "
                                       f"camera_rate_hz > 0)")
                return None
            stamp_ns, img = got
            if state_ns and stamp_ns < state_ns - max_age_ns:
                self._image_problem = (f"the latest image on {topic} is {(state_ns - stamp_ns) / 1e9:.3f} s older "
                                       f"than the state (image_max_age_s = {self.params['image_max_age_s']}); "
                                       f"waiting for a newer one")
                return None
            out[key] = img
        self._image_problem = ""
        return out

    def _work(self) -> None:
        # worker thread: only the controller's sample (no node state), results go back through a queue
        while True:
            job = self._jobs.get()
            if job is None:
                return
            episode, step, attempt, state, req, images = job
            t0 = time.perf_counter()
            cands: np.ndarray | None = None
            error = ""
            try:
                cands = self.controller.sample(state, req, images=images)
            except Exception as exc:  # every failure becomes a report; nothing reaches the arm
                ours = type(exc).__module__.startswith("physreflect_ros")  # our messages name the URL already
                error = str(exc) if ours else f"{type(exc).__name__}: {exc}"
            self._results.put(_Result(episode, step, attempt, state, req, cands, error,
                                      (time.perf_counter() - t0) * 1e3))
            try:
                self._wake.trigger()
            except Exception:  # the node was destroyed while the call was in flight: nobody to tell
                return

    def _on_results(self) -> None:
        while True:
            try:
                r = self._results.get_nowait()
            except queue.Empty:
                return
            stale = r.episode != self.episode_id or r.step != self.next_step
            if r.error or r.candidates is None:
                text = f"policy failed at step {r.step} attempt {r.attempt}: {r.error}; nothing published (the arm " \
                       f"driver holds position)"
                # the same failure again (a dead server retried each second; numbers aside): throttled
                same = re.sub(r"[\d.]+", "#", r.error)
                if same != self._last_error:
                    self.get_logger().error(text)
                else:
                    self.get_logger().error(text, throttle_duration_sec=10.0)
                self._last_error = same
                if not stale:
                    # retried by _tick once a second: the breaker makes that cheap while the server is down
                    self.sampled.discard((r.step, r.attempt))
                    self._failed = (r.episode, r.step, r.attempt)
                continue
            if stale:
                continue  # the episode or step moved on while the server was answering
            self._last_error = ""
            self._publish(r.step, r.attempt, r.state, r.request, r.candidates, latency_ms=r.latency_ms)
            last = self.remote.client.last_ms if self.remote is not None else math.nan
            if math.isfinite(last):
                self.pub_latency.publish(Float64(data=float(last)))

    def _tick(self) -> None:
        failed, self._failed = self._failed, None
        if failed is not None and failed[0] == self.episode_id and failed[1] == self.next_step:
            self._sample(failed[1], failed[2])
        if self._waiting is not None and time.monotonic() - self._waiting_since >= WAIT_REPORT_S:
            self.get_logger().warning(f"not sampling step {self._waiting[0]} for "
                                      f"{time.monotonic() - self._waiting_since:.1f} s: {self._image_problem}; "
                                      f"the arm driver holds position meanwhile", throttle_duration_sec=5.0)
        if self.remote is not None:
            self.pub_diag.publish(self._diagnostics(self.remote.health()))

    def _diagnostics(self, h: dict[str, Any]) -> DiagnosticArray:
        """One DiagnosticStatus for the policy server from its health counters."""
        st = DiagnosticStatus()
        st.name = f"{self.get_name()}: policy server"
        st.hardware_id = str(h["url"])
        if h["state"] == "open":
            st.level, st.message = DiagnosticStatus.ERROR, f"circuit breaker open: {h['last_error']}"[:500]
        elif h["state"] == "half_open" or h["consecutive_failures"]:
            st.level, st.message = DiagnosticStatus.WARN, f"last call failed: {h['last_error']}"[:500]
        elif self._waiting is not None and time.monotonic() - self._waiting_since >= WAIT_REPORT_S:
            st.level, st.message = DiagnosticStatus.WARN, self._image_problem
        else:
            st.level, st.message = DiagnosticStatus.OK, f"ok, median {h['median_ms']:.1f} ms"
        h["waiting_for_image"] = self._waiting is not None
        st.values = [KeyValue(key=k, value=v if isinstance(v, str) else json.dumps(v)) for k, v in h.items()]
        out = DiagnosticArray()
        out.header.stamp = stamp_now(self)
        out.status = [st]
        return out

    def stats(self) -> dict[str, Any]:
        """Counters for tests and logs."""
        out: dict[str, Any] = {"rejected": self.rejects.total, "episode": self.episode_id,
                               "next_step": self.next_step}
        if self.remote is not None:
            out["policy_server"] = self.remote.health()
        return out


def main(args: list[str] | None = None) -> int:
    """Run the policy sampler node."""
    return run_node(PolicySampler, args)


if __name__ == "__main__":
    raise SystemExit(main())
