"""`physreflect collect`: roll out experts / noisy experts / the policy and write Transition bags.

Every episode runs through graph.episode.run_episode (the runner the ROS graph mirrors), and each
executed step's Transition record goes straight into a BagWriter, so these bags hold exactly what
the graph records. One bag folder per task: OUT/<task>/ (rosbag2 MCAP + metadata.yaml).

  --kind hq   the scripted expert only (D_hq)
  --kind mix  a fixed rotation of sources per episode (D_mix):
              without --policy: expert, noisy_expert, noisy_expert (1/3 expert, 2/3 noisy)
              with --policy MODEL_DIR: expert, noisy_expert, policy (the policy variant 'base')
  --kind dart the clean expert's actions recorded as commanded, executed with injected correlated
              noise (DART): the built-in policy learns from these labels how the expert corrects
              the deviations a cloned policy makes (`train phase1 --dart DIR`)
  --kind dagger --policy MODEL_DIR: the policy acts on a fraction 1 - beta of the steps, the clean
              expert on the rest, and the expert's action is recorded as commanded at every step:
              expert labels on the states the policy visits (DAgger); train with --dart DIR as well.
              The labeller re-plans from the state (sim.env.Expert(replan=True)) on drawer_cycle and
              lid_open, so it labels recoveries after a drop; the other tasks use their script

Seeds: episode e of task T uses sim seed SeedSequence([seed, crc32(T), e, kind code]) (kind code 0
for hq, 1 for mix), so hq and mix never share a scene and every episode is reproducible alone.
Episode ids in the bag are e + 100000 * task index.

Bootstrap (the built-in policy needs data before it can be rolled out):
  physreflect collect --task all --kind mix --episodes N --out bags/mix      # expert + noisy expert
  physreflect collect --task all --kind hq  --episodes M --out bags/hq
  physreflect train phase1 --mix bags/mix --hq bags/hq --out models/full
  # optional second round with on-policy data, then retrain:
  physreflect collect --task all --kind mix --episodes N --policy models --out bags/mix2 --seed 1
  physreflect train phase1 --mix bags/mix bags/mix2 --hq bags/hq --out models/full
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from physreflect_ros.cli.levels import LEVEL_NAMES

TASK_IDS = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")
# one code per data kind, so no two kinds share a scene; "failures" is collect-failures' (cli.collect_failures)
KIND_CODE = {"hq": 0, "mix": 1, "eval": 2, "dart": 3, "failures": 4, "dagger": 5}
MIX_ROTATION = ("expert", "noisy_expert", "noisy_expert")
MIX_ROTATION_POLICY = ("expert", "noisy_expert", "policy")
EPISODE_ID_STRIDE = 100_000


def task_list(name: str) -> list[str] | None:
    """The tasks `--task NAME` names (a task id, ids joined by commas, or all), or None after printing why not."""
    if name == "all":
        return list(TASK_IDS)
    names = [n.strip() for n in name.split(",")]
    bad = [n for n in names if n not in TASK_IDS]  # "" splits to [""], so an empty name lands here too
    if bad:
        print(f"error: unknown task {', '.join(map(repr, bad))}; known: {', '.join(TASK_IDS)} or all", file=sys.stderr)
        return None
    if len(set(names)) != len(names):
        print(f"error: --task {name!r} names a task twice", file=sys.stderr)
        return None
    return names


def parse_max_steps(text: str, tasks: list[str]) -> dict[str, int | None]:
    """Per-task step caps of `--max-steps`: "0" (each task's own), "N" (all tasks) or "task=N,...".

    A cap above a task's own budget is refused: run_episode never runs past Task.max_steps.
    """
    from physreflect_ros.sim.tasks import TASKS

    caps: dict[str, int | None] = dict.fromkeys(tasks)
    text = text.strip()
    usage = f"--max-steps wants 0, N or task=N[,task=N...], got {text!r}"
    pairs = [["", text]] if "=" not in text else [kv.split("=", 1) for kv in text.split(",") if kv.strip()]
    if any(len(p) != 2 for p in pairs):  # "task=N" mixed with a bare "N"
        raise ValueError(usage)
    for raw_name, value in pairs:
        name = raw_name.strip()
        if name and name not in TASK_IDS:
            msg = f"--max-steps names unknown task {name!r}; known: {', '.join(TASK_IDS)}"
            raise ValueError(msg)
        try:
            n = int(value)
        except ValueError:
            raise ValueError(usage) from None
        if n < 0:
            msg = f"--max-steps must be >= 0, got {n}"
            raise ValueError(msg)
        for t in [name] if name else tasks:
            if t not in caps:
                continue  # a cap for a task this run does not collect
            if n > TASKS[t].max_steps:
                msg = f"--max-steps {n} for {t} is above the task's own budget of {TASKS[t].max_steps} steps"
                raise ValueError(msg)
            caps[t] = n or None
    return caps


def episode_seed(base: int, task: str, episode: int, kind: str = "hq") -> int:
    """Sim seed of episode `episode` of `task`: a pure function of (base seed, task, episode, kind)."""
    import numpy as np

    ss = np.random.SeedSequence([int(base) & 0xFFFFFFFF, zlib.crc32(task.encode()), int(episode), KIND_CODE[kind]])
    return int(ss.generate_state(1)[0] & 0x7FFFFFFF)


def episode_source(kind: str, episode: int, with_policy: bool) -> str:
    """Which actor runs episode e of a dataset kind."""
    if kind == "hq":
        return "expert"
    if kind in ("dart", "dagger"):
        return kind
    rot = MIX_ROTATION_POLICY if with_policy else MIX_ROTATION
    return rot[episode % len(rot)]


def register(subparsers: Any) -> None:
    """Add the `collect` parser."""
    p = subparsers.add_parser(
        "collect",
        help="roll out experts / policy and write Transition bags (D_hq, D_mix)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--task", default="all",
                   help=f"one of {', '.join(TASK_IDS)}, several joined by commas, or 'all' (default)")
    p.add_argument(
        "--kind", choices=("hq", "mix", "dart", "dagger"), default="hq",
        help="hq: expert only; mix: expert + noisy (+ policy); dart: expert labels executed with noise; "
        "dagger: expert labels on states the policy visits (needs --policy)",
    )
    p.add_argument("--beta", type=float, default=0.5,
                   help="dagger: fraction of steps the expert executes (default 0.5)")
    p.add_argument("--temperature", type=float, default=0.3,
                   help="dagger/mix: sampling temperature of the policy (default 0.3)")
    p.add_argument("--dart-scale", type=float, default=1.0,
                   help="DART noise scale (1.0 = 8 mm / 0.03 rad stationary std per axis; default 1.0)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task (default 20)")
    p.add_argument("--out", type=Path, required=True, help="output folder; one bag folder per task inside")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.add_argument("--policy", type=Path, default=None, help="models dir for policy rollouts in mix (variant base)")
    p.add_argument("--disturbances", default="none",
                   help=f"disturbance level: {', '.join(LEVEL_NAMES)} (default none; mild_noise / strong_noise "
                        "are only the sensor and actuator noise of that level, for `train calibrate`)")
    p.add_argument("--max-steps", default="0",
                   help="step cap per episode, at most each task's own: 0 (default, the task's own), N, or "
                        "task=N[,task=N...]; e.g. drawer_cycle=220,lid_open=240 rebuilds data collected under "
                        "those tasks' earlier budgets")
    p.add_argument("--no-sim-state", action="store_true", help="do not store the simulator state per step")
    p.add_argument("--no-progress", action="store_true", help="disable the progress bar")
    p.add_argument("--json", action="store_true", help="print the per-task summary as one JSON object")
    p.set_defaults(func=_collect)


def collect(
    tasks: list[str],
    kind: str,
    episodes: int,
    out: Path,
    *,
    seed: int = 0,
    policy_dir: Path | None = None,
    disturbances: str = "none",
    record_sim_state: bool = True,
    progress: bool = True,
    dart_scale: float = 1.0,
    beta: float = 0.5,
    temperature: float = 0.3,
    max_steps: Mapping[str, int | None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Collect `episodes` per task into out/<task>/; returns per-task counts and success rates."""
    from tqdm import tqdm

    from physreflect_ros.bag.writer import BagWriter
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.sim.tasks import TASKS

    caps = dict(max_steps or {})
    controller = None
    if policy_dir is not None and kind in ("mix", "dagger"):
        from physreflect_ros.core.controller import ExecutionConfig
        from physreflect_ros.graph.factory import load_controller

        controller = load_controller(policy_dir, ExecutionConfig(variant="base", temperature=temperature))
    out.mkdir(parents=True, exist_ok=True)
    summary: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(tasks) * episodes, desc=f"collect {kind}", disable=not progress, dynamic_ncols=True)
    for task in tasks:
        ti = TASK_IDS.index(task)
        bag_dir = out / task
        if bag_dir.exists():
            msg = f"{bag_dir} exists; choose a fresh --out"
            raise FileExistsError(msg)
        per_src: dict[str, list[int]] = {}
        steps = 0
        t0 = time.perf_counter()
        cap = caps.get(task) or TASKS[task].max_steps
        with BagWriter(bag_dir) as writer:
            writer.set_custom("physreflect.collect", json.dumps({"task": task, "kind": kind, "seed": seed,
                                                                  "episodes": episodes, "dart_scale": dart_scale,
                                                                  "beta": beta, "temperature": temperature,
                                                                  "max_steps": cap}))
            for e in range(episodes):
                src = episode_source(kind, e, controller is not None)
                res = run_episode(
                    task,
                    episode_seed(seed, task, e, kind),
                    source=src,
                    controller=controller if src in ("policy", "dagger") else None,
                    disturbances=disturbances,
                    episode_id=ti * EPISODE_ID_STRIDE + e,
                    sink=writer.write_plain,
                    record_sim_state=record_sim_state,
                    dart_scale=dart_scale,
                    dagger_beta=beta,
                    max_steps=cap,
                )
                per_src.setdefault(src, []).append(int(res.success))
                steps += res.steps
                bar.update(1)
                bar.set_postfix(task=task, ok=f"{sum(sum(v) for v in per_src.values())}/{e + 1}", refresh=False)
        n_ok = sum(sum(v) for v in per_src.values())
        summary[task] = {
            "episodes": episodes,
            "transitions": steps,
            "success": n_ok,
            "success_rate": n_ok / max(1, episodes),
            "by_source": {k: {"episodes": len(v), "success": sum(v)} for k, v in per_src.items()},
            "max_steps": cap,
            "bag": str(bag_dir),
            "wall_s": round(time.perf_counter() - t0, 2),
        }
    bar.close()
    return summary


