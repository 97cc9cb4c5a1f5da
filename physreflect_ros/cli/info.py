"""`physreflect info`: what is installed and how DDS is configured, for bug reports."""

from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import sys


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the `info` subcommand."""
    p = subparsers.add_parser("info", help="show versions, message definitions and the DDS environment")
    p.add_argument("--json", action="store_true", help="print a JSON object instead of text")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the environment report."""
    from physreflect_ros import __version__
    from physreflect_ros.bag.errors import MessageDefinitionError
    from physreflect_ros.bag.typestore import find_msg_dir, message_names

    versions = {}
    for dist in ("ros-jazzy-rclpy", "torch", "mujoco", "numpy", "rosbags", "mcap", "mcap-ros2-support"):
        try:
            versions[dist] = md.version(dist)
        except md.PackageNotFoundError:
            versions[dist] = None
    try:
        msg_dir: str | None = str(find_msg_dir())
        msgs = [n.rsplit("/", 1)[1] for n in message_names()]
    except MessageDefinitionError as exc:
        msg_dir, msgs = None, [f"error: {exc}"]
    report = {
        "physreflect_ros": __version__,
        "python": sys.version.split()[0],
        "versions": versions,
        "msg_dir": msg_dir,
        "messages": msgs,
        "ROS_AUTOMATIC_DISCOVERY_RANGE": os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE"),
        "ROS_DOMAIN_ID": os.environ.get("ROS_DOMAIN_ID"),
    }
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for key, value in report.items():
            print(f"{key:32s} {value}")
    return 0
