"""Camera perception through the graph: frames recorded and read back, the same episode as in-process, bad frames.

The graph renders the RGB-D camera in arm_driver with every observation and estimates the objects in
perception_state; the in-process runner does both in one process (sim.env, perception 'camera').
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy

from physreflect_ros.bag.reader import is_finalized, read_metadata
from physreflect_ros.graph.launcher import Launcher
from physreflect_ros.graph.specs import CAMERA_RECORD_STRIDE, graph_specs
from physreflect_ros.nodes.episode_client import EpisodeClient
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
CAMERA_TOPICS = ("/camera/overhead/color/image_raw", "/camera/overhead/aligned_depth_to_color/image_raw",
                 "/camera/overhead/color/camera_info")


def _domain(k: int) -> int:
    return pick_domain_id(os.getpid() + 31 * k)


def test_camera_run_records_frames_an_independent_reader_decodes_and_equals_in_process(
        tiny_models: Path, tmp_path: Path, ros_environ: dict[str, str]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from test_graph import _assert_same_transitions, _decode, _in_process

    from physreflect_ros.graph.episode import episode_seed
    from physreflect_ros.sim.camera import camera_model
    from physreflect_ros.sim.env import make_env

    task, steps = "table_busy", 25
    bag = tmp_path / "cam"
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run(
        [str(exe), "run", "--models", str(tiny_models), "--task", task, "--variant", "base", "--perception",
         "camera", "--episodes", "1", "--seed", "3", "--max-steps", str(steps), "--bag", str(bag), "--json",
         "--domain-id", str(_domain(1))],
        env=ros_environ, capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, f"run exited {proc.returncode}\nstderr:\n{proc.stderr[-3000:]}"
    episode = json.loads(proc.stdout)["episodes"][0]
    # the episode record says why it ended (and the run's stderr what the driver held for), should it end early
    assert episode["steps"] == steps, f"{episode}\nstderr:\n{proc.stderr[-3000:]}"
    assert is_finalized(bag)
    meta = read_metadata(bag)
    assert meta is not None
    counts = json.loads(meta["custom_data"]["physreflect.topic_counts"])
    # nothing lost on the reliable topics (the best-effort sensor streams may drop one under the rendering load)
    best_effort = {"/joint_states", "/wrist_wrench", "/object_poses"}
    assert not {t: c["lost"] for t, c in counts.items() if c["lost"] and t not in best_effort}
    observations = counts["/physreflect/observation"]["written"]
    for topic in CAMERA_TOPICS:  # every CAMERA_RECORD_STRIDE-th frame of one per observation
        assert counts[topic]["written"] == (observations - 1) // CAMERA_RECORD_STRIDE + 1, topic
    assert counts["/camera/overhead/tag_map"]["written"] == 1 and counts["/camera/overhead/pose"]["written"] == 1
    # the camera's own estimates, one PoseArray per frame (best effort: most of them)
    assert counts["/perception/object_poses"]["written"] >= observations // 2

    # an independent reader (mcap + mcap_ros2) decodes the first frame; it is the scene's step 0
    seed = episode_seed(3, task, 0)
    env = make_env(task, seed, perception="camera")
    env.reset()
    assert env.last_frame is not None
    first: dict[str, object] = {}
    with next(bag.glob("*.mcap")).open("rb") as f:
        for _s, channel, _m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=[*CAMERA_TOPICS, "/camera/overhead/tag_map", "/perception/object_poses"]):
            first.setdefault(channel.topic, msg)
    rgb_m, depth_m, info = (first[t] for t in CAMERA_TOPICS)
    assert (rgb_m.encoding, depth_m.encoding) == ("rgb8", "32FC1")
    rgb = np.frombuffer(bytes(rgb_m.data), np.uint8).reshape(rgb_m.height, rgb_m.width, 3)
    depth = np.frombuffer(bytes(depth_m.data), np.float32).reshape(depth_m.height, depth_m.width)
    assert np.array_equal(rgb, env.last_frame.rgb)
    assert np.allclose(depth, env.last_frame.depth)
    assert np.allclose(np.asarray(info.k).reshape(3, 3), camera_model(env.physics, "overhead", info.width,
                                                                       info.height).k)
    est = first["/perception/object_poses"]
    truth = env.physics.data.body("target").xpos
    assert np.linalg.norm([est.poses[0].position.x - truth[0], est.poses[0].position.y - truth[1],
                           est.poses[0].position.z - truth[2]]) < 0.005
    tags = json.loads(first["/camera/overhead/tag_map"].data)
    assert tags["entities"][0]["name"] == "target" and len(tags["tags"]) % 6 == 0
    env.close()
    # and the whole episode is the in-process camera runner's, transition for transition
    _assert_same_transitions(_decode(bag, "/physreflect/transition"),
                             _in_process(tiny_models, "base", task, seed, steps, perception="camera"))


def test_malformed_frames_are_refused_and_a_missing_camera_info_holds_the_driver(
        tiny_models: Path, tmp_path: Path) -> None:
    from physreflect_msgs.msg import EpisodeCommand
    from sensor_msgs.msg import CameraInfo, Image

    from physreflect_ros.nodes.common import RELIABLE_QOS

    nowhere = "camera/overhead/no_info_here"
    specs = graph_specs(task="shelf_insert", variant="base", models_dir=tiny_models, bag_path=tmp_path / "bag",
                        perception="camera", overrides={
                            "perception_state": {"camera_info_topic": nowhere, "frame_wait_s": 0.5},
                            "arm_driver": {"watchdog_timeout_s": 0.5}})
    domain = _domain(2)
    launcher = Launcher(specs, log_dir=tmp_path / "logs", domain_id=domain, on_death="ignore")
    launcher.start()
    try:
        rclpy.init(domain_id=domain)
        client = EpisodeClient("camera_test_client")
        try:
            client.wait_for_graph(launcher.poll)
            rgb_pub = client.create_publisher(Image, "camera/overhead/color/image_raw", RELIABLE_QOS)
            depth_pub = client.create_publisher(Image, "camera/overhead/aligned_depth_to_color/image_raw", RELIABLE_QOS)
            info_pub = client.create_publisher(CameraInfo, nowhere, RELIABLE_QOS)
            time.sleep(1.0)  # discovery
            bad = []
            m = Image(encoding="mono16", height=4, width=4, step=8, data=bytes(32))
            bad.append((rgb_pub, m))
            bad.append((rgb_pub, Image(encoding="rgb8", height=4, width=4, step=12, data=bytes(40))))
            nan = np.full((4, 4), np.nan, np.float32)
            bad.append((depth_pub, Image(encoding="32FC1", height=4, width=4, step=16, data=nan.tobytes())))
            bad.append((info_pub, CameraInfo(width=4, height=4, d=[0.1, 0.0, 0.0, 0.0, 0.0],
                                             k=[100.0, 0, 2, 0, 100.0, 2, 0, 0, 1])))
            for pub, msg in bad:
                pub.publish(msg)
            client.pub.publish(client.command(EpisodeCommand.COMMAND_START, 1, seed=4, max_steps=20))

            def holding() -> bool:
                s = client.status.get(1)
                return s is not None and s.driver_state.startswith("holding")
            client.spin_until(holding, 60, "the driver to hold: no state without a CameraInfo", launcher.poll)
            end = time.monotonic() + 1.0
            client.spin_until(lambda: time.monotonic() > end, 5, "the log lines")
            assert all(n.alive for n in launcher.nodes), launcher.status()
        finally:
            client.destroy_node()
            rclpy.try_shutdown()
    finally:
        launcher.stop()
    log = (tmp_path / "logs" / "perception_state.log").read_text()
    assert "no complete camera frame (got ['depth', 'rgb'] of rgb, depth, info)" in log
    for reason in ("'mono16' is not supported", "needs 48 bytes, got 40", "100% NaN", "has distortion"):
        assert reason in log, reason
