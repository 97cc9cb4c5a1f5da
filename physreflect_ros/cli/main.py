"""Entry point of the `physreflect` command: each subcommand lives in its own cli module.

A subcommand module exposes `register(subparsers)`, which adds its parser and sets
`func=callable(args) -> int`. Modules are imported lazily by name so `physreflect --help` stays fast
and a subcommand that needs torch or mujoco does not slow the others down.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from physreflect_ros.rosenv import RosEnvError, apply_ros_env

# modules under physreflect_ros.cli, in the order --help lists them
SUBCOMMAND_MODULES: tuple[str, ...] = (
    "demo",
    "sim",
    "collect",
    "collect_failures",
    "train",
    "launch",
    "run",
    "replay",
    "eval",
    "compare",
    "monitor",
    "bag",
    "bench",
    "reproduce",
    "info",
)


def build_parser() -> argparse.ArgumentParser:
    """Build the top-level parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="physreflect",
        description="PhysReflect-VLA on ROS 2: feasibility-filtered, reflection-guided VLA execution.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMAND_MODULES:
        try:
            module = importlib.import_module(f"physreflect_ros.cli.{name}")
        except ModuleNotFoundError as exc:
            # a subcommand whose module is not written yet is simply absent, never a crash
            if exc.name == f"physreflect_ros.cli.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Parse arguments and run the chosen subcommand; returns the process exit code."""
    # before anything can start DDS (here or in a child process): loopback only, a domain of our own
    try:
        apply_ros_env()
    except RosEnvError as exc:  # e.g. ROS_DOMAIN_ID=500: one line naming the variable, not a traceback
        print(f"error: {exc}", file=sys.stderr)
        return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return 2
    try:
        return int(func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `physreflect ... | head`: the reader left, which is not an error
        sys.stderr.close()
        return 0


if __name__ == "__main__":
    sys.exit(main())
