"""`physreflect eval`: every task x variant x seed x episode, resumable, with CIs, tables, figures and a report.

Episode e of base seed s of task T runs sim seed graph.episode.episode_seed(s, T, e) under every
variant, so each variant sees the same scenes, instructions and disturbance schedules (paired).
Finished episodes are appended to OUT/episodes.jsonl; rerunning the same command resumes and only
runs what is missing. The tables (OUT/*.csv, OUT/results.json), the figures (OUT/*.png) and
OUT/report.md are rewritten from all the records at the end (or with --report-only).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from physreflect_ros.cli.levels import LEVEL_NAMES

# literal copies (checked against the sources by test/eval): importing those modules costs torch/MuJoCo
TASKS = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")
VARIANTS = ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")
DEFAULT_SEEDS = "1000,1001,1002,1003,1004"


def register(subparsers: Any) -> None:
    """Add the `eval` parser."""
    p = subparsers.add_parser(
        "eval", help="evaluate variants on the tasks: success with CIs, ablations, stage-wise, report",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--tasks", default="all", help=f"comma list of {', '.join(TASKS)}, or 'all' (default)")
    p.add_argument("--variants", default="all", help=f"comma list of {', '.join(VARIANTS)}, or 'all' (default)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task, variant and base seed (default 20)")
    p.add_argument("--seeds", default=DEFAULT_SEEDS,
                   help=f"base seed or comma list of base seeds (default {DEFAULT_SEEDS}: 5 x 20 = 100 per cell)")
    p.add_argument("--disturb", choices=LEVEL_NAMES, default="none", help="disturbance level")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes, in-process mode (default 1)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the episodes as Ray tasks (one CPU each) on the cluster at ADDRESS ('auto': the one "
                        "`ray start` runs on this machine; 'local': a private instance on this machine's cores); "
                        "records identical to --workers'")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--graph", dest="mode", action="store_const", const="graph",
                      help="run the episodes through the ROS graph of node processes over DDS")
    mode.add_argument("--in-process", dest="mode", action="store_const", const="in_process",
                      help="run the episodes in this process / its workers (default)")
    p.set_defaults(mode="in_process")
    p.add_argument("--out", required=True, type=Path, help="output folder, e.g. results/NAME (resumed if it exists)")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ and ct/ checkpoints")
    p.add_argument("--reflector", type=Path, default=None,
                   help="`train phase2` (or `train recovery`) output folder: variants that reflect use its "
                        "learned reflector, and every variant runs its guidance-conditioned policy.pt if it has "
                        "one (default: the rule reflector and the checkpoint's policy)")
    p.add_argument("--params", type=Path, action="append", default=[], metavar="FILE",
                   help="ROS 2 parameter file read after params/<node>.yaml, in both modes (repeatable); the "
                        "decision parameters in force are recorded in the results")
    p.add_argument("--perception", choices=("privileged", "camera"), default="privileged",
                   help="objects in the state from the simulator's poses (default) or the RGB-D camera and the "
                        "tags on the objects (camera: every step is rendered, ~50 ms on a CPU)")
    p.add_argument("--max-steps", type=int, default=0, help="step cap per episode (default 0 = the task's own)")
    p.add_argument("--no-expert", dest="expert", action="store_false",
                   help="leave out the scripted expert's row (upper bound)")
    p.add_argument("--episode-timeout", type=float, default=300.0, help="--graph: seconds one episode may take")
    p.add_argument("--domain-id", type=int, default=None, help="--graph: ROS_DOMAIN_ID (default: this run's own)")
    p.add_argument("--bootstrap", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    p.add_argument("--bootstrap-seed", type=int, default=None, help="bootstrap RNG seed (default stats.BOOTSTRAP_SEED)")
    p.add_argument("--recovery-window", type=int, default=20,
                   help="steps after a discrepancy within which a stage completion counts as recovery (default 20)")
    p.add_argument("--report-only", action="store_true", help="run nothing; rewrite the report from OUT/episodes.jsonl")
    p.add_argument("--no-plots", action="store_true", help="skip the figures")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def canonical_argv(args: argparse.Namespace, tasks: tuple[str, ...], variants: tuple[str, ...],
                   seeds: tuple[int, ...]) -> list[str]:
    """The command with every option spelled out, so the report's command reproduces the run."""
    argv = ["--tasks", ",".join(tasks), "--variants", ",".join(variants), "--episodes", str(args.episodes),
            "--seeds", ",".join(map(str, seeds)), "--disturb", args.disturb, "--workers", str(args.workers),
            "--graph" if args.mode == "graph" else "--in-process", "--models", str(args.models),
            "--max-steps", str(args.max_steps), "--out", str(args.out)]
    if not args.expert:
        argv.append("--no-expert")
    if args.reflector is not None:
        argv += ["--reflector", str(args.reflector)]
    for f in args.params:
        argv += ["--params", str(f)]
    if args.mode == "graph":
        argv += ["--episode-timeout", str(args.episode_timeout)]
    if args.ray is not None:
        argv += ["--ray", str(args.ray)]
    if args.perception != "privileged":
        argv += ["--perception", args.perception]
    if args.bootstrap != 10_000:
        argv += ["--bootstrap", str(args.bootstrap)]
    if args.bootstrap_seed is not None:
        argv += ["--bootstrap-seed", str(args.bootstrap_seed)]
    if args.recovery_window != 20:
        argv += ["--recovery-window", str(args.recovery_window)]
    return argv


