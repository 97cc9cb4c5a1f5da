"""The thin rclpy side of `physreflect monitor`: raw subscriptions feeding MonitorState (and Foxglove).

Subscribes raw (the DDS payload is rosbags' CDR) with the graph's own QoS per topic, decodes only
the topics the aggregation reads (with the same typestore the bag tools use, so a live summary and
a bag summary agree field for field) and hands the raw bytes to an optional sink (the Foxglove
bridge) untouched. Callbacks do no I/O; the dashboard is drawn from the main loop between spins.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from rclpy.node import Node

from physreflect_ros.monitor.aggregate import DECODED_TOPICS, MonitorState
from physreflect_ros.msgconv import message_class
from physreflect_ros.nodes.common import QOS_BY_KIND, subscribe
from physreflect_ros.nodes.recorder import GRAPH_TOPICS

RawSink = Callable[[str, str, bytes, int], None]  # topic, full type name, CDR bytes, log time ns


def topic_type(topic: str) -> tuple[str, str]:
    """(full type name, qos kind) of a graph topic given with or without the leading slash."""
    rel = topic.lstrip("/")
    if rel not in GRAPH_TOPICS:
        msg = f"{topic!r} is not a topic of the graph; known: {', '.join('/' + t for t in sorted(GRAPH_TOPICS))}"
        raise ValueError(msg)
    return GRAPH_TOPICS[rel]


class MonitorNode(Node):
    """Subscribes to the chosen graph topics and feeds a MonitorState (and an optional raw sink)."""

    def __init__(self, state: MonitorState, *, sink: RawSink | None = None, decode: bool = True,
                 clock: Callable[[], float] = time.monotonic, node_name: str = "physreflect_monitor") -> None:
        super().__init__(node_name)
        from physreflect_ros.bag.typestore import typestore

        self.state = state
        self.sink = sink
        self.clock = clock
        self.store = typestore()
        self.decode = decode
        self._subs: list[Any] = []
        self.types: dict[str, str] = {}
        for topic in state.topics:
            typename, qos_kind = topic_type(topic)
            self.types[topic] = typename
            self._subs.append(subscribe(
                self, message_class(typename), topic.lstrip("/"),
                lambda data, info, t=topic, ty=typename: self._on_raw(t, ty, data, info), QOS_BY_KIND[qos_kind],
                raw=True,
            ))

    def _on_raw(self, topic: str, typename: str, data: bytes, info: dict[str, Any]) -> None:
        now = self.clock()
        seq = info.get("publication_sequence_number")
        seq = int(seq) if isinstance(seq, int) else None
        if self.sink is not None:
            stamp = info.get("received_timestamp") or time.time_ns()
            try:
                self.sink(topic, typename, bytes(data), int(stamp))
            except Exception as exc:  # a viewer problem must not stop the aggregation
                self.get_logger().warning(f"sink failed on {topic}: {exc}", throttle_duration_sec=5.0)
        if not self.decode or topic not in DECODED_TOPICS:
            self.state.on_message(topic, None, now, seq)
            return
        from physreflect_ros.bag.plain import from_rosbags

        try:
            plain = from_rosbags(self.store.deserialize_cdr(bytes(data), typename), self.store)
        except Exception:
            self.state.on_decode_error(topic, now)
            return
        self.state.on_message(topic, plain, now, seq)

    def matched(self) -> dict[str, int]:
        """Publishers seen per subscribed topic (discovery progress)."""
        return {t: self.count_publishers(t.lstrip("/")) for t in self.state.topics}
