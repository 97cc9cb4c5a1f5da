"""`physreflect bench graph`: decision steps/s through the ROS graph next to the in-process runner.

Runs the same episodes (same seeds, same checkpoints, same variant) twice: in this process with
graph.episode.run_episode, then through the full graph of separate node processes over DDS with
recording on; prints steps/s of each, their ratio, and each node's peak RSS (VmHWM). Figures on a
loaded 2-core machine are noisy: run it on a quiet one and read the ratio, which is measured in one
run.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `bench` subcommand with `graph`."""
    p = subparsers.add_parser("bench", help="benchmarks that print figures (graph throughput, memory)",
                              description=__doc__)
    sub = p.add_subparsers(dest="bench_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    g = sub.add_parser("graph", help="decision steps/s: ROS graph vs in-process, and peak RSS per node",
                       description=__doc__)
    g.add_argument("--task", default="drawer_cycle", help="task (default drawer_cycle)")
    g.add_argument("--variant", default="full", help="variant (default full)")
    g.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    g.add_argument("--episodes", type=int, default=3, help="episodes (default 3)")
    g.add_argument("--seed", type=int, default=100, help="base seed")
    g.add_argument("--max-steps", type=int, default=0, help="step limit per episode (0 = task default)")
    g.add_argument("--monitor", action="store_true", help="also attach `physreflect monitor` (if installed)")
    g.add_argument("--json", action="store_true", help="print JSON")
    g.set_defaults(func=run_graph_bench)


def run_graph_bench(args: argparse.Namespace) -> int:
    """Measure and print."""
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import episode_seed, run_episode
    from physreflect_ros.graph.factory import load_controller

    seeds = [episode_seed(args.seed, args.task, e) for e in range(args.episodes)]
    ctrl = load_controller(args.models, ExecutionConfig(variant=args.variant))
    t0 = time.perf_counter()
    steps_in = 0
    for e, seed in enumerate(seeds):
        r = run_episode(args.task, seed, controller=ctrl, episode_id=e + 1, max_steps=args.max_steps or None)
        steps_in += r.steps
    wall_in = time.perf_counter() - t0

    graph = _graph_run(args, seeds)
    rate_in = steps_in / wall_in
    rate_graph = graph["steps"] / graph["wall_s"] if graph["wall_s"] > 0 else 0.0
    result = {
        "task": args.task, "variant": args.variant, "episodes": args.episodes,
        "in_process": {"steps": steps_in, "wall_s": round(wall_in, 3), "steps_per_s": round(rate_in, 1)},
        "graph": {"steps": graph["steps"], "wall_s": round(graph["wall_s"], 3), "steps_per_s": round(rate_graph, 1),
                  "lost_messages": graph["lost"]},
        "graph_slowdown": round(rate_in / rate_graph, 2) if rate_graph else None,
        "peak_rss_mb": graph["rss"],
        "cpu_s_per_node": graph["cpu"],
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"in-process: {steps_in} decision steps in {wall_in:.2f} s = {rate_in:.1f} steps/s")
        print(f"ROS graph : {graph['steps']} decision steps in {graph['wall_s']:.2f} s = {rate_graph:.1f} steps/s "
              f"(recording on; lost messages: {graph['lost'] or 'none'})")
        print(f"graph is {result['graph_slowdown']}x slower than in-process (target <= 3x, >= 20 steps/s)")
        print("peak RSS per node (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in graph["rss"].items() if v))
        print("CPU s per node during the episodes: " + ", ".join(f"{k} {v}" for k, v in graph["cpu"].items()))
    return 0


def _graph_run(args: argparse.Namespace, seeds: list[int]) -> dict[str, Any]:
    import rclpy

    from physreflect_ros.bag.reader import read_metadata
    from physreflect_ros.graph.launcher import Launcher
    from physreflect_ros.graph.specs import graph_specs
    from physreflect_ros.nodes.episode_client import EpisodeClient

    tmp = Path(tempfile.mkdtemp(prefix="physreflect_bench_"))
    bag = tmp / "bag"
    launcher = Launcher(graph_specs(task=args.task, variant=args.variant, models_dir=args.models, bag_path=bag),
                        log_dir=tmp / "logs")
    launcher.start()
    rss: dict[str, float | None] = {}
    cpu: dict[str, float] = {}
    steps, wall = 0, 0.0
    try:
        rclpy.init(domain_id=launcher.domain_id)
        client = EpisodeClient("bench_client")
        client.spin_until(client.graph_ready, 120, "the graph", launcher.poll)
        client.spin_until(client.recorder_ready, 30, "the recorder", launcher.poll)
        end = time.monotonic() + 1.0
        client.spin_until(lambda: time.monotonic() > end, 5, "discovery to settle")
        cpu0 = launcher.cpu_seconds()
        t0 = time.perf_counter()
        for e, seed in enumerate(seeds):
            o = client.run_episode(e + 1, seed, task=args.task, max_steps=args.max_steps, alive=launcher.poll)
            steps += o.steps
        wall = time.perf_counter() - t0
        cpu1 = launcher.cpu_seconds()
        cpu = {k: round((cpu1[k] or 0.0) - (cpu0[k] or 0.0), 2) for k in cpu1}
        rss = launcher.peak_rss_mb()
        client.destroy_node()
    finally:
        rclpy.try_shutdown()
        launcher.stop()
    meta = read_metadata(bag) or {}
    counts = json.loads((meta.get("custom_data") or {}).get("physreflect.topic_counts", "{}"))
    lost = {t: c["lost"] for t, c in counts.items() if c.get("lost")}
    return {"steps": steps, "wall_s": wall, "rss": rss, "lost": lost, "cpu": cpu}
