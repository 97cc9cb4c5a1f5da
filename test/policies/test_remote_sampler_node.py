"""policy_sampler with a server backend, in this process over loopback DDS: it waits for a camera frame
newer than the state (and says so), publishes the server's candidates, latency and diagnostics, and
publishes nothing for a failed call until the server answers again."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from fake_policy_server import FakePolicyServer
from physreflect_msgs.msg import AbstractState, CandidateSet, EpisodeStatus
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image
from std_msgs.msg import Float64

from physreflect_ros.nodes.common import LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, Topics
from physreflect_ros.rosenv import pick_domain_id
from physreflect_ros.sim.perception import STATE_SPEC

EPISODES = iter(range(1, 1000))


class Harness:
    def __init__(self, executor: SingleThreadedExecutor, node: Any, sampler: Any) -> None:
        self.executor, self.node, self.sampler = executor, node, sampler
        self.episode = next(EPISODES)
        self.cands: list[CandidateSet] = []
        self.diags: list[DiagnosticStatus] = []
        self.latency: list[float] = []
        node.create_subscription(CandidateSet, Topics.CANDIDATES,
                                 lambda m: self.cands.append(m) if m.episode_id == self.episode else None, RELIABLE_QOS)
        node.create_subscription(DiagnosticArray, "diagnostics", lambda m: self.diags.extend(m.status), RELIABLE_QOS)
        node.create_subscription(Float64, Topics.POLICY_LATENCY, lambda m: self.latency.append(m.data), RELIABLE_QOS)
        self.pub_status = node.create_publisher(EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
        self.pub_state = node.create_publisher(AbstractState, Topics.STATE, RELIABLE_QOS)
        self.pub_image = node.create_publisher(Image, Topics.IMAGE_OVERHEAD, SENSOR_QOS)

    def spin_until(self, pred: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while not pred():
            assert time.monotonic() < end, f"timed out after {timeout} s waiting for {what}"
            self.executor.spin_once(timeout_sec=0.05)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)

    def state(self, step: int) -> None:
        s = np.zeros(STATE_SPEC.dim, np.float32)
        s[STATE_SPEC.block("ee_rot6")] = [1, 0, 0, 0, 1, 0]
        msg = AbstractState(episode_id=self.episode, step_id=step, state=s.tolist(), layout_digest=STATE_SPEC.digest)
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub_state.publish(msg)

    def image(self) -> None:
        rgb = np.random.default_rng(0).integers(0, 256, (64, 64, 3)).astype(np.uint8)
        msg = Image(height=64, width=64, encoding="rgb8", step=64 * 3, data=rgb.tobytes())
        msg.header.stamp = self.node.get_clock().now().to_msg()
        self.pub_image.publish(msg)

    def last_diag(self) -> DiagnosticStatus:
        return self.diags[-1]


@pytest.fixture
def harness(tiny_models: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Harness, FakePolicyServer]]:
    from physreflect_ros.nodes.policy_sampler import PolicySampler

    with FakePolicyServer("openvla", action=(0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0)) as srv:
        args = ["--ros-args", "-p", f"models_dir:={tiny_models}", "-p", "variant:=no_reflection",
                "-p", "policy_backend:=openvla", "-p", f"policy_url:={srv.url}", "-p", "policy_retries:=0",
                "-p", "breaker_failures:=100"]
        # the default context: PolicySampler, like every node of the graph, takes its parameters from it
        rclpy.init(args=args, domain_id=pick_domain_id(os.getpid() + 307))
        executor = SingleThreadedExecutor()
        sampler = PolicySampler()
        node = rclpy.create_node("remote_sampler_test")
        executor.add_node(sampler)
        executor.add_node(node)
        h = Harness(executor, node, sampler)
        try:
            h.spin_until(lambda: hasattr(sampler, "pub") and sampler.count_subscribers(Topics.CANDIDATES) > 0, 60,
                         "the sampler to configure and match")
            h.pub_status.publish(EpisodeStatus(episode_id=h.episode, event=EpisodeStatus.EVENT_START, seed=5,
                                               instruction="open the drawer"))
            h.spin_until(lambda: sampler.episode_id == h.episode, 10, "the episode start")
            yield h, srv
        finally:
            sampler.teardown()
            executor.shutdown()
            sampler.destroy_node()
            node.destroy_node()
            rclpy.try_shutdown()


def test_waits_for_a_fresh_frame_then_publishes_the_servers_candidates(harness: tuple[Harness, FakePolicyServer]
                                                                       ) -> None:
    h, srv = harness
    h.image()  # a frame older than the state must not be used (image_max_age_s = 0)
    h.spin_for(0.3)
    h.state(0)
    h.spin_until(lambda: bool(h.diags) and h.last_diag().level == DiagnosticStatus.WARN, 5, "a WARN diagnostic")
    assert "older than the state" in h.last_diag().message, h.last_diag().message
    assert h.cands == [] and srv.requests == []
    h.image()
    h.spin_until(lambda: bool(h.cands), 10, "candidates after a fresh frame")
    (c,) = h.cands
    assert (c.episode_id, c.step_id, c.attempt, c.k, c.horizon) == (h.episode, 0, 0, 16, 8)
    assert c.policy_backend == "openvla" and c.latency_ms > 0
    a = np.asarray(c.actions).reshape(16, 8, 7)
    np.testing.assert_allclose(a[0, 0], [0.01, 0, 0, 0, 0, 0, 0.0], atol=1e-7)
    assert srv.requests[0]["image"].shape == (256, 256, 3)
    h.spin_until(lambda: bool(h.latency), 5, "the latency topic")
    assert 0 < h.latency[0] < 5000
    h.spin_until(lambda: h.last_diag().level == DiagnosticStatus.OK, 5, "an OK diagnostic")
    values = {kv.key: kv.value for kv in h.last_diag().values}
    assert values["state"] == "closed" and json.loads(values["successes"]) == 1


def test_a_failed_call_publishes_nothing_and_is_retried_when_the_server_recovers(
        harness: tuple[Harness, FakePolicyServer]) -> None:
    h, srv = harness
    srv.mode = "nan"
    h.state(0)
    h.spin_for(0.1)
    h.image()
    h.spin_until(lambda: len(srv.requests) >= 1, 10, "the first (bad) request")
    h.spin_until(lambda: bool(h.diags) and "NaN" in h.last_diag().message, 5, "the failure in the diagnostics")
    assert h.last_diag().level == DiagnosticStatus.WARN
    assert h.cands == []
    srv.mode = "good"
    h.spin_until(lambda: bool(h.cands), 10, "candidates once the server recovered")
    seen = [(c.episode_id, c.step_id, c.attempt, c.header.stamp.sec, c.header.stamp.nanosec) for c in h.cands]
    assert len(srv.requests) >= 2 and h.cands[0].step_id == 0, (seen, len(srv.requests), time.time())
    assert np.all(np.isfinite(np.asarray(h.cands[0].actions)))
