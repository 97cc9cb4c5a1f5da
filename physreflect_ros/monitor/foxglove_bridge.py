"""Serve the graph's topics over the Foxglove WebSocket protocol (foxglove-sdk), loopback only.

Every ROS topic becomes a Foxglove channel with its ros2msg schema (the same definition text our
bags carry) and `cdr` message encoding, so the raw DDS payload is forwarded as it is, without
decoding: Foxglove decodes it exactly as it decodes our MCAP bags. The monitor's aggregate is
published as JSON on /physreflect/monitor/summary once a second. rclpy-free: the monitor node (or a
test) calls `publish()`.

Latched topics (EpisodeStatus is transient-local in ROS, so a late ROS subscriber learns the current
episode) keep their last message here too: a Foxglove client that subscribes mid-episode gets it at
once instead of waiting for the next event (the other subscribers of that channel see it again).

Clients: foxglove-sdk's server speaks the `foxglove.sdk.v1` subprotocol only; Foxglove (app and
web) and Lichtblick releases that offer it connect, while the default client of the older
`@foxglove/ws-protocol` package (`foxglove.websocket.v1`) and the builds that use it get HTTP 400.
"""

from __future__ import annotations

import json
import math
from typing import Any

SUMMARY_TOPIC = "/physreflect/monitor/summary"
LATCHED_TOPICS = frozenset({"/physreflect/episode_status"})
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

    def __init__(self, port: int = DEFAULT_PORT, *, name: str = "physreflect monitor",
                 latched: frozenset[str] = LATCHED_TOPICS) -> None:
        import threading

        from foxglove.websocket import ServerListener

        import foxglove
        from physreflect_ros.bag.typestore import typestore

        self._fg = foxglove
        self.store = typestore()
        self.context = foxglove.Context()
        self.latched = latched
        self._last: dict[str, tuple[str, bytes, int]] = {}  # latched topic -> (type, payload, log time)
        self._lock = threading.Lock()
        self.replayed = 0
        bridge = self

        class _OnSubscribe(ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                bridge._replay(str(channel.topic))

        self.server: Any = foxglove.start_server(name=name, host=HOST, port=port, context=self.context,
                                                 server_listener=_OnSubscribe())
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
        """Forward one CDR-serialized message (kept, on a latched topic, for clients that subscribe later)."""
        if topic in self.latched:
            with self._lock:
                self._last[topic] = (typename, bytes(data), int(log_time_ns))
        self.add_topic(topic, typename).log(data, log_time=int(log_time_ns))
        self.published += 1

    def _replay(self, topic: str) -> None:
        with self._lock:
            last = self._last.get(topic)
        if last is not None:
            self.add_topic(topic, last[0]).log(last[1], log_time=last[2])
            self.replayed += 1

    def publish_summary(self, summary: dict[str, Any], log_time_ns: int) -> None:
        """Publish the monitor's aggregate (without per-step rows) as JSON."""
        slim = {k: v for k, v in summary.items() if k != "steps"}
        self._summary.log(json.loads(json.dumps(_json_safe(slim))), log_time=int(log_time_ns))

    def close(self) -> None:
        """Stop the server (idempotent)."""
        server, self.server = self.server, None
        if server is not None:
            server.stop()
