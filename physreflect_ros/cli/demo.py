"""`physreflect demo` (what `make demo` runs): one short episode through the full graph of processes."""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `demo` subcommand."""
    p = subparsers.add_parser("demo", help="run one episode on the simulated arm through the full graph",
                              description=__doc__)
    p.add_argument("--task", default="table_busy",
                   help="task (default table_busy, where the full system does best in results/main: 95%%)")
    p.add_argument("--variant", default="full", help="variant (default full)")
    p.add_argument("--seed", type=int, default=0, help="base seed")
    p.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    p.add_argument("--max-steps", type=int, default=0, help="step limit (0 = the task's)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Delegate to `physreflect run` with a fresh bag under bags/."""
    from physreflect_ros.cli import run as run_cmd

    ns = argparse.Namespace(
        task=args.task, variant=args.variant, models=args.models, params=[], disturb=None, domain_id=None,
        log_dir=None, on_death="stop", episodes=1, seed=args.seed,
        bag=Path("bags") / f"demo_{time.strftime('%Y%m%d_%H%M%S')}", max_steps=args.max_steps,
        episode_timeout=300.0, json=False,
    )
    return run_cmd.run(ns)
