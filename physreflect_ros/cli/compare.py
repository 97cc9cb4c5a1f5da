"""`physreflect compare A B`: two evaluations of the same episodes, pair by pair.

A and B are `physreflect eval --out` folders. Episodes are paired by task, variant, seed and
episode; per variant it prints both success rates and A - B with a paired-bootstrap 95% CI
(stratified by task), then the same per task. Example, camera perception against privileged:

    physreflect eval --tasks all --variants base,full --episodes 8 --seeds 556 --out /tmp/priv
    physreflect eval --tasks all --variants base,full --episodes 8 --seeds 556 --perception camera --out /tmp/cam
    physreflect compare /tmp/cam /tmp/priv
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `compare` subcommand."""
    p = subparsers.add_parser("compare", help="two eval folders of the same episodes: paired success differences",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", type=Path, help="eval --out folder A")
    p.add_argument("b", type=Path, help="eval --out folder B (the reference: the table shows A - B)")
    p.add_argument("--bootstrap", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    p.add_argument("--json", action="store_true", help="print the comparison as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Print the paired comparison of two eval folders."""
    from physreflect_ros.eval.compare import compare, format_table
    from physreflect_ros.eval.errors import EvalConfigError

    try:
        res = compare(args.a, args.b, args.bootstrap)
    except EvalConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(res, indent=1) if args.json else format_table(res))
    return 0
