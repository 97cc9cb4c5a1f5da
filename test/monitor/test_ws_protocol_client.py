"""Foxglove's own protocol client (npm @foxglove/ws-protocol under node) against our Foxglove bridge.

The other Foxglove tests use a Python client written from the spec; this one runs the client that
Foxglove's viewers build on (test/monitor/ws_protocol_client, pinned in its package-lock.json and
installed by `make setup` where node and npm exist), so a difference in how the two read the
protocol shows up here. Without node the test is skipped with the reason.
"""

from __future__ import annotations

import base64
import json
import shutil
import subprocess
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from physreflect_ros.bag.plain import from_rosbags, to_rosbags
from physreflect_ros.bag.typestore import typestore
from physreflect_ros.monitor.foxglove_bridge import SUMMARY_TOPIC, FoxgloveBridge

CLIENT = Path(__file__).resolve().parent / "ws_protocol_client"
STORE = typestore()
STATUS_T = "physreflect_msgs/msg/EpisodeStatus"
GUIDANCE_T = "physreflect_msgs/msg/Guidance"
STATUS = "/physreflect/episode_status"
GUIDANCE = "/physreflect/guidance"


def _need_client() -> str:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (apt-get install nodejs npm, then make setup): the npm client cannot run")
    if not (CLIENT / "node_modules" / "@foxglove" / "ws-protocol").is_dir():
        pytest.skip(f"the npm client is not installed: npm ci --prefix {CLIENT} (make setup does it when npm exists)")
    return node


def _run_client(node: str, url: str, subprotocol: str, topics: list[str], seconds: float,
                while_running: Any = None) -> tuple[int, list[dict[str, Any]]]:
    proc = subprocess.Popen([node, str(CLIENT / "client.js"), url, subprotocol, ",".join(topics), str(seconds)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()
    feeder = None
    if while_running is not None:
        feeder = threading.Thread(target=while_running, args=(stop,), daemon=True)
        feeder.start()
    try:
        out, err = proc.communicate(timeout=seconds + 20)
    finally:
        stop.set()
        if feeder is not None:
            feeder.join(5)
    events = [json.loads(line) for line in out.splitlines() if line.strip()]
    assert proc.returncode in (0, 2, 3), f"client crashed ({proc.returncode}): {err[-2000:]}"
    return proc.returncode, events


def test_the_default_ws_protocol_subprotocol_is_refused_as_the_docs_say() -> None:
    node = _need_client()
    bridge = FoxgloveBridge(port=0)
    try:
        code, events = _run_client(node, bridge.url, "foxglove.websocket.v1", [SUMMARY_TOPIC], 10)
    finally:
        bridge.close()
    assert code == 3 and events[-1] == {"event": "refused", "status": 400}, events
    doc = (Path(__file__).resolve().parents[2] / "foxglove" / "README.md").read_text()
    assert "@foxglove/ws-protocol" in doc and "foxglove.websocket.v1" in doc


def test_the_npm_client_gets_channels_live_messages_and_the_latched_status() -> None:
    node = _need_client()
    status = {"episode_id": 4, "event": 1, "seed": 9, "task": "drawer_cycle", "variant": "full", "step_id": 37,
              "stage_names": ["open", "place", "close"], "stages_done": [True, False, False], "stage_index": 1,
              "driver_state": "running"}
    bridge = FoxgloveBridge(port=0)

    def feed(stop: threading.Event) -> None:
        # live traffic after the client connected; the server applies a subscription asynchronously
        step = 0
        while not stop.is_set():
            g = {"episode_id": 4, "step_id": step, "token": "reduce_force", "token_id": 2, "text": "press gently",
                 "source": "reflector", "delta_norm": 2.5, "tau_delta": 1.0, "confidence": 0.75,
                 "temperature_scale": 1.0}
            data = bytes(STORE.serialize_cdr(to_rosbags(g, GUIDANCE_T, STORE), GUIDANCE_T))
            bridge.publish(GUIDANCE, GUIDANCE_T, data, 2_000_000_000 + step)
            step += 1
            time.sleep(0.05)

    try:
        bridge.add_topic(GUIDANCE, GUIDANCE_T)
        # the episode's last event, before the client connected: the bridge must replay it
        bridge.publish(STATUS, STATUS_T, bytes(STORE.serialize_cdr(to_rosbags(status, STATUS_T, STORE), STATUS_T)),
                       7_000)
        code, events = _run_client(node, bridge.url, "foxglove.sdk.v1", [STATUS, GUIDANCE], 20, feed)
    finally:
        bridge.close()
    assert code == 0, events[-5:]
    kinds = [e["event"] for e in events]
    assert kinds[:2] == ["open", "serverInfo"] and events[0]["protocol"] == "foxglove.sdk.v1", events[:3]
    channels = {e["topic"]: e for e in events if e["event"] == "advertise"}
    for topic, schema in ((STATUS, STATUS_T), (GUIDANCE, GUIDANCE_T)):
        ch = channels[topic]
        assert (ch["encoding"], ch["schemaName"], ch["schemaEncoding"]) == ("cdr", schema, "ros2msg"), ch
    first = {}
    for e in events:
        if e["event"] == "message":
            first.setdefault(e["topic"], e)
    got = from_rosbags(STORE.deserialize_cdr(base64.b64decode(first[STATUS]["data"]), STATUS_T), STORE)
    assert first[STATUS]["timestamp"] == "7000"
    assert (got["episode_id"], got["step_id"], got["variant"]) == (4, 37, "full")
    assert [bool(x) for x in got["stages_done"]] == [True, False, False]
    g = from_rosbags(STORE.deserialize_cdr(base64.b64decode(first[GUIDANCE]["data"]), GUIDANCE_T), STORE)
    assert g["token"] == "reduce_force" and int(first[GUIDANCE]["timestamp"]) == 2_000_000_000 + g["step_id"]
    assert not [e for e in events if e["event"] == "error"], events
