"""`physreflect monitor --duration 10 --json` in its own process against a live graph, checked against the bag."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import rclpy

from physreflect_ros.graph.launcher import Launcher
from physreflect_ros.graph.specs import graph_specs
from physreflect_ros.monitor.aggregate import DEFAULT_TOPICS, summarize_bag
from physreflect_ros.nodes.episode_client import EpisodeClient
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph


def test_monitor_summary_equals_the_bag_of_the_same_run(tiny_models: Path, tmp_path: Path,
                                                        ros_environ: dict[str, str]) -> None:
    domain = pick_domain_id(os.getpid() + 173)
    bag = tmp_path / "bag"
    launcher = Launcher(graph_specs(task="drawer_cycle", variant="full", models_dir=tiny_models, bag_path=bag),
                        log_dir=tmp_path / "logs", domain_id=domain)
    exe = Path(sys.executable).with_name("physreflect")
    launcher.start()
    proc = None
    try:
        rclpy.init(domain_id=domain)
        client = EpisodeClient("monitor_test_client")
        client.wait_for_graph(launcher.poll, settle_s=0.0)
        # the monitor in a second process, as a user's second terminal would run it
        proc = subprocess.Popen([str(exe), "monitor", "--duration", "10", "--json", "--domain-id", str(domain)],
                                env=ros_environ, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        ready = threading.Event()
        err: list[str] = []

        def _read() -> None:
            assert proc is not None and proc.stderr is not None
            for line in proc.stderr:
                err.append(line)
                if "ready:" in line:
                    ready.set()

        threading.Thread(target=_read, daemon=True).start()
        client.spin_until(lambda: ready.is_set() or proc.poll() is not None, 9, "the monitor to join", launcher.poll)
        assert ready.is_set(), "".join(err)
        end = time.monotonic() + 0.5
        client.spin_until(lambda: time.monotonic() > end, 5, "the monitor's readers to match")
        outcome = client.run_episode(1, 11, task="drawer_cycle", max_steps=20, timeout_s=60, alive=launcher.poll)
        assert outcome.steps == 20
        out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, "".join(err)[-3000:]
        client.destroy_node()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        rclpy.try_shutdown()
        launcher.stop()
    live = json.loads(out)
    assert live["elapsed_s"] >= 10.0
    recorded = summarize_bag(bag, DEFAULT_TOPICS)
    # the same counts on every topic the monitor watched, nothing lost
    assert {t: v["count"] for t, v in live["topics"].items()} == {t: v["count"] for t, v in recorded["topics"].items()}
    assert all(v["lost"] == 0 for v in live["topics"].values())
    assert live["topics"]["/physreflect/transition"]["count"] == 20
    # the same min (and median) energies, step by step and attempt by attempt, and the same discrepancies
    assert live["steps"] == recorded["steps"]
    assert live["energy"] == recorded["energy"]
    assert live["discrepancy"] == recorded["discrepancy"]
    assert live["guidance"]["tokens"] == recorded["guidance"]["tokens"]
    assert [e["episode_id"] for e in live["episodes"]] == [1] and live["episodes"][0]["done"]
    assert live["episodes"][0]["steps"] == recorded["episodes"][0]["steps"] == 20
    assert live["decision_rate_mean_hz"] > 0


@pytest.mark.slow
def test_bench_graph_with_monitor_prints_both_rates_and_the_monitor_keeps_up(tiny_models: Path,
                                                                            ros_environ: dict[str, str]) -> None:
    exe = Path(sys.executable).with_name("physreflect")
    env = dict(ros_environ, ROS_DOMAIN_ID=str(pick_domain_id(os.getpid() + 229)))
    proc = subprocess.run([str(exe), "bench", "graph", "--monitor", "--models", str(tiny_models), "--episodes", "1",
                           "--max-steps", "15", "--json"], env=env, capture_output=True, text=True, timeout=300,
                          check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    mon = json.loads(proc.stdout)["monitor"]
    assert mon["without"]["steps"] == mon["with"]["steps"] == mon["without_after"]["steps"] == 15
    assert all(mon[k]["steps_per_s"] > 0 for k in ("without", "with", "without_after"))
    # it saw every transition of the pass it was attached to, and lost nothing
    assert mon["monitor_transitions"] == 15 and mon["monitor_lost"] == 0 and mon["monitor_exit_code"] == 0
