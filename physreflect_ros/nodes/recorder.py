"""recorder: every message on every topic of the graph, and one Transition per step, to rosbag2 MCAP.

Subscribes raw (no deserialization: rclpy's CDR bytes are what the bag stores) to each configured
topic, writes through the crash-safe BagWriter (chunks closed and flushed every `flush_interval_s`),
and counts per topic what the publisher sent (its publication sequence number; one publisher per
topic in our graph) against what was written; metadata.yaml says both. Lifecycle node: the bag is
opened in on_configure and finalized in on_cleanup/on_shutdown.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from physreflect_ros.bag.writer import BagWriter, qos_profile
from physreflect_ros.msgconv import message_class
from physreflect_ros.nodes.common import (
    LATCHED_QOS,
    RELIABLE_QOS,
    SENSOR_QOS,
    ManagedNode,
    Param,
    ParameterError,
    Topics,
    run_node,
    subscribe,
)

# topic -> (type, qos) of everything the graph publishes
GRAPH_TOPICS: dict[str, tuple[str, str]] = {
    Topics.JOINT_STATES: ("sensor_msgs/msg/JointState", "sensor"),
    Topics.WRENCH: ("geometry_msgs/msg/WrenchStamped", "sensor"),
    Topics.OBJECT_POSES: ("geometry_msgs/msg/PoseArray", "sensor"),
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
}
_QOS = {"sensor": SENSOR_QOS, "reliable": RELIABLE_QOS, "latched": LATCHED_QOS}

PARAMS = (
    Param("bag_path", "", "folder of the bag to create (must not exist); '' = bags/run_<time>"),
    Param("topics", [""], "topics to record; [''] = every topic of the graph"),
    Param("flush_interval_s", 0.5, "close and flush the open chunk at least this often (s): bounds a kill's loss",
          low=0.05, high=10.0),
    Param("compression", "zstd", "chunk compression", choices=("zstd", "lz4", "none")),
    Param("autostart", True, "configure and activate on start (no lifecycle manager needed)"),
)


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
        super().__init__(node_name, PARAMS)

    def setup(self) -> None:
        """Open the bag (an existing path is an error: never overwrite a recording) and subscribe."""
        path = self.params["bag_path"] or f"bags/run_{time.strftime('%Y%m%d_%H%M%S')}"
        self.writer = BagWriter(
            Path(path), flush_interval_s=self.params["flush_interval_s"], compression=self.params["compression"],
        )
        wanted = [t for t in self.params["topics"] if t] or list(GRAPH_TOPICS)
        for topic in wanted:
            if topic not in GRAPH_TOPICS:
                raise ParameterError(f"recorder: parameter 'topics' names {topic!r}, not a graph topic: "
                                     f"{sorted(GRAPH_TOPICS)}")
            typename, qos_kind = GRAPH_TOPICS[topic]
            full = self.resolve_topic_name(topic)
            self.writer.add_topic(full, typename, qos=qos_profile(
                reliable=qos_kind != "sensor", transient_local=qos_kind == "latched"))
            self._subs.append(subscribe(self,
                message_class(typename), topic,
                lambda data, info, t=full: self._on_message(t, data, info), _QOS[qos_kind], raw=True,
            ))
        self.get_logger().info(f"recording {len(wanted)} topics to {path}")

    def _on_message(self, topic: str, data: bytes, info: dict[str, Any]) -> None:
        writer = self.writer
        if writer is None:
            return
        seq = info.get("publication_sequence_number")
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
            writer.set_published(topic, seq)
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
