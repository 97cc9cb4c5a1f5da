"""The Foxglove bridge over the Foxglove WebSocket protocol on loopback, with a test client (websockets)."""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from websockets.sync.client import connect

from physreflect_ros.bag.plain import from_rosbags, plain_equal, to_rosbags
from physreflect_ros.bag.typestore import typestore
from physreflect_ros.monitor.foxglove_bridge import HOST, SUMMARY_TOPIC, FoxgloveBridge

STORE = typestore()
GUIDANCE_T = "physreflect_msgs/msg/Guidance"
TRANSITION_T = "physreflect_msgs/msg/Transition"
SUBPROTOCOL = "foxglove.sdk.v1"


class FoxgloveClient:
    """Minimal client of the Foxglove WebSocket protocol: serverInfo, advertise, subscribe, binary messageData."""

    def __init__(self, url: str) -> None:
        self._cm = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=5)  # type: ignore[list-item]
        self.ws = self._cm.__enter__()
        self.channels: dict[str, dict[str, Any]] = {}
        self.info: dict[str, Any] = {}
        self._sub_topic: dict[int, str] = {}

    def _handle_text(self, msg: dict[str, Any]) -> None:
        if msg.get("op") == "serverInfo":
            self.info = msg
        elif msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["topic"]] = ch

    def wait_channels(self, topics: list[str], timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while not all(t in self.channels for t in topics):
            assert time.monotonic() < deadline, f"not advertised: {set(topics) - set(self.channels)}"
            try:
                m = self.ws.recv(timeout=0.5)
            except TimeoutError:
                continue
            if isinstance(m, str):
                self._handle_text(json.loads(m))

    def subscribe(self, topics: list[str]) -> None:
        subs = []
        for i, t in enumerate(topics, start=1):
            self._sub_topic[i] = t
            subs.append({"id": i, "channelId": self.channels[t]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def next_message(self, timeout: float) -> tuple[str, int, bytes] | None:
        """(topic, log time ns, payload) of the next messageData, or None on timeout."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                m = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            except TimeoutError:
                return None
            if isinstance(m, str):
                self._handle_text(json.loads(m))
                continue
            if m[0] == 0x01:  # messageData: opcode, u32 subscription id, u64 log time, payload
                sub, ts = struct.unpack_from("<IQ", m, 1)
                return self._sub_topic[sub], ts, bytes(m[13:])
        return None

    def close(self) -> None:
        self._cm.__exit__(None, None, None)


def _guidance(step: int) -> dict[str, Any]:
    return {"episode_id": 3, "step_id": step, "token": "reduce_force", "token_id": 2, "text": "press gently",
            "source": "reflector", "delta_norm": 2.5, "tau_delta": 1.0, "confidence": 0.75,
            "temperature_scale": 1.0}


def test_bridge_serves_cdr_channels_and_the_summary_to_a_websocket_client() -> None:
    bridge = FoxgloveBridge(port=0)
    try:
        assert bridge.url.startswith(f"ws://{HOST}:") and HOST == "127.0.0.1"
        bridge.add_topic("/physreflect/guidance", GUIDANCE_T)
        client = FoxgloveClient(bridge.url)
        try:
            client.wait_channels(["/physreflect/guidance", SUMMARY_TOPIC])
            ch = client.channels["/physreflect/guidance"]
            assert ch["encoding"] == "cdr" and ch["schemaEncoding"] == "ros2msg" and ch["schemaName"] == GUIDANCE_T
            assert "string token" in ch["schema"]
            client.subscribe(["/physreflect/guidance", SUMMARY_TOPIC])
            got: dict[str, tuple[int, bytes]] = {}
            step = 0
            deadline = time.monotonic() + 10
            # the server applies the subscription asynchronously: publish until both arrive
            while len(got) < 2 and time.monotonic() < deadline:
                data = bytes(STORE.serialize_cdr(to_rosbags(_guidance(step), GUIDANCE_T, STORE), GUIDANCE_T))
                bridge.publish("/physreflect/guidance", GUIDANCE_T, data, 1_000_000_000 + step)
                bridge.publish_summary({"decision_rate_hz": 12.5, "steps": [1, 2], "x": float("nan")}, 5)
                step += 1
                m = client.next_message(0.2)
                while m is not None:
                    got.setdefault(m[0], (m[1], m[2]))
                    m = client.next_message(0.05)
            assert set(got) == {"/physreflect/guidance", SUMMARY_TOPIC}, got.keys()
            ts, payload = got["/physreflect/guidance"]
            decoded = from_rosbags(STORE.deserialize_cdr(payload, GUIDANCE_T), STORE)
            sent = from_rosbags(STORE.deserialize_cdr(
                bytes(STORE.serialize_cdr(to_rosbags(_guidance(decoded["step_id"]), GUIDANCE_T, STORE), GUIDANCE_T)),
                GUIDANCE_T), STORE)
            assert plain_equal(decoded, sent) and ts == 1_000_000_000 + decoded["step_id"]
            summary = json.loads(got[SUMMARY_TOPIC][1])
            assert summary == {"decision_rate_hz": 12.5, "x": None}  # per-step rows left out, NaN as null
        finally:
            client.close()
    finally:
        bridge.close()


@pytest.mark.graph
def test_monitor_cli_forwards_live_ros_topics_to_foxglove(ros_environ: dict[str, str]) -> None:
    """`physreflect monitor --foxglove --port 0` joins a domain; a ROS publisher's Transition reaches the client."""
    import rclpy

    from physreflect_ros.msgconv import to_rclpy
    from physreflect_ros.rosenv import pick_domain_id

    domain = pick_domain_id(os.getpid() + 311)
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.Popen([str(exe), "monitor", "--foxglove", "--port", "0", "--json", "--no-steps",
                             "--duration", "60", "--domain-id", str(domain), "--topics", "/physreflect/transition"],
                            env=ros_environ, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    url = None
    try:
        assert proc.stderr is not None
        deadline = time.monotonic() + 60
        while url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            assert line or proc.poll() is None, "monitor exited early"
            found = re.search(r"ws://127\.0\.0\.1:\d+", line)
            url = found.group(0) if found else None
        assert url is not None
        rclpy.init(domain_id=domain)
        node = rclpy.create_node("fake_reflector")
        from physreflect_msgs.msg import Transition

        pub = node.create_publisher(Transition, "physreflect/transition", 50)
        deadline = time.monotonic() + 30
        while pub.get_subscription_count() < 1:  # the monitor's reader, discovered over loopback
            assert time.monotonic() < deadline, "the monitor never subscribed to physreflect/transition"
            rclpy.spin_once(node, timeout_sec=0.1)
        client = FoxgloveClient(url)
        try:
            client.wait_channels(["/physreflect/transition"])
            client.subscribe(["/physreflect/transition"])
            got = None
            step = 0
            deadline = time.monotonic() + 30
            while got is None and time.monotonic() < deadline:
                plain = {"episode_id": 1, "step_id": step, "task": "drawer_cycle", "delta_norm": 0.5 + step,
                         "tau_delta": 1.0, "stage_name": "align_handle"}
                pub.publish(to_rclpy(plain, Transition))
                rclpy.spin_once(node, timeout_sec=0.05)
                step += 1
                m = client.next_message(0.2)
                got = m if m is not None and m[0] == "/physreflect/transition" else None
            subs = pub.get_subscription_count()
            assert got is not None, (f"no Transition reached the Foxglove client after {step} publications "
                                     f"(subscribers: {subs}, channels: {list(client.channels)})")
            decoded = from_rosbags(STORE.deserialize_cdr(got[2], TRANSITION_T), STORE)
            assert decoded["task"] == "drawer_cycle" and decoded["delta_norm"] == 0.5 + decoded["step_id"]
        finally:
            client.close()
            node.destroy_node()
            rclpy.try_shutdown()
    finally:
        proc.send_signal(2)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err[-2000:]
    summary = json.loads(out)
    assert summary["topics"]["/physreflect/transition"]["count"] >= 1


def test_a_client_that_joins_mid_episode_gets_the_latched_status_at_once() -> None:
    status_t = "physreflect_msgs/msg/EpisodeStatus"
    topic = "/physreflect/episode_status"
    plain = {"episode_id": 4, "event": 1, "seed": 9, "task": "drawer_cycle", "variant": "full", "step_id": 37,
             "stage_names": ["open", "place", "close"], "stages_done": [True, False, False], "stage_index": 1,
             "driver_state": "running"}
    data = bytes(STORE.serialize_cdr(to_rosbags(plain, status_t, STORE), status_t))
    bridge = FoxgloveBridge(port=0)
    try:
        bridge.publish(topic, status_t, data, 7_000)  # the episode's last event, before anyone connected
        client = FoxgloveClient(bridge.url)
        try:
            client.wait_channels([topic])
            client.subscribe([topic])
            got = client.next_message(5.0)  # nothing else is published: only the replay can arrive
            assert got is not None, "no EpisodeStatus for a client that joined after the last event"
            assert got[0] == topic and got[1] == 7_000
            decoded = from_rosbags(STORE.deserialize_cdr(got[2], status_t), STORE)
            assert decoded["episode_id"] == 4 and decoded["step_id"] == 37 and decoded["variant"] == "full"
            assert bridge.replayed == 1
        finally:
            client.close()
    finally:
        bridge.close()


def test_the_server_names_the_subprotocol_it_speaks() -> None:
    # foxglove-sdk accepts foxglove.sdk.v1 only; the docs say which clients connect
    from websockets.exceptions import InvalidStatus

    bridge = FoxgloveBridge(port=0)
    try:
        with pytest.raises(InvalidStatus, match="400"), connect(bridge.url, subprotocols=["foxglove.websocket.v1"],
                                                                 open_timeout=5):  # type: ignore[list-item]
            pass
        doc = (Path(__file__).resolve().parents[2] / "foxglove/README.md").read_text()
        assert "foxglove.sdk.v1" in doc and "foxglove.websocket.v1" in doc
    finally:
        bridge.close()
