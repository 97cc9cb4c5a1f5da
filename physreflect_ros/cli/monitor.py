"""`physreflect monitor`: join a running graph from a second terminal and watch its decisions live.

Shows per-step min/median energy against tau_E, acceptance and resample rates, ||delta|| against
tau_delta, guidance tokens as they fire, episode/stage/success, the decision rate in Hz, per-node
latency, and warns when a topic goes silent. `--duration S --json` prints a summary instead (for
scripts and tests); `--foxglove` also serves the topics over the Foxglove WebSocket protocol on
127.0.0.1 (open ws://127.0.0.1:PORT in Foxglove, with the layout foxglove/physreflect_layout.json).
Join the graph's domain with --domain-id (or ROS_DOMAIN_ID); discovery stays on loopback.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import time
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `monitor` subcommand."""
    from physreflect_ros.monitor.aggregate import DEFAULT_TOPICS
    from physreflect_ros.monitor.foxglove_bridge import DEFAULT_PORT

    p = subparsers.add_parser("monitor", help="live dashboard of a running graph (energy, discrepancy, guidance)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the graph to join")
    p.add_argument("--topics", nargs="+", default=list(DEFAULT_TOPICS), metavar="TOPIC",
                   help="topics to watch (default: the decision topics, no camera images)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0 = until Ctrl-C)")
    p.add_argument("--json", action="store_true", help="no dashboard: print a JSON summary at the end")
    p.add_argument("--no-steps", action="store_true", help="leave the per-step rows out of the JSON summary")
    p.add_argument("--silence", type=float, default=2.0, help="warn when a per-step topic is silent this long (s)")
    p.add_argument("--refresh", type=float, default=4.0, help="dashboard refreshes per second")
    p.add_argument("--foxglove", action="store_true",
                   help="also serve the topics over the Foxglove WebSocket protocol on 127.0.0.1")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"Foxglove server port (default {DEFAULT_PORT})")
    p.set_defaults(func=run)


def _say(msg: str) -> None:
    print(f"[monitor] {msg}", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    """Run the monitor until --duration, Ctrl-C or SIGTERM; exit 0."""
    from physreflect_ros.monitor.node import topic_type
    from physreflect_ros.rosenv import RosEnvError, apply_ros_env

    try:
        domain = apply_ros_env(args.domain_id)
        topics = ["/" + t.lstrip("/") for t in args.topics]
        for t in topics:
            topic_type(t)
    except (RosEnvError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.duration < 0 or args.refresh <= 0 or args.silence <= 0:
        print("error: --duration must be >= 0, --refresh and --silence > 0", file=sys.stderr)
        return 2

    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from physreflect_ros.monitor.aggregate import MonitorState
    from physreflect_ros.monitor.node import MonitorNode

    stop = {"flag": False}

    def _stop(_signum: int, _frame: Any) -> None:
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    bridge = None
    if args.foxglove:
        from physreflect_ros.monitor.foxglove_bridge import FoxgloveBridge

        try:
            bridge = FoxgloveBridge(args.port)
        except Exception as exc:  # port in use, ...: say so, no traceback
            print(f"error: cannot start the Foxglove server on 127.0.0.1:{args.port}: {exc}", file=sys.stderr)
            return 1
        _say(f"Foxglove WebSocket server on {bridge.url}")
    clock = time.monotonic
    state = MonitorState(topics, silence_s=args.silence, start=clock())
    rclpy.init(domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = MonitorNode(state, sink=None if bridge is None else bridge.publish, clock=clock)
    if bridge is not None:
        for t, ty in node.types.items():
            bridge.add_topic(t, ty)
    # SingleThreadedExecutor: rclpy.experimental.EventsExecutor (Jazzy 7.1.6) fails in spin_once with
    # "SystemError: null argument to internal routine" once a raw subscription delivers
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    _say(f"watching {len(topics)} topics on ROS_DOMAIN_ID={domain} (loopback discovery)")
    end = state.start + args.duration if args.duration > 0 else math.inf
    try:
        if args.json:
            _loop(executor, node, state, end=end, stop=stop, bridge=bridge, tick=None)
        else:
            _dashboard(executor, node, state, end=end, stop=stop, bridge=bridge, domain=domain, refresh=args.refresh)
    finally:
        summary = state.summary(clock(), steps=not args.no_steps)
        summary["process_cpu_s"] = round(time.process_time(), 3)
        summary["domain_id"] = domain
        executor.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown()
        if bridge is not None:
            bridge.close()
        for s, h in old.items():
            signal.signal(s, h)
    if args.json:
        print(json.dumps(summary, indent=2, default=_json_default))
    return 0


def _json_default(x: Any) -> Any:
    try:
        return float(x)
    except (TypeError, ValueError):
        return str(x)


def _loop(executor: Any, node: Any, state: Any, *, end: float, stop: dict[str, bool], bridge: Any,
          tick: Any, period: float = 0.25) -> None:
    """Spin until `end` or a signal; call tick() about every `period` s, publish the summary to Foxglove at 1 Hz."""
    matched = False
    next_tick = next_summary = time.monotonic()
    while not stop["flag"]:
        now = time.monotonic()
        if now >= end:
            break
        executor.spin_once(timeout_sec=min(0.05, max(0.0, end - now)))
        now = time.monotonic()
        if not matched and now >= next_tick:
            pubs = node.matched()
            if all(n > 0 for n in pubs.values()):
                matched = True
                _say(f"ready: publishers matched on all {len(pubs)} topics")
        if now >= next_tick:
            next_tick = now + period
            if tick is not None:
                tick(now)
        if bridge is not None and now >= next_summary:
            next_summary = now + 1.0
            bridge.publish_summary(state.summary(now, steps=False), time.time_ns())


def _dashboard(executor: Any, node: Any, state: Any, *, end: float, stop: dict[str, bool], bridge: Any,
               domain: int, refresh: float) -> None:
    from rich.console import Console
    from rich.live import Live

    from physreflect_ros.monitor.dashboard import render

    url = None if bridge is None else bridge.url
    console = Console()
    with Live(render(state, time.monotonic(), domain_id=domain, foxglove_url=url), console=console,
              refresh_per_second=refresh, screen=False, transient=False) as live:
        def tick(now: float) -> None:
            live.update(render(state, now, domain_id=domain, foxglove_url=url))

        _loop(executor, node, state, end=end, stop=stop, bridge=bridge, tick=tick, period=1.0 / refresh)
