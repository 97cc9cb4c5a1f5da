"""The reflector node alone over DDS: a step whose messages all arrive before its episode's START,
or before the reflector itself is up."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from physreflect_msgs.msg import AbstractState, ActionSegment, EpisodeStatus, StepReport, Transition

from physreflect_ros.nodes.common import LATCHED_QOS, RELIABLE_QOS, STEP_DATA_QOS, Topics
from physreflect_ros.sim.perception import STATE_SPEC

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]
EPISODE = 7


def _spin_until(node: object, cond: object, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():  # type: ignore[operator]
            return True
        rclpy.spin_once(node, timeout_sec=0.05)  # type: ignore[arg-type]
    return bool(cond())  # type: ignore[operator]


def _start_reflector(models: Path, env: dict[str, str]) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "physreflect_ros.nodes.reflector", "--ros-args", "-r", "__node:=reflector",
         "--params-file", str(ROOT / "params" / "reflector.yaml"), "-p", "variant:=full",
         "-p", f"models_dir:={models}"],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()


def _step0() -> tuple[np.ndarray, np.ndarray, np.ndarray, list[object]]:
    """States 0 and 1, the executed segment and the messages of step 0 (states, segment, report)."""
    rng = np.random.default_rng(0)
    s0 = rng.normal(0, 0.1, STATE_SPEC.dim).astype(np.float32)
    s1 = s0 + np.float32(0.01)
    acts = rng.uniform(-0.3, 0.3, (8, 7)).astype(np.float32)
    acts[:, 6] = 1.0
    msgs: list[object] = [AbstractState(episode_id=EPISODE, step_id=step, state=s.tolist(),
                                        layout_digest=STATE_SPEC.digest) for step, s in ((0, s0), (1, s1))]
    msgs.append(ActionSegment(episode_id=EPISODE, step_id=0, horizon=8, action_dim=7,
                              actions=acts.ravel().tolist(), execute_steps=1,
                              predicted_next_state=(s0 + np.float32(0.005)).tolist(),
                              instruction="open the drawer"))
    msgs.append(StepReport(episode_id=EPISODE, step_id=0, execute_steps=1, action_dim=7,
                           commanded_actions=acts[0].tolist(), applied_actions=acts[0].tolist()))
    return s0, s1, acts, msgs


def _check_step0(t: Transition, s0: np.ndarray, s1: np.ndarray, acts: np.ndarray) -> None:
    assert (t.episode_id, t.step_id) == (EPISODE, 0)
    assert np.allclose(np.asarray(t.s_t), s0) and np.allclose(np.asarray(t.s_next), s1)
    assert np.allclose(np.asarray(t.commanded_actions), acts[0])


def _start_msg() -> EpisodeStatus:
    return EpisodeStatus(episode_id=EPISODE, event=EpisodeStatus.EVENT_START, seed=3, task="drawer_cycle",
                         instruction="open the drawer")


def test_step_published_before_the_reflector_is_up_is_emitted(tiny_models: Path,
                                                              ros_environ: dict[str, str]) -> None:
    """The graph's publishers keep step data for late joiners (STEP_DATA_QOS): a reflector that starts
    after step 0 was published still emits it, exactly once (it also subscribes volatile)."""
    rclpy.init()
    node = rclpy.create_node("reflector_late_test")
    got: list[Transition] = []
    proc = None
    try:
        node.create_subscription(Transition, Topics.TRANSITION, got.append, RELIABLE_QOS)
        pubs = {t: node.create_publisher(t, topic, STEP_DATA_QOS) for t, topic in
                ((AbstractState, Topics.STATE), (ActionSegment, Topics.ACTION), (StepReport, Topics.STEP_REPORT))}
        status = node.create_publisher(EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
        s0, s1, acts, msgs = _step0()
        status.publish(_start_msg())
        for m in msgs:
            pubs[type(m)].publish(m)
        proc = _start_reflector(tiny_models, ros_environ)
        assert _spin_until(node, lambda: bool(got), 60), "the step published before the reflector was up was lost"
        _spin_until(node, lambda: len(got) > 1, 2.0)
        assert len(got) == 1, f"{len(got)} Transitions for one step (the two subscriptions were not deduplicated)"
        _check_step0(got[0], s0, s1, acts)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        if proc is not None:
            _stop(proc)


def test_step_completed_before_start_is_emitted_at_start(tiny_models: Path, ros_environ: dict[str, str]) -> None:
    """Segment, report and both states of step 0 first, START last: the Transition still comes.

    In the graph the sampler waits for step t's Transition before it samples t + 1, so a reflector that
    dropped such a step (it did, when its latched START matched after the data) stalled the episode.
    The publishers here are volatile, like a user's own driver's: they reach the reflector too."""
    proc = _start_reflector(tiny_models, ros_environ)
    rclpy.init()
    node = rclpy.create_node("reflector_race_test")
    got: list[Transition] = []
    try:
        node.create_subscription(Transition, Topics.TRANSITION, got.append, RELIABLE_QOS)
        pubs = {t: node.create_publisher(t, topic, RELIABLE_QOS) for t, topic in
                ((AbstractState, Topics.STATE), (ActionSegment, Topics.ACTION), (StepReport, Topics.STEP_REPORT))}
        status = node.create_publisher(EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
        matched = _spin_until(node, lambda: all(p.get_subscription_count() > 0 for p in (*pubs.values(), status))
                              and node.count_publishers(Topics.TRANSITION) > 0, 60)
        assert matched, "the reflector node did not come up"
        s0, s1, acts, msgs = _step0()
        for m in msgs:
            pubs[type(m)].publish(m)
        # everything of step 0 is there, but the reflector does not know the episode yet
        assert not _spin_until(node, lambda: bool(got), 1.5), "a Transition came before the episode started"
        status.publish(_start_msg())
        assert _spin_until(node, lambda: bool(got), 20), "the step buffered before START was never emitted"
        _check_step0(got[0], s0, s1, acts)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        _stop(proc)
