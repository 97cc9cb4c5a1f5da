"""`physreflect collect-failures`: feasibility-only deployment (variant no_reflection) recording Transition bags.

D_fail's raw material (paper Sec. III-C, Algorithm 1 Phase II): the policy runs with energy
selection and plain resampling, no reflection, and every executed step is written as a Transition
with the simulator state before it, so `physreflect replay` can pick the steps whose discrepancy
exceeded tau_delta and `train phase2` can restore and correct them. One bag folder per task,
OUT/<task>/, written through the same code path as `collect` (graph.episode.run_episode into a
BagWriter); the bag's metadata.yaml custom_data `physreflect.collect` names the disturbance level,
which the corrective rollouts of `train phase2` run under.

Seeds: episode e of task T uses sim seed SeedSequence([seed, crc32(T), e, 4]): disjoint from
`collect` (kind codes 0-3) and from `eval` (graph.episode.episode_seed), so failures are never
collected on the episodes the recovery experiment evaluates.

With --graph the episodes run through the ROS graph of node processes instead (`physreflect run`,
one launch per task, the recorder writes OUT/<task>); those bags carry no custom_data, so pass
`train phase2 --disturb` the level used here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from physreflect_ros.cli.collect import EPISODE_ID_STRIDE, TASK_IDS, episode_seed, task_list
from physreflect_ros.cli.levels import LEVEL_NAMES

VARIANT = "no_reflection"
CUSTOM_KEY = "physreflect.collect"


def failure_episode_seed(base: int, task: str, episode: int) -> int:
    """Sim seed of episode `episode` of `task` in a failure collection: collect's seed of kind "failures"."""
    return episode_seed(base, task, episode, "failures")


def register(subparsers: Any) -> None:
    """Add the `collect-failures` parser."""
    p = subparsers.add_parser(
        "collect-failures",
        help="feasibility-only (no_reflection) policy rollouts recorded as bags, the raw material of D_fail",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--task", default="all",
                   help=f"one of {', '.join(TASK_IDS)}, several joined by commas, or 'all' (default)")
    p.add_argument("--episodes", type=int, default=10, help="episodes per task (default 10)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--disturb", choices=LEVEL_NAMES, default="none",
                   help="disturbance level (default none)")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ (default models)")
    p.add_argument("--out", type=Path, default=Path("bags/failures"),
                   help="output folder, one bag folder per task inside (default bags/failures)")
    p.add_argument("--max-steps", type=int, default=0, help="decision-step cap per episode (0 = the task's own)")
    p.add_argument("--graph", action="store_true", help="record through the ROS graph of node processes")
    p.add_argument("--episode-timeout", type=float, default=300.0, help="--graph: seconds one episode may take")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    p.add_argument("--json", action="store_true", help="print the per-task summary as one JSON object")
    p.set_defaults(func=run)


def collect_failures(
    tasks: list[str], episodes: int, out: Path, *, seed: int = 0, disturbances: str = "none",
    models: Path = Path("models"), max_steps: int = 0, progress: bool = True,
) -> dict[str, dict[str, Any]]:
    """Roll the no_reflection variant out in-process into out/<task>/; per-task counts and rates."""
    from tqdm import tqdm

    from physreflect_ros.bag.writer import BagWriter
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_controller

    controller = load_controller(models, ExecutionConfig(variant=VARIANT))
    _check_fresh(out, tasks)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(tasks) * episodes, desc="collect-failures", disable=not progress, dynamic_ncols=True)
    for task in tasks:
        ti = TASK_IDS.index(task)
        ok = steps = disc = 0
        t0 = time.perf_counter()
        with BagWriter(out / task) as writer:
            writer.set_custom(CUSTOM_KEY, json.dumps({
                "task": task, "kind": "failures", "variant": VARIANT, "seed": seed, "episodes": episodes,
                "disturbances": disturbances, "models": str(models), "max_steps": max_steps}))
            for e in range(episodes):
                res = run_episode(task, failure_episode_seed(seed, task, e), source="policy", controller=controller,
                                  disturbances=disturbances, episode_id=ti * EPISODE_ID_STRIDE + e,
                                  max_steps=max_steps or None, sink=writer.write_plain, record_sim_state=True)
                ok += int(res.success)
                steps += res.steps
                disc += res.discrepancies
                bar.update(1)
                bar.set_postfix(task=task, discrepancies=disc, refresh=False)
        summary[task] = _row(task, episodes, ok, steps, disc, out=out, wall=time.perf_counter() - t0)
    bar.close()
    return summary


