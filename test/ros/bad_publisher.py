"""A separate OS process that publishes malformed messages into a running graph (test_graph.py).

python bad_publisher.py EPISODE_ID DURATION_S
Prints "ready" once discovery had time to match, then publishes the malformed set for at least
DURATION_S seconds and until its stdin is closed (the test closes it once the episode has ended, so
the flood spans the whole episode however late it starts on a loaded machine; at most 120 s). Action commands aim
at the step the graph is deciding right now (learned from physreflect/state), so they pass the
episode/step checks and must be rejected for their content.
"""

from __future__ import annotations

import sys
import threading
import time

import rclpy
from physreflect_msgs.msg import AbstractState, ActionSegment, ArmObservation, CandidateSet, EpisodeCommand
from rclpy.qos import DurabilityPolicy

from physreflect_ros.nodes.common import RELIABLE_QOS, Topics

NAN = float("nan")


def main() -> int:
    """Publish each malformed message a few times, then exit."""
    episode, duration = int(sys.argv[1]), float(sys.argv[2])
    rclpy.init()
    node = rclpy.create_node("bad_publisher")
    current = {"step": 0}

    def on_state(msg: AbstractState) -> None:
        if msg.episode_id == episode and len(msg.state) > 3:
            current["step"] = max(current["step"], int(msg.step_id))

    node.create_subscription(AbstractState, Topics.STATE, on_state, RELIABLE_QOS)
    pubs = {
        "action": node.create_publisher(ActionSegment, Topics.ACTION, RELIABLE_QOS),
        "cands": node.create_publisher(CandidateSet, Topics.CANDIDATES, RELIABLE_QOS),
        "state": node.create_publisher(AbstractState, Topics.STATE, RELIABLE_QOS),
        "obs": node.create_publisher(ArmObservation, Topics.OBSERVATION, RELIABLE_QOS),
        "cmd": node.create_publisher(EpisodeCommand, Topics.EPISODE_COMMAND, RELIABLE_QOS),
    }
    bad: list[tuple[str, object]] = []
    # ActionSegments: NaN, wrong size, out of range, unknown episode, empty
    bad.append(("action", ActionSegment(episode_id=episode, step_id=10**6, horizon=1, action_dim=7,
                                        actions=[NAN] * 7, execute_steps=1)))
    bad.append(("action", ActionSegment(episode_id=episode, horizon=2, action_dim=7, actions=[0.0] * 5,
                                        execute_steps=1)))
    bad.append(("action", ActionSegment(episode_id=episode + 999, horizon=1, action_dim=7, actions=[0.0] * 7,
                                        execute_steps=1)))
    bad.append(("action", ActionSegment(episode_id=episode, horizon=0, action_dim=7, actions=[], execute_steps=0)))
    # CandidateSets: sizes that do not match K*H*7, NaN, unknown episode, empty
    bad.append(("cands", CandidateSet(episode_id=episode, k=4, horizon=8, action_dim=7, actions=[0.0] * 10,
                                      state=[0.0] * 49)))
    bad.append(("cands", CandidateSet(episode_id=episode, k=1, horizon=1, action_dim=7, actions=[NAN] * 7,
                                      state=[0.0] * 49)))
    bad.append(("cands", CandidateSet(episode_id=episode + 999, k=1, horizon=1, action_dim=7, actions=[0.0] * 7,
                                      state=[0.0] * 49)))
    bad.append(("cands", CandidateSet(episode_id=episode, k=0, horizon=0, action_dim=0, actions=[], state=[])))
    # AbstractStates: wrong size, NaN, empty (for a step far ahead, so a valid one could never be displaced)
    bad.append(("state", AbstractState(episode_id=episode, step_id=10**6, state=[0.0] * 3)))
    bad.append(("state", AbstractState(episode_id=episode, step_id=10**6, state=[NAN] * 49)))
    bad.append(("state", AbstractState(episode_id=episode, step_id=10**6, state=[])))
    # ArmObservations: wrong array sizes, NaN
    bad.append(("obs", ArmObservation(episode_id=episode + 999, decision_step=-1, qpos=[0.0] * 3)))
    bad.append(("obs", ArmObservation(episode_id=episode + 999, decision_step=-1, qpos=[NAN] * 7, qvel=[0.0] * 7,
                                      tcp_pos=[0.0] * 3, tcp_mat=[0.0] * 9, wrench=[0.0] * 6)))
    # an episode command for a task that does not exist
    bad.append(("cmd", EpisodeCommand(command=EpisodeCommand.COMMAND_START, episode_id=episode + 5000,
                                      task="no_such_task")))

    def matched() -> bool:
        # every subscriber the graph knows of on each topic that our (volatile) publishers can match
        # has matched them (a fixed wait was sometimes shorter than discovery, and the flood then
        # missed a short episode); transient-local subscriptions, like the reflector's second one on
        # the step data, never match a volatile publisher
        def compatible(topic: str) -> int:
            return sum(i.qos_profile.durability == DurabilityPolicy.VOLATILE
                       for i in node.get_subscriptions_info_by_topic(node.resolve_topic_name(topic)))

        return all(p.get_subscription_count() >= max(1, compatible(p.topic_name)) for p in pubs.values())

    deadline = time.monotonic() + 1.5
    while time.monotonic() < deadline or (not matched() and time.monotonic() < deadline + 30.0):
        rclpy.spin_once(node, timeout_sec=0.05)
    print("ready", flush=True)
    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    sent = 0
    start = time.monotonic()
    while (time.monotonic() - start < duration or not stop.is_set()) and time.monotonic() - start < 120.0:
        step = current["step"]
        # commands for the step being decided now: NaN, out of range, mis-sized
        now = [
            ActionSegment(episode_id=episode, step_id=step, horizon=1, action_dim=7, actions=[NAN] * 7,
                          execute_steps=1),
            ActionSegment(episode_id=episode, step_id=step, horizon=1, action_dim=7, actions=[5.0] * 7,
                          execute_steps=1),
            ActionSegment(episode_id=episode, step_id=step, horizon=3, action_dim=7, actions=[0.0] * 4,
                          execute_steps=1),
        ]
        for msg in now:
            pubs["action"].publish(msg)
        for kind, msg in bad:
            pubs[kind].publish(msg)
        sent += len(now) + len(bad)
        rclpy.spin_once(node, timeout_sec=0.0)
        time.sleep(0.02)  # about 50 sets a second: a flood, but not a denial of service of the machine
    print(f"published {sent} malformed messages", flush=True)
    node.destroy_node()
    rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
