"""`physreflect replay`: recorded bags -> D_fail (transitions whose ||delta|| exceeded tau_delta)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `replay` subcommand."""
    p = subparsers.add_parser("replay", help="replay bags into the failure dataset D_fail", description=__doc__)
    add_arguments(p)
    p.add_argument("--bench", action="store_true",
                   help="also time a bare rosbags read + deserialize of the same bags and print both rates "
                        "(also: physreflect bench replay)")
    p.set_defaults(func=run)


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of replay (shared with `physreflect bench replay`)."""
    p.add_argument("paths", nargs="+", type=Path, help="bag folders, .mcap files, or folders of bags")
    p.add_argument("--out", type=Path, required=True, help="output folder (must be new or empty)")
    p.add_argument("--tau-delta", type=float, default=None,
                   help="tolerance on the recorded ||delta|| (default: the tau_delta recorded with each step)")
    p.add_argument("--flagged", action="store_true",
                   help="take the recorded discrepancy verdict (global norm or any state block over its tolerance, "
                        "what triggers the reflector) instead of the global ||delta|| > tau_delta alone")
    p.add_argument("--repair", action="store_true", help="finalize killed/truncated bags in place first")
    p.add_argument("--shard-size", type=int, default=5000, help="records per npz shard (bounds memory)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the report as JSON")


def bare_read_rate(paths: list[Path]) -> tuple[int, float]:
    """Transitions and seconds for rosbags' Reader reading and deserializing every Transition."""
    import time

    from rosbags.rosbag2 import Reader

    from physreflect_ros.bag.dataset import find_bags
    from physreflect_ros.bag.typestore import typestore

    store = typestore()
    n = 0
    t0 = time.perf_counter()
    for bag in sorted(find_bags(paths)):
        with Reader(bag) as r:
            conns = [c for c in r.connections if c.msgtype == "physreflect_msgs/msg/Transition"]
            for _c, _t, raw in r.messages(connections=conns):
                store.deserialize_cdr(raw, "physreflect_msgs/msg/Transition")
                n += 1
    return n, time.perf_counter() - t0


def run(args: argparse.Namespace) -> int:
    """Build D_fail; damaged bags are reported, never fatal."""
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.failures import build_d_fail

    if args.tau_delta is not None and not args.tau_delta >= 0:
        print(f"error: --tau-delta must be >= 0, got {args.tau_delta}", file=sys.stderr)
        return 2
    if args.flagged and args.tau_delta is not None:
        print("error: --flagged uses the recorded verdict; it cannot be combined with --tau-delta", file=sys.stderr)
        return 2
    try:
        report = build_d_fail(args.paths, args.out, tau_delta=args.tau_delta, repair=args.repair,
                              shard_size=args.shard_size, progress=not args.no_progress, flagged=args.flagged)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    out = report.to_dict()
    if args.bench:
        n, secs = bare_read_rate(args.paths)
        ours = report.transitions / report.wall_s if report.wall_s else 0.0
        bare = n / secs if secs else 0.0
        out["bench"] = {"replay_transitions_per_s": round(ours, 1), "bare_rosbags_transitions_per_s": round(bare, 1),
                        "ratio": round(ours / bare, 3) if bare else None}
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    if args.bench:
        b = out["bench"]
        print(f"replay {b['replay_transitions_per_s']} transitions/s vs bare rosbags read "
              f"{b['bare_rosbags_transitions_per_s']} transitions/s: ratio {b['ratio']} (target >= 0.5)")
    for b in report.bags:
        note = f" -- {b['error']}" if b["error"] else ""
        print(f"{b['bag']}: {b['transitions']} transitions, {b['failures']} failures{note}")
    print(f"D_fail: {report.failures} failures of {report.transitions} transitions "
          f"({report.unscored} without a prediction) in {report.wall_s:.2f} s -> {args.out}")
    return 0