def _row(task: str, episodes: int, ok: int, steps: int, disc: int | None, *, out: Path, wall: float) -> dict[str, Any]:
    return {"episodes": episodes, "success": ok, "success_rate": ok / max(1, episodes), "transitions": steps,
            "discrepancies": disc, "bag": str(out / task), "wall_s": round(wall, 2)}


def _check_fresh(out: Path, tasks: list[str]) -> None:
    for task in tasks:
        if (out / task).exists():
            msg = f"{out / task} exists; choose a fresh --out"
            raise FileExistsError(msg)


def collect_failures_graph(
    tasks: list[str], episodes: int, out: Path, *, seed: int = 0, disturbances: str = "none",
    models: Path = Path("models"), max_steps: int = 0, episode_timeout: float = 300.0,
) -> dict[str, dict[str, Any]]:
    """The same episodes through the ROS graph (`physreflect run`, one launch per task)."""
    from physreflect_ros.cli import run as run_cli

    _check_fresh(out, tasks)
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, dict[str, Any]] = {}
    for task in tasks:
        # run's own seeding (graph.episode.episode_seed) decides the scenes; the base seed is offset so
        # they stay clear of the eval's base seeds (1000...)
        ns = argparse.Namespace(task=task, variant=VARIANT, models=models, params=[], disturb=disturbances,
                                domain_id=None, log_dir=None, on_death="stop", bridge=None, policy=None,
                                policy_url=None, camera_rate=None, episodes=episodes, seed=seed + 500_000,
                                bag=out / task, max_steps=max_steps, episode_timeout=episode_timeout, json=False)
        t0 = time.perf_counter()
        code = run_cli.run(ns)
        if code != 0:
            msg = f"the graph run for {task} exited with {code}"
            raise RuntimeError(msg)
        summary[task] = _row(task, episodes, -1, -1, None, out=out, wall=time.perf_counter() - t0)
    return summary


def run(args: argparse.Namespace) -> int:
    """Check the arguments, collect, print a summary."""
    tasks = task_list(args.task)
    if tasks is None:
        return 2
    if args.episodes < 1 or args.max_steps < 0:
        print(f"error: --episodes must be >= 1 and --max-steps >= 0, got {args.episodes}, {args.max_steps}",
              file=sys.stderr)
        return 2
    if not (args.models / "full" / "checkpoint.pt").is_file() and not (args.models / "checkpoint.pt").is_file():
        print(f"error: no checkpoint under {args.models} (expected {args.models}/full/checkpoint.pt)", file=sys.stderr)
        return 2
    from physreflect_ros.core.errors import CoreError

    try:
        if args.graph:
            summary = collect_failures_graph(tasks, args.episodes, args.out, seed=args.seed,
                                             disturbances=args.disturb, models=args.models,
                                             max_steps=args.max_steps, episode_timeout=args.episode_timeout)
        else:
            summary = collect_failures(tasks, args.episodes, args.out, seed=args.seed, disturbances=args.disturb,
                                       models=args.models, max_steps=args.max_steps, progress=not args.no_progress)
    except (FileExistsError, OSError, CoreError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    (args.out / "collect_failures.json").write_text(json.dumps(
        {"variant": VARIANT, "disturbances": args.disturb, "seed": args.seed, "graph": args.graph,
         "tasks": summary}, indent=2) + "\n")
    if args.json:
        print(json.dumps(summary))
        return 0
    for task, s in summary.items():
        if s["transitions"] < 0:
            print(f"{task:14s} {s['episodes']} episodes through the graph  {s['wall_s']:.1f}s  -> {s['bag']}")
            continue
        print(f"{task:14s} success {s['success']}/{s['episodes']}  {s['transitions']} transitions, "
              f"{s['discrepancies']} with ||delta|| > tau_delta  {s['wall_s']:.1f}s  -> {s['bag']}")
    print(f"next: physreflect replay {args.out} --out data/d_fail")
    return 0