def _collect(args: argparse.Namespace) -> int:
    tasks = task_list(args.task)
    if tasks is None:
        return 2
    if args.episodes < 1:
        print("error: --episodes must be >= 1", file=sys.stderr)
        return 2
    if not 0.0 <= args.dart_scale <= 10.0:
        print(f"error: --dart-scale must be in [0, 10], got {args.dart_scale}", file=sys.stderr)
        return 2
    if args.policy is not None and args.kind not in ("mix", "dagger"):
        print("error: --policy only applies to --kind mix or dagger", file=sys.stderr)
        return 2
    if args.kind == "dagger" and args.policy is None:
        print("error: --kind dagger needs --policy MODEL_DIR (the policy whose states get expert labels)",
              file=sys.stderr)
        return 2
    if not 0.0 <= args.beta <= 1.0 or not 0.0 < args.temperature <= 10.0:
        print(f"error: --beta must be in [0, 1] and --temperature in (0, 10], got {args.beta}, {args.temperature}",
              file=sys.stderr)
        return 2
    try:
        caps = parse_max_steps(args.max_steps, tasks)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        summary = collect(
            tasks, args.kind, args.episodes, args.out, seed=args.seed, policy_dir=args.policy,
            disturbances=args.disturbances, record_sim_state=not args.no_sim_state, progress=not args.no_progress,
            dart_scale=args.dart_scale, beta=args.beta, temperature=args.temperature, max_steps=caps,
        )
    except (FileExistsError, OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary))
        return 0
    for task, s in summary.items():
        srcs = ", ".join(f"{k} {v['success']}/{v['episodes']}" for k, v in s["by_source"].items())
        print(f"{task:14s} success {s['success']}/{s['episodes']} ({100 * s['success_rate']:.0f}%)  "
              f"[{srcs}]  {s['transitions']} transitions  {s['wall_s']:.1f}s  -> {s['bag']}")
    return 0
