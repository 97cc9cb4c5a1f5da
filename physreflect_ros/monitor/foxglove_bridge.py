"""Serve the graph's topics over the Foxglove WebSocket protocol (foxglove-sdk), loopback only.

Every ROS topic becomes a Foxglove channel with its ros2msg schema (the same definition text our
bags carry) and `cdr` message encoding, so the raw DDS payload is forwarded as it is, without
decoding: Foxglove decodes it exactly as it decodes our MCAP bags. The monitor's aggregate is
published as JSON on /physreflect/monitor/summary once a second. rclpy-free: the monitor node (or a
test) calls `publish()`.
"""

from __future__ import annotations

import json
import math
from typing import Any

SUMMARY_TOPIC = "/physreflect/monitor/summary"
DEFAULT_PORT = 8765
HOST = "127.0.0.1"  # never bound to another interface: the graph's data stays on this machine


def _json_safe(x: Any) -> Any:
    if isinstance(x, float):
        return None if math.isnan(x) or math.isinf(x) else x
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x


class FoxgloveBridge:
    """A foxglove-sdk WebSocket server on 127.0.0.1 with one cdr channel per topic."""

    def __init__(self, port: int = DEFAULT_PORT, *, name: str = "physreflect monitor") -> None:
        import foxglove
        from physreflect_ros.bag.typestore import typestore

        self._fg = foxglove
        self.store = typestore()
        self.context = foxglove.Context()
        self.server: Any = foxglove.start_server(name=name, host=HOST, port=port, context=self.context)
        self.channels: dict[str, Any] = {}
        self.published = 0
        self._summary = foxglove.Channel(
            SUMMARY_TOPIC, schema={"type": "object", "title": "physreflect monitor summary"},
            context=self.context)

    @property
    def port(self) -> int:
        """The port the server listens on (the real one when 0 was asked for)."""
        return int(self.server.port)

    @property
    def url(self) -> str:
        """ws:// address to open in Foxglove (Open connection -> Foxglove WebSocket)."""
        return f"ws://{HOST}:{self.port}"

    def add_topic(self, topic: str, typename: str) -> Any:
        """Advertise `topic` with the ros2msg schema of `typename` (idempotent)."""
        ch = self.channels.get(topic)
        if ch is None:
            msgdef, _ = self.store.generate_msgdef(typename, ros_version=2)
            schema = self._fg.Schema(name=typename, encoding="ros2msg", data=msgdef.encode())
            ch = self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="cdr",
                                                         context=self.context)
        return ch

    def publish(self, topic: str, typename: str, data: bytes, log_time_ns: int) -> None:
        """Forward one CDR-serialized message."""
        self.add_topic(topic, typename).log(data, log_time=int(log_time_ns))
        self.published += 1

    def publish_summary(self, summary: dict[str, Any], log_time_ns: int) -> None:
        """Publish the monitor's aggregate (without per-step rows) as JSON."""
        slim = {k: v for k, v in summary.items() if k != "steps"}
        self._summary.log(json.loads(json.dumps(_json_safe(slim))), log_time=int(log_time_ns))

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()
