"""`physreflect bag ...`: inspect, plot, export and repair recordings."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `bag` parser with `info`, `plot`, `export` and `repair`."""
    p = subparsers.add_parser("bag", help="inspect, plot, export and repair MCAP bags", description=__doc__)
    sub = p.add_subparsers(dest="bag_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    info = sub.add_parser("info", help="topics, types, counts, lost messages, whether finalized",
                          description="Summarize a bag; a killed or truncated bag is read as far as it is intact.")
    info.add_argument("path", type=Path, help="bag folder or .mcap file")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)

    plot = sub.add_parser("plot", help="energy vs tau_E and ||delta|| vs tau_delta per step, guidance and stages",
                          description="One column per episode (or the chosen ones): min/median energy per step "
                                      "against tau_E, ||delta|| against tau_delta, guidance events and stage "
                                      "changes marked.")
    plot.add_argument("path", type=Path, help="bag folder or .mcap file")
    plot.add_argument("--out", type=Path, required=True, help="image to write (.png, .svg, .pdf)")
    plot.add_argument("--episode", type=int, action="append", default=None,
                      help="episode id to plot (repeatable; default all)")
    plot.add_argument("--linear", action="store_true", help="linear energy axis (default log)")
    plot.add_argument("--json", action="store_true", help="print JSON")
    plot.set_defaults(func=_plot)

    exp = sub.add_parser("export", help="one topic as CSV or Parquet, or the episodes as a LeRobotDataset",
                         description="Export one topic: log_time_ns, then every field flattened with dots; "
                                     "sequences are list columns (Parquet) or JSON lists (CSV). With --format "
                                     "lerobot: every episode (one frame per decision step, camera images as "
                                     "video) as a LeRobotDataset v3.0 folder, which LeRobotDataset(repo_id, "
                                     "root=OUT) loads; PATH may also be a folder of bags.")
    exp.add_argument("path", type=Path, help="bag folder or .mcap file")
    exp.add_argument("--topic", default=None, help="topic, e.g. /physreflect/energy (csv and parquet)")
    exp.add_argument("--format", choices=("csv", "parquet", "lerobot"), default="csv",
                     help="output format (default csv)")
    exp.add_argument("--out", type=Path, default=None,
                     help="output file (default <bag>_<topic>.<format>); lerobot: a new folder (default <bag>_lerobot)")
    exp.add_argument("--fps", type=int, default=None,
                     help="lerobot: frames per second (default 10 / execute_steps: the policy acts at 10 Hz)")
    exp.add_argument("--vcodec", choices=("libsvtav1", "h264"), default="libsvtav1",
                     help="lerobot: video codec of the camera images (default libsvtav1, AV1 as LeRobot writes)")
    exp.add_argument("--json", action="store_true", help="print JSON")
    exp.set_defaults(func=_export)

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
        episodes = _EpisodeTally()
        for m in iter_messages(args.path, report=report):
            types.setdefault(m.topic, m.typename)
            episodes.add(m)
            first = m.log_time if first is None else min(first, m.log_time)
            last = m.log_time if last is None else max(last, m.log_time)
        meta = read_metadata(args.path) if args.path.is_dir() else None
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    counts = {}
    if meta and meta.get("custom_data") and "physreflect.topic_counts" in meta["custom_data"]:
        counts = json.loads(meta["custom_data"]["physreflect.topic_counts"])
    out: dict[str, Any] = {
        "path": str(args.path),
        "finalized": finalized,
        "duration_s": 0.0 if first is None or last is None else round((last - first) / 1e9, 3),
        "messages": report.messages,
        "topics": {t: {"type": types[t], "count": n, **({"lost": counts[t].get("lost")} if t in counts else {})}
                   for t, n in sorted(report.per_topic.items())},
        "episodes": episodes.rows(),
        "damage": report.error,
        "recoverable_messages": report.messages,
        "recoverable_bytes": report.bytes_read if report.error else report.bytes_total,
        "bytes": report.bytes_total,
    }
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{out['path']}: {'finalized' if finalized else 'NOT finalized'}, {out['messages']} messages, "
          f"{out['duration_s']} s")
    for t, v in out["topics"].items():
        lost = f", lost {v['lost']}" if v.get("lost") is not None else ""
        print(f"  {t:40s} {v['type']:40s} {v['count']:8d}{lost}")
    for e in out["episodes"]:
        result = "SUCCESS" if e["success"] else (e["termination_reason"] or ("failure" if e["done"] else "not ended"))
        print(f"  episode {e['episode_id']}: {e['task']} ({e['variant']}) seed {e['seed']}, {e['steps']} steps, "
              f"{result}")
    if not finalized:
        pct = 100.0 * out["recoverable_bytes"] / out["bytes"] if out["bytes"] else 0.0
        stopped = f"; reading stopped: {report.error}" if report.error else ""
        print(f"  recoverable: {report.messages} messages ({pct:.0f}% of {out['bytes']} bytes){stopped}")
        print(f"  run `physreflect bag repair {args.path}` to finalize it")
    return 0


