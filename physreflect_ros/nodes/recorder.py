"""recorder: every message on every topic of the graph, and one Transition per step, to rosbag2 MCAP.

Subscribes raw (no deserialization: rclpy's CDR bytes are what the bag stores) to each configured
topic, writes through the crash-safe BagWriter (chunks closed and flushed every `flush_interval_s`),
and counts per topic what the publisher sent (its publication sequence number; one publisher per
topic in our graph) against what was written; metadata.yaml says both. Lifecycle node: the bag is
opened in on_configure and finalized in on_cleanup/on_shutdown.

The robot-command topics of trajectory_bridge (JointTrajectory, or PoseStamped targets, and the
gripper command) are graph topics too: what the robot was told is part of the record. A bridge
whose command topics are remapped, or any other topic, is added with `extra_topics`.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from physreflect_ros.bag.typestore import typestore
from physreflect_ros.bag.writer import BagWriter, qos_profile
from physreflect_ros.msgconv import message_class
from physreflect_ros.nodes.common import (
    QOS_BY_KIND,
    ManagedNode,
    Param,
    ParameterError,
    Topics,
    run_node,
    subscribe,
)
from physreflect_ros.robot.contract import CARTESIAN_TOPIC, GRIPPER_TOPIC, TRAJECTORY_TOPIC

# topic -> (type, qos) of everything the graph publishes
GRAPH_TOPICS: dict[str, tuple[str, str]] = {
    Topics.JOINT_STATES: ("sensor_msgs/msg/JointState", "sensor"),
    Topics.WRENCH: ("geometry_msgs/msg/WrenchStamped", "sensor"),
    Topics.OBJECT_POSES: ("geometry_msgs/msg/PoseArray", "sensor"),
    Topics.ESTIMATED_POSES: ("geometry_msgs/msg/PoseArray", "sensor"),  # camera perception only
    Topics.OBSERVATION: ("physreflect_msgs/msg/ArmObservation", "reliable"),
    Topics.STATE: ("physreflect_msgs/msg/AbstractState", "reliable"),
    Topics.CANDIDATES: ("physreflect_msgs/msg/CandidateSet", "reliable"),
    Topics.ENERGY: ("physreflect_msgs/msg/EnergyReport", "reliable"),
    Topics.RESAMPLE: ("physreflect_msgs/msg/ResampleRequest", "reliable"),
    Topics.ACTION: ("physreflect_msgs/msg/ActionSegment", "reliable"),
    Topics.STEP_REPORT: ("physreflect_msgs/msg/StepReport", "reliable"),
    Topics.TRANSITION: ("physreflect_msgs/msg/Transition", "reliable"),
    Topics.GUIDANCE: ("physreflect_msgs/msg/Guidance", "reliable"),
    Topics.EPISODE_STATUS: ("physreflect_msgs/msg/EpisodeStatus", "latched"),
    Topics.EPISODE_COMMAND: ("physreflect_msgs/msg/EpisodeCommand", "reliable"),
    # trajectory_bridge -> the robot (its default topic names; no traffic without a bridge)
    TRAJECTORY_TOPIC: ("trajectory_msgs/msg/JointTrajectory", "command"),
    CARTESIAN_TOPIC: ("geometry_msgs/msg/PoseStamped", "command"),
    GRIPPER_TOPIC: ("std_msgs/msg/Float64MultiArray", "command"),
}

STRIDED_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CameraInfo")

PARAMS = (
    Param("bag_path", "", "folder of the bag to create (must not exist); '' = bags/run_<time>"),
    Param("topics", [""], "topics to record; [''] = every topic of the graph"),
    Param("extra_topics", [""], "more topics to record, each 'name=pkg/msg/Type' or 'name=pkg/msg/Type@qos' "
          "(qos: sensor, reliable (the default), latched or command), e.g. a remapped bridge command topic"),
    Param("image_stride", 1, "of every Image and CameraInfo topic keep the messages whose publication sequence "
          "number is 1, 1 + N, 1 + 2N, ... (1 = all); losses are counted against what the stride keeps",
          low=1, high=10000),
    Param("flush_interval_s", 0.5, "close and flush the open chunk at least this often (s): bounds a kill's loss",
          low=0.05, high=10.0),
    Param("compression", "zstd", "chunk compression", choices=("zstd", "lz4", "none")),
    Param("autostart", True, "configure and activate on start (no lifecycle manager needed)"),
)


def parse_extra_topic(entry: str) -> tuple[str, str, str]:
    """'name=pkg/msg/Type[@qos]' -> (name, type, qos kind); ParameterError naming the entry if it is not."""
    name, sep, rest = entry.partition("=")
    typename, _, qos_kind = rest.partition("@")
    name, typename, qos_kind = name.strip(), typename.strip(), qos_kind.strip() or "reliable"
    where = f"recorder: parameter 'extra_topics' entry {entry!r}"
    if not sep or not name or not typename:
        raise ParameterError(f"{where} is not 'name=pkg/msg/Type' or 'name=pkg/msg/Type@qos'")
    if qos_kind not in QOS_BY_KIND:
        raise ParameterError(f"{where}: qos {qos_kind!r} is not one of {sorted(QOS_BY_KIND)}")
    try:
        message_class(typename)
    except (ValueError, ImportError, AttributeError) as exc:
        raise ParameterError(f"{where}: message type {typename!r} not found ({exc})") from exc
    if typename not in typestore().fielddefs:
        # the bag stores each topic's definition: a type rclpy has but the bag typestore lacks cannot be written
        raise ParameterError(f"{where}: message type {typename!r} is not in the bag typestore (ROS 2 Jazzy + ours)")
    return name, typename, qos_kind


class Recorder(ManagedNode):
    """Lifecycle node writing the graph's topics to one bag."""

    # run_node's executor gathers messages for 5 ms before each wait: the recorder is off the
    # decision loop's path, and taking a step's 8-10 messages in one or two wakeups instead of one
    # each cut its CPU by about 40 % (0.65 -> 0.4 CPU s per 440 steps). 5 ms holds at most a few
    # messages per topic, far below every subscription's depth, so nothing is displaced.
    spin_batch_s = 0.005

    def __init__(self, node_name: str = "recorder") -> None:
        self.writer: BagWriter | None = None
        self._subs: list[Any] = []
        self._max_seq: dict[str, int] = {}
        self.errors = 0
        self._stride: dict[str, int] = {}
        super().__init__(node_name, PARAMS)

    def recorded_topics(self) -> dict[str, tuple[str, str, str]]:
        """Resolved name -> (name as given, type, qos kind) of what to record; ParameterError naming a bad entry."""
        wanted = [t for t in self.params["topics"] if t] or list(GRAPH_TOPICS)
        for topic in wanted:
            if topic not in GRAPH_TOPICS:
                raise ParameterError(f"recorder: parameter 'topics' names {topic!r}, not a graph topic: "
                                     f"{sorted(GRAPH_TOPICS)}")
        entries = [(t, *GRAPH_TOPICS[t]) for t in wanted]
        entries += [parse_extra_topic(e) for e in self.params["extra_topics"] if e]
        out: dict[str, tuple[str, str, str]] = {}
        for topic, typename, qos_kind in entries:
            full = self.resolve_topic_name(topic)
            # an extra entry may name a graph topic again ('/physreflect/x' and 'physreflect/x'): once
            if full in out:
                if out[full][1] != typename:
                    raise ParameterError(f"recorder: {topic!r} is recorded already as {out[full][1]}, not {typename}")
                continue
            out[full] = (topic, typename, qos_kind)
        return out

    def setup(self) -> None:
        """Open the bag (an existing path is an error: never overwrite a recording) and subscribe."""
        # parameters first: a bad one leaves no empty bag behind
        topics = self.recorded_topics()
        path = self.params["bag_path"] or f"bags/run_{time.strftime('%Y%m%d_%H%M%S')}"
        self.writer = BagWriter(
            Path(path), flush_interval_s=self.params["flush_interval_s"], compression=self.params["compression"],
        )
        stride = int(self.params["image_stride"])
        self._stride = {full: stride for full, (_t, typename, _q) in topics.items()
                        if stride > 1 and typename in STRIDED_TYPES}
        for full, (topic, typename, qos_kind) in topics.items():
            self.writer.add_topic(full, typename, qos=qos_profile(
                reliable=qos_kind != "sensor", transient_local=qos_kind == "latched"))
            self._subs.append(subscribe(self,
                message_class(typename), topic,
                lambda data, info, t=full: self._on_message(t, data, info), QOS_BY_KIND[qos_kind], raw=True,
            ))
        self.get_logger().info(f"recording {len(topics)} topics to {path}")

    def _on_message(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        writer = self.writer
        if writer is None:
            return
        seq = info.get("publication_sequence_number")
        stride = self._stride.get(topic, 1)
        if stride > 1 and isinstance(seq, int) and (seq - 1) % stride:
            return  # the documented subsample of a camera stream (image_stride)
        if isinstance(seq, int) and seq > self._max_seq.get(topic, 0):
            self._max_seq[topic] = seq
        stamp = info.get("received_timestamp") or time.time_ns()
        try:
            writer.write(topic, data, int(stamp), publish_ns=int(info.get("source_timestamp") or stamp),
                         sequence=int(seq or 0) & 0xFFFFFFFF)
        except Exception as exc:  # never die on one message: count it, say why
            self.errors += 1
            self.get_logger().error(f"could not write a message on {topic}: {exc}")

    def close(self) -> None:
        """Finalize the bag (idempotent)."""
        writer, self.writer = self.writer, None
        if writer is None:
            return
        for topic, seq in self._max_seq.items():
            stride = self._stride.get(topic, 1)
            writer.set_published(topic, (seq - 1) // stride + 1 if stride > 1 else seq)
        writer.set_custom("physreflect.recorder_errors", str(self.errors))
        writer.close()
        lost = {t: c["lost"] for t, c in writer.counts().items() if c["lost"]}
        self.get_logger().info(f"bag {writer.path} closed: {json.dumps(writer.counts())}; lost: {lost or 'none'}")

    def teardown(self) -> None:
        """Finalize the bag."""
        self.close()


def main(args: list[str] | None = None) -> int:
    """Run the recorder node."""
    return run_node(Recorder, args)


if __name__ == "__main__":
    raise SystemExit(main())