def run(args: argparse.Namespace) -> int:
    """Run (or resume) the evaluation and write the report; 2 for bad arguments, 130 when interrupted."""
    from physreflect_ros.eval import runner
    from physreflect_ros.eval.errors import EvalConfigError, EvalError, exit_code
    from physreflect_ros.eval.records import TASKS as R_TASKS
    from physreflect_ros.eval.records import VARIANTS as R_VARIANTS
    from physreflect_ros.eval.report import write_all
    from physreflect_ros.eval.stats import BOOTSTRAP_SEED
    from physreflect_ros.parallel import ParallelError

    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    try:
        tasks = runner.parse_names(args.tasks, R_TASKS, "task")
        variants = runner.parse_names(args.variants, R_VARIANTS, "variant")
        seeds = runner.parse_seeds(args.seeds)
        if args.bootstrap < 100 or args.recovery_window < 1:
            msg = f"--bootstrap must be >= 100 and --recovery-window >= 1, got {args.bootstrap}, {args.recovery_window}"
            raise EvalConfigError(msg)
        argv = canonical_argv(args, tasks, variants, seeds)
        cfg = runner.EvalConfig(tasks=tasks, variants=variants, seeds=seeds, episodes=args.episodes, out=args.out,
                                models=args.models, disturb=args.disturb, max_steps=args.max_steps,
                                workers=args.workers, mode=args.mode, expert=args.expert,
                                episode_timeout_s=args.episode_timeout, domain_id=args.domain_id, argv=argv,
                                reflector=args.reflector, params_files=tuple(args.params), ray=args.ray,
                                perception=args.perception)
    except EvalConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    code = 0
    try:
        hashes = runner.checkpoint_hashes(cfg.models, cfg.checkpoint_kinds(), cfg.reflector)
        if args.report_only:
            records = runner.load_records(cfg)
            if not records:
                print(f"error: no episodes of this evaluation in {cfg.out / 'episodes.jsonl'}", file=sys.stderr)
                return 2
        else:
            n_jobs = len(cfg.jobs())
            say(f"[eval] {n_jobs} episodes ({len(tasks)} tasks x {len(variants) + int(cfg.expert)} rows x "
                f"{len(seeds)} seeds x {cfg.episodes}), {cfg.mode}, "
                + (f"Ray tasks on {cfg.ray}" if cfg.ray else f"{cfg.workers} worker(s)") + f", out {cfg.out}")
            outcome = runner.run_eval(cfg, progress=not args.no_progress, log=say)
            records = outcome.records
            if outcome.bad_lines:
                say(f"[eval] skipped {outcome.bad_lines} unreadable line(s) of episodes.jsonl")
            if outcome.interrupted:
                code = 130
    except EvalError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return exit_code(exc)
    except ParallelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if not records:
        return code
    meta = runner.run_meta(cfg, argv, hashes)
    doc = write_all(cfg.out, records, meta, n_boot=args.bootstrap,
                    boot_seed=BOOTSTRAP_SEED if args.bootstrap_seed is None else args.bootstrap_seed,
                    recovery_window=args.recovery_window, plots=not args.no_plots)
    _print_summary(doc, records, cfg.out, args.json, say)
    return code


def _timing(records: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    out: dict[str, dict[str, float]] = {}
    for v in dict.fromkeys(r["variant"] for r in records):
        w = [float(r["wall_s"]) for r in records if r["variant"] == v]
        s = [int(r["steps"]) for r in records if r["variant"] == v]
        out[v] = {"episodes": len(w), "mean_wall_s": sum(w) / len(w), "mean_steps": sum(s) / len(s)}
    return out


def _print_summary(doc: dict[str, Any], records: list[dict[str, Any]], out: Path, as_json: bool, say: Any) -> None:
    from physreflect_ros.eval.records import jsonable

    res = doc["results"]
    timing = _timing(records)
    if as_json:
        print(json.dumps(jsonable({
            "out": str(out), "report": str(out / "report.md"), "results": str(out / "results.json"),
            "success": {v: {t: c["rate"] for t, c in cells.items()} for v, cells in res["success"].items()},
            "vs_base": {v: {k: res["vs_base"][v]["average"][k] for k in ("diff", "lo", "hi", "verdict")}
                        for v in res["vs_base"]},
            "timing": timing, "incomplete_cells": res["incomplete_cells"],
        }), allow_nan=False))
        return
    tasks = res["tasks"]
    say(f"{'variant':18s}" + "".join(f"{t[:12]:>13s}" for t in tasks) + f"{'average':>13s}{'s/episode':>11s}")
    for v in res["rows"]:
        cells = res["success"][v]
        say(f"{v:18s}" + "".join(f"{100 * cells[t]['rate']:12.1f}%" for t in tasks)
            + f"{100 * cells['average']['rate']:12.1f}%{timing.get(v, {}).get('mean_wall_s', float('nan')):11.2f}")
    say(f"report: {out / 'report.md'}  tables: {out}/*.csv  results: {out / 'results.json'}")