class _EpisodeTally:
    """Episodes of a bag from its EpisodeStatus and Transition messages (the only ones decoded)."""

    TOPICS = ("/physreflect/episode_status", "/physreflect/transition")

    def __init__(self) -> None:
        self.eps: dict[int, dict[str, Any]] = {}
        self.store: Any = None

    def add(self, m: Any) -> None:
        if m.topic not in self.TOPICS:
            return
        if self.store is None:
            from physreflect_ros.bag.typestore import typestore

            self.store = typestore()
        try:
            from physreflect_ros.bag.typestore import store_for

            msg: Any = store_for(m).deserialize_cdr(m.data, m.typename)
        except Exception:  # a bag from elsewhere with another definition: no episode rows, no crash
            return
        eid = int(msg.episode_id)
        if eid == 0:
            return
        e = self.eps.setdefault(eid, {"episode_id": eid, "task": "", "variant": "", "seed": None, "steps": 0,
                                      "success": False, "done": False, "termination_reason": ""})
        e["task"] = e["task"] or str(msg.task)
        e["variant"] = e["variant"] or str(msg.variant)
        if m.topic == self.TOPICS[0]:
            e["seed"] = int(msg.seed)
            e["steps"] = max(e["steps"], int(msg.step_id))
            if msg.done:
                e["done"], e["success"] = True, bool(msg.success)
                e["termination_reason"] = str(msg.termination_reason)
        else:
            e["steps"] = max(e["steps"], int(msg.step_id) + 1)
            e["success"] = e["success"] or bool(msg.success)
            e["done"] = e["done"] or bool(msg.done)

    def rows(self) -> list[dict[str, Any]]:
        return [self.eps[k] for k in sorted(self.eps)]


def _plot(args: argparse.Namespace) -> int:
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.plot import plot_bag

    try:
        res = plot_bag(args.path, args.out, episodes=args.episode, log_energy=not args.linear)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        eps = ", ".join(f"{e} ({v['steps']} steps, {v['guidance']} guidance)" for e, v in res["per_episode"].items())
        print(f"wrote {res['out']}: episodes {eps}" + (f"; bag damaged: {res['damage']}" if res["damage"] else ""))
    return 0


def _export(args: argparse.Namespace) -> int:
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.export import export_topic

    if args.format == "lerobot":
        return _export_lerobot(args)
    if args.topic is None:
        print(f"error: --format {args.format} exports one topic: pass --topic (`physreflect bag info "
              f"{args.path}` lists them)", file=sys.stderr)
        return 2
    try:
        res = export_topic(args.path, args.topic, args.format, args.out)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"wrote {res['out']}: {res['rows']} rows of {res['topic']}, {len(res['columns'])} columns"
              + (f"; bag damaged: {res['damage']}" if res["damage"] else ""))
    return 0


def _export_lerobot(args: argparse.Namespace) -> int:
    from physreflect_ros.bag.errors import BagError
    from physreflect_ros.bag.lerobot import LeRobotConfig, export_lerobot, summary_lines

    out = args.out
    if out is None:
        base = args.path if args.path.is_dir() else args.path.parent
        out = base.parent / f"{base.name}_lerobot"
    try:
        rep = export_lerobot([args.path], out, LeRobotConfig(fps=args.fps, vcodec=args.vcodec),
                             progress=not args.json)
    except BagError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(rep.as_dict(), indent=2))
    else:
        print("\n".join(summary_lines(rep)))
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
