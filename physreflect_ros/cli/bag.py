"""`physreflect bag ...`: inspect and repair recordings."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `bag` parser with `info` and `repair`."""
    p = subparsers.add_parser("bag", help="inspect and repair MCAP bags", description=__doc__)
    sub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    info = sub.add_parser("info", help="topics, types, counts, lost messages, whether finalized",
                          description="Summarize a bag; a killed or truncated bag is read as far as it is intact.")
    info.add_argument("path", type=Path, help="bag folder or .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)

    rep = sub.add_parser("repair", help="finalize a recording that was killed (kill -9, power loss)",
                         description="Recover every complete chunk into a finalized bag; the damaged file is "
                                     "kept as NAME_0.mcap.damaged.")
    rep.add_argument("path", type=Path, help="bag folder")
    rep.add_argument("--force", action="store_true", help="rewrite even a finalized bag")
    rep.add_argument("--json", action="store_true", help="print JSON")
    rep.set_defaults(func=_repair)


def _info(args: argparse.Namespace) -> int:
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.reader import ReadReport, is_finalized, iter_messages, read_metadata

    try:
        finalized = args.path.is_dir() and is_finalized(args.path)
        report = ReadReport(args.path)
        types: dict[str, str] = {}
        first, last = None, None
        for m in iter_messages(args.path, report=report):
            types.setdefault(m.topic, m.typename)
            first = m.log_time if first is None else min(first, m.log_time)
            last = m.log_time if last is None else max(last, m.log_time)
        meta = read_metadata(args.path) if args.path.is_dir() else None
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    counts = {}
    if meta and meta.get("custom_data") and "physreflect.topic_counts" in meta["custom_data"]:
        counts = json.loads(meta["custom_data"]["physreflect.topic_counts"])
    out = {
        "path": str(args.path),
        "finalized": finalized,
        "duration_s": 0.0 if first is None or last is None else round((last - first) / 1e9, 3),
        "messages": report.messages,
        "topics": {t: {"type": types[t], "count": n, **({"lost": counts[t].get("lost")} if t in counts else {})}
                   for t, n in sorted(report.per_topic.items())},
        "damage": report.error,
        "recoverable_messages": report.messages,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['path']}: {'finalized' if finalized else 'NOT finalized'}, {out['messages']} messages, "
          f"{out['duration_s']} s")
    for t, v in out["topics"].items():
        lost = f", lost {v['lost']}" if v.get("lost") is not None else ""
        print(f"  {t:40s} {v['type']:40s} {v['count']:8d}{lost}")
    if not finalized:
        print(f"  recoverable: {report.messages} messages" + (f"; reading stopped: {report.error}" if report.error
                                                               else ""))
        print(f"  run `physreflect bag repair {args.path}` to finalize it")
    return 0


def _repair(args: argparse.Namespace) -> int:
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.repair import repair_bag

    try:
        rep = repair_bag(args.path, force=args.force)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps({"path": str(rep.path), "already_finalized": rep.already_finalized,
                          "recovered": rep.recovered, "per_topic": rep.per_topic, "damage": rep.damage,
                          "backup": None if rep.backup is None else str(rep.backup)}, indent=2))
    else:
        print(rep.summary())
    return 0
