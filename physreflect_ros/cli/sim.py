"""`physreflect sim ...`: scripted-expert evaluation, scene rendering and throughput benchmark.

mujoco/numpy are imported inside the command functions so `physreflect --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from physreflect_ros.cli.levels import LEVEL_NAMES

TASK_CHOICES = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly", "all")


def _tasks(name: str) -> list[str]:
    return list(TASK_CHOICES[:-1]) if name == "all" else [name]


def cmd_expert(args: argparse.Namespace) -> int:
    """Run the scripted (or noisy) expert and print success and stage-wise success per task."""
    import numpy as np

    from physreflect_ros.sim import make_env, make_expert, run_episode
    from physreflect_ros.sim.errors import SimError

    if args.episodes < 1:
        print("error: --episodes must be >= 1", file=sys.stderr)
        return 2
    report: dict[str, Any] = {"tasks": {}}
    try:
        for task in _tasks(args.task):
            env = make_env(task, args.seed, args.disturb)
            expert = make_expert(task, noisy=args.noisy, rng=np.random.default_rng(args.seed) if args.noisy else None)
            ok = 0
            stage_hits = np.zeros(len(env.stages))
            fired: dict[str, int] = {}
            for _ in range(args.episodes):
                r = run_episode(env, expert)
                ok += int(r["success"])
                stage_hits += np.asarray(r["stage_success"], dtype=float)
                for e in r["events"]:
                    fired[e["kind"]] = fired.get(e["kind"], 0) + 1
            report["tasks"][task] = {
                "episodes": args.episodes,
                "success_rate": ok / args.episodes,
                "stage_success": {s: float(v / args.episodes) for s, v in zip(env.stages, stage_hits, strict=True)},
                "disturbance_events": fired,
            }
    except SimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        level = args.disturb or "none"
        print(f"scripted expert{' (noisy)' if args.noisy else ''}, seed {args.seed}, disturbances: {level}")
        for task, r in report["tasks"].items():
            stages = "  ".join(f"{s}={v:.2f}" for s, v in r["stage_success"].items())
            print(f"  {task:14s} success {r['success_rate']:.2f} ({r['episodes']} ep)  stages: {stages}")
    return 0


def cmd_render(args: argparse.Namespace) -> int:
    """Write an overhead PNG of a task's scene after reset (optionally after some expert steps)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from PIL import Image

    from physreflect_ros.sim import make_env, make_expert
    from physreflect_ros.sim.errors import SimError

    if args.task == "all":
        print("error: render needs a single --task", file=sys.stderr)
        return 2
    try:
        env = make_env(args.task, args.seed)
        expert = make_expert(args.task)
        for _ in range(args.steps):
            if env.step(expert.act(env)).done:
                break
        img = env.render(args.camera, args.width, args.height)
    except SimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    Image.fromarray(img).save(args.out)
    print(f"wrote {args.out} ({args.width}x{args.height}, camera {args.camera}): {env.instruction}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Print physics steps/s and control steps/s per task (single process, one core)."""
    from physreflect_ros.sim.bench import run_bench

    out = run_bench(_tasks(args.task), args.episodes)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"arm only: {out['arm_only_physics_steps_per_s']:,.0f} physics steps/s")
    for t, r in out["tasks"].items():
        print(
            f"  {t:14s} {r['physics_steps_per_s']:10,.0f} physics steps/s"
            f"  {r['control_steps_per_s']:7,.0f} control steps/s"
            f"  {r['realtime_factor']:6.1f}x real time (stepping)"
            f"  {r['episode_wall_s']:.3f} s/episode incl. reset ({r['episode_realtime_factor']:.1f}x real time)"
        )
    return 0


def register(subparsers: Any) -> None:
    """Add the `sim` command with its expert, render and bench subcommands."""
    sim = subparsers.add_parser(
        "sim",
        help="MuJoCo arm and the five tasks: expert eval, render, benchmark",
        description="Simulated 7-DoF arm with the paper's five long-horizon tasks.",
    )
    sub = sim.add_subparsers(dest="sim_command", metavar="SUBCOMMAND")
    sim.set_defaults(func=lambda a: (sim.print_help(), 2)[1])

    p = sub.add_parser("expert", help="success and stage-wise success of the scripted expert")
    p.add_argument("--task", choices=TASK_CHOICES, default="all")
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--disturb",
        nargs="?",
        const="strong",
        default=None,
        metavar="LEVEL",
        help=f"disturbance level: {', '.join(LEVEL_NAMES)} (default when given without a value: strong)",
    )
    p.add_argument("--noisy", action="store_true", help="use the noisy expert (action noise, aiming bias)")
    p.add_argument("--json", action="store_true", help="print a JSON report")
    p.set_defaults(func=cmd_expert)

    p = sub.add_parser("render", help="write a PNG of a task scene")
    p.add_argument("--task", choices=TASK_CHOICES, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    p.add_argument("--camera", default="overhead", help="overhead (default), top, front or wrist_cam")
    p.add_argument("--steps", type=int, default=0, help="expert steps to run before rendering")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("bench", help="physics and control steps per second for each task")
    p.add_argument("--task", choices=TASK_CHOICES, default="all")
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_bench)
