"""policy_sampler in a reflecting variant waits for step t-1's Transition before sampling s_t, but not for
ever: a Transition that never comes (a reflector that matched late, or died) is named and skipped."""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rclpy
from physreflect_msgs.msg import AbstractState, CandidateSet, EpisodeStatus, Transition
from rclpy.executors import SingleThreadedExecutor

from physreflect_ros.nodes.common import LATCHED_QOS, RELIABLE_QOS, Topics
from physreflect_ros.rosenv import pick_domain_id
from physreflect_ros.sim.perception import STATE_SPEC


def test_a_lost_transition_delays_the_next_sample_by_a_bound_not_for_ever(tiny_models: Path) -> None:
    from physreflect_ros.nodes import policy_sampler
    from physreflect_ros.nodes.policy_sampler import PolicySampler

    rclpy.init(args=["--ros-args", "-p", f"models_dir:={tiny_models}", "-p", "variant:=full"],
               domain_id=pick_domain_id(os.getpid() + 409))
    executor = SingleThreadedExecutor()
    sampler = PolicySampler()
    node = rclpy.create_node("transition_wait_test")
    executor.add_node(sampler)
    executor.add_node(node)
    cands: list[CandidateSet] = []
    node.create_subscription(CandidateSet, Topics.CANDIDATES, cands.append, RELIABLE_QOS)
    pub_status = node.create_publisher(EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
    pub_state = node.create_publisher(AbstractState, Topics.STATE, RELIABLE_QOS)
    pub_tr = node.create_publisher(Transition, Topics.TRANSITION, RELIABLE_QOS)

    def spin_until(pred: Callable[[], bool], timeout: float, what: str) -> float:
        t0 = time.monotonic()
        while not pred():
            assert time.monotonic() - t0 < timeout, f"timed out after {timeout} s waiting for {what}"
            executor.spin_once(timeout_sec=0.05)
        return time.monotonic() - t0

    def state(step: int) -> None:
        s = np.zeros(STATE_SPEC.dim, np.float32)
        s[STATE_SPEC.block("ee_rot6")] = [1, 0, 0, 0, 1, 0]
        pub_state.publish(AbstractState(episode_id=7, step_id=step, state=s.tolist(),
                                        layout_digest=STATE_SPEC.digest))

    try:
        spin_until(lambda: hasattr(sampler, "pub") and sampler.count_subscribers(Topics.CANDIDATES) > 0
                   and sampler.count_publishers(Topics.STATE) > 0, 60, "the sampler to configure and match")
        pub_status.publish(EpisodeStatus(episode_id=7, event=EpisodeStatus.EVENT_START, seed=5,
                                         instruction="open the drawer"))
        spin_until(lambda: sampler.episode_id == 7, 10, "the episode start")
        state(0)
        spin_until(lambda: len(cands) == 1, 10, "step 0's candidates")
        # step 0's Transition arrives: step 1 is sampled at once
        pub_tr.publish(Transition(episode_id=7, step_id=0))
        state(1)
        assert spin_until(lambda: len(cands) == 2, 5, "step 1's candidates") < policy_sampler.TRANSITION_WAIT_S
        # step 1's Transition is lost: step 2 waits, then goes ahead without it, and says why
        state(2)
        waited = spin_until(lambda: len(cands) == 3, policy_sampler.TRANSITION_WAIT_S + 10, "step 2's candidates")
        assert waited >= policy_sampler.TRANSITION_WAIT_S - 0.5
        assert [c.step_id for c in cands] == [0, 1, 2]
        assert sampler.transitions_skipped == 1 and sampler.rejects.counts.get("transition") == 1
    finally:
        executor.shutdown()
        sampler.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()


def test_a_graph_that_does_not_come_up_names_the_missing_nodes() -> None:
    import pytest

    from physreflect_ros.nodes.episode_client import EpisodeClient, GraphTimeout

    rclpy.init(domain_id=pick_domain_id(os.getpid() + 411))
    client = EpisodeClient("lonely_client")
    node = rclpy.create_node("half_a_graph")
    # only a perception_state stand-in is up
    pub = node.create_publisher(AbstractState, Topics.STATE, RELIABLE_QOS)
    try:
        with pytest.raises(GraphTimeout) as err:
            client.wait_for_graph(timeout_s=2.0)
        msg = str(err.value)
        assert "policy_sampler (no publisher on physreflect/candidates)" in msg
        assert "arm_driver (or trajectory_bridge) (no subscriber on physreflect/episode_command)" in msg
        assert "perception_state" not in msg.split("missing:")[1]
    finally:
        node.destroy_publisher(pub)
        node.destroy_node()
        client.destroy_node()
        rclpy.try_shutdown()
