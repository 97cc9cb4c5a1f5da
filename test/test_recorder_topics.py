"""recorder: the bridge's robot-command topics are graph topics, and extra_topics entries are checked by name."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
import rclpy

from physreflect_ros.nodes.common import QOS_BY_KIND, ParameterError
from physreflect_ros.nodes.recorder import GRAPH_TOPICS, Recorder, parse_extra_topic
from physreflect_ros.robot.contract import CARTESIAN_TOPIC, GRIPPER_TOPIC, TRAJECTORY_TOPIC
from physreflect_ros.rosenv import pick_domain_id


def test_bridge_command_topics_are_recorded_by_default() -> None:
    assert GRAPH_TOPICS[TRAJECTORY_TOPIC] == ("trajectory_msgs/msg/JointTrajectory", "command")
    assert GRAPH_TOPICS[CARTESIAN_TOPIC] == ("geometry_msgs/msg/PoseStamped", "command")
    assert GRAPH_TOPICS[GRIPPER_TOPIC] == ("std_msgs/msg/Float64MultiArray", "command")
    assert all(kind in QOS_BY_KIND for _, kind in GRAPH_TOPICS.values())


def test_extra_topic_entries() -> None:
    assert parse_extra_topic("robot/jtc/joint_trajectory=trajectory_msgs/msg/JointTrajectory@command") == (
        "robot/jtc/joint_trajectory", "trajectory_msgs/msg/JointTrajectory", "command")
    assert parse_extra_topic(" /rosout = rcl_interfaces/msg/Log ") == ("/rosout", "rcl_interfaces/msg/Log", "reliable")


@pytest.mark.parametrize(("entry", "says"), [
    ("joint_states", "is not 'name=pkg/msg/Type'"),
    ("x=", "is not 'name=pkg/msg/Type'"),
    ("=std_msgs/msg/String", "is not 'name=pkg/msg/Type'"),
    ("x=std_msgs/msg/String@fast", "qos 'fast' is not one of"),
    ("x=std_msgs/msg/NoSuchType", "message type 'std_msgs/msg/NoSuchType' not found"),
    ("x=no_such_pkg/msg/A", "message type 'no_such_pkg/msg/A' not found"),
])
def test_bad_extra_topic_entries_are_named(entry: str, says: str) -> None:
    with pytest.raises(ParameterError, match="extra_topics") as err:
        parse_extra_topic(entry)
    assert repr(entry) in str(err.value) and says in str(err.value)


@pytest.fixture
def recorder(tmp_path: Path) -> Iterator[Recorder]:
    """A Recorder in this process on a DDS domain of its own; not spun, so nothing autostarts."""
    rclpy.init(domain_id=pick_domain_id(os.getpid() + 17))
    node = Recorder()
    node.params["bag_path"] = str(tmp_path / "bag")
    try:
        yield node
    finally:
        node.close()
        node.destroy_node()
        rclpy.try_shutdown()


def test_extra_topics_join_the_graph_topics_once(recorder: Recorder) -> None:
    recorder.params["extra_topics"] = ["/rosout=rcl_interfaces/msg/Log@latched",
                                       "/physreflect/transition=physreflect_msgs/msg/Transition"]
    topics = recorder.recorded_topics()
    assert topics["/rosout"] == ("/rosout", "rcl_interfaces/msg/Log", "latched")
    assert topics["/" + TRAJECTORY_TOPIC][1:] == ("trajectory_msgs/msg/JointTrajectory", "command")
    assert len(topics) == len(GRAPH_TOPICS) + 1  # the transition topic named again is recorded once


def test_a_bad_topic_parameter_fails_setup_before_any_bag_exists(recorder: Recorder, tmp_path: Path) -> None:
    recorder.params["extra_topics"] = ["/physreflect/transition=std_msgs/msg/String"]
    with pytest.raises(ParameterError, match="recorded already as physreflect_msgs/msg/Transition"):
        recorder.setup()
    recorder.params["extra_topics"] = ["odd"]
    with pytest.raises(ParameterError, match="'odd' is not"):
        recorder.setup()
    assert not (tmp_path / "bag").exists()
