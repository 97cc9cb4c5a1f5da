"""`physreflect reproduce`: rebuild every committed model and result from nothing, or only what is stale.

The stages are declared once, in params/pipeline.yaml (collect -> phase1 (full, ct) -> candidate
set -> calibrate on the policy -> collect failures -> replay -> phase2 -> the evaluations). A stage
runs when its command, its parameter files (parsed), or the content of its inputs differ from what
params/pipeline.lock.json recorded, or a committed output is missing or was edited; inputs that
are not committed (data/, bags/) are rebuilt by their stage when a later stage needs them. After
each stage the lock records the hashes of its parameters, inputs and outputs, the code's hash, the
wall time and the machine. An interrupted run resumes: the stage it was in starts again with its
outputs in place (eval and train phase1 resume their own work).

  physreflect reproduce --dry-run            # every stage, up to date or stale and why
  physreflect reproduce                      # run the stale ones
  physreflect reproduce --only eval_main     # one stage (and what it must restore)
  physreflect reproduce --check              # exit 1 when a committed model or result is stale
  physreflect reproduce --compare /tmp/clone # are another clone's rebuilt checkpoints these ones?
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from physreflect_ros.cli import module_doc


def register(subparsers: Any) -> None:
    """Add the `reproduce` subcommand."""
    p = subparsers.add_parser("reproduce", help="rebuild every committed model and result (only what is stale)",
                              description=module_doc(__name__), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dry-run", action="store_true", help="print the plan, run nothing")
    p.add_argument("--check", action="store_true",
                   help="run nothing; exit 1 if any committed model or result is stale (what CI's test checks)")
    p.add_argument("--compare", type=Path, default=None, metavar="ROOT",
                   help="run nothing; compare the checkpoints under ROOT (a clone that ran reproduce) with this "
                        "repository's: weights, normalization, W_a and thresholds must be bit-identical")
    p.add_argument("--only", default="", metavar="STAGE[,STAGE]", help="run only these stages (if stale, or forced)")
    p.add_argument("--force", default="", metavar="STAGE[,STAGE]|all", help="run these stages even if up to date")
    p.add_argument("--pipeline", type=Path, default=None, help="pipeline file (default params/pipeline.yaml)")
    p.add_argument("--lock", type=Path, default=None, help="lock file (default params/pipeline.lock.json)")
    p.add_argument("--root", type=Path, default=Path("."), help="repository root (default .)")
    p.set_defaults(func=run_reproduce)


def _names(raw: str, every: list[str]) -> tuple[str, ...]:
    names = [n.strip() for n in raw.split(",") if n.strip()]
    return tuple(every) if names == ["all"] else tuple(names)


def run_reproduce(args: argparse.Namespace) -> int:
    """Plan, and unless --dry-run or --check, run the stale stages."""
    from physreflect_ros.core.errors import ConfigError
    from physreflect_ros.pipeline import spec
    from physreflect_ros.pipeline.plan import check_committed, read_lock
    from physreflect_ros.pipeline.run import StageFailed, reproduce

    root = args.root
    lock_path = args.lock or spec.DEFAULT_LOCK
    try:
        pipe = spec.load(root / (args.pipeline or spec.DEFAULT_SPEC))
        every = [s.name for s in pipe.stages]
        if args.compare is not None:
            from physreflect_ros.pipeline.compare import compare_trees

            # every checkpoint file the pipeline commits under models/, found in either tree
            ckpts: set[str] = set()
            for o in (o for st in pipe.stages for o in st.outs if o.startswith("models/")):
                for tree in (root, args.compare):
                    found = [tree / o] if o.endswith(".pt") else (tree / o).glob("*.pt")
                    ckpts.update(str(p.relative_to(tree)) for p in found if p.is_file())
            diffs = compare_trees(root, args.compare, sorted(ckpts))
            for rel, d in diffs.items():
                print(f"{rel}: " + ("identical (weights, normalization, W_a, thresholds, configs)" if not d
                                    else "DIFFERS in " + ", ".join(d[:8]) + (" ..." if len(d) > 8 else "")))
            return 0 if not any(diffs.values()) else 1
        if args.check:
            problems = check_committed(pipe, read_lock(root / lock_path), root)
            for line in problems:
                print(line)
            print("every committed model and result is what its stage made" if not problems
                  else f"{len(problems)} stale stage(s): run `physreflect reproduce`")
            return 1 if problems else 0
        return reproduce(pipe, root, lock_path, only=_names(args.only, every), force=_names(args.force, every),
                         dry_run=args.dry_run, echo=lambda s: print(s, flush=True))
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except StageFailed as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
