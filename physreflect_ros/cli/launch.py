"""`physreflect launch`: start every node of the graph as its own process and supervise them.

Each node runs with `--ros-args --params-file params/<node>.yaml [--params-file FILE ...]`. The
status table is printed every `--status-every` seconds; Ctrl-C or SIGTERM stops all nodes cleanly
(SIGINT, then SIGKILL after a timeout). A node that dies is reported with its exit code and last
log lines, then the graph stops, the node restarts, or the graph carries on, per --on-death.
Start episodes from another terminal with `physreflect run`-style EpisodeCommands, or with
`physreflect launch --episodes N` to have this command start them.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `launch` subcommand."""
    from physreflect_ros.cli.run import add_graph_arguments

    p = subparsers.add_parser("launch", help="start the node graph (one process per node) and supervise it",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_graph_arguments(p)
    p.add_argument("--bag", type=Path, default=None, help="bag folder for the recorder (default bags/run_<time>)")
    p.add_argument("--no-record", action="store_true", help="do not start the recorder")
    p.add_argument("--status-every", type=float, default=10.0, help="seconds between status tables (0 = never)")
    p.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0 = until Ctrl-C)")
    p.add_argument("--max-restarts", type=int, default=3, help="restarts per node under --on-death restart")
    p.set_defaults(func=run)


def _table(rows: list[dict[str, object]], rss: dict[str, float | None]) -> str:
    lines = [f"{'node':20s} {'pid':>7s} {'state':8s} {'exit':>5s} {'restarts':>8s} {'uptime':>8s} {'peak MB':>8s}"]
    for r in rows:
        mb = rss.get(str(r["name"]))
        lines.append(
            f"{r['name']!s:20s} {r['pid']!s:>7s} {'alive' if r['alive'] else 'dead':8s} {r['exit_code']!s:>5s} "
            f"{r['restarts']!s:>8s} {r['uptime_s']!s:>8s} {'' if mb is None else f'{mb:.0f}':>8s}"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Supervise the graph until Ctrl-C, --duration, or a node death under --on-death stop."""
    from physreflect_ros.cli.run import policy_args, policy_overrides
    from physreflect_ros.graph.launcher import Launcher, LaunchError
    from physreflect_ros.graph.specs import graph_specs

    bag = args.bag or Path("bags") / f"run_{time.strftime('%Y%m%d_%H%M%S')}"
    specs = graph_specs(task=args.task, variant=args.variant, models_dir=args.models, bag_path=bag,
                        disturbances=args.disturb, extra_params_files=args.params, record=not args.no_record,
                        overrides=policy_overrides(*policy_args(args)), bridge=getattr(args, "bridge", None),
                        perception=getattr(args, "perception", None))
    log_dir = args.log_dir or Path("logs") / time.strftime("%Y%m%d_%H%M%S")
    launcher = Launcher(specs, log_dir=log_dir, domain_id=args.domain_id, on_death=args.on_death,
                        max_restarts=args.max_restarts)
    print(f"[launch] {len(specs)} nodes, ROS_DOMAIN_ID={launcher.domain_id} (loopback only), logs in {log_dir}",
          flush=True)
    if not args.no_record:
        print(f"[launch] recording to {bag}", flush=True)
    launcher.start()
    start = time.monotonic()
    last = [start]

    def until() -> bool:
        now = time.monotonic()
        if args.status_every > 0 and now - last[0] >= args.status_every:
            last[0] = now
            print(_table(launcher.status(), launcher.peak_rss_mb()), flush=True)
        return args.duration > 0 and now - start >= args.duration

    code = 0
    try:
        print(_table(launcher.status(), launcher.peak_rss_mb()), flush=True)
        launcher.spin(until=until)
    except LaunchError as exc:
        print(f"[launch] stopping the graph: {exc}", file=sys.stderr, flush=True)
        code = 1
    finally:
        codes = launcher.stop()
        print(f"[launch] stopped; exit codes: {codes}", flush=True)
    return code
