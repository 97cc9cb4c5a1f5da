"""`physreflect bench`: every benchmark that prints figures, in one place.

  graph      decision steps/s through the ROS graph next to the in-process runner, peak RSS per node
  energy     E_feas scoring latency, K candidates x H steps (also: train bench-energy)
  replay     replay's transitions/s against a bare rosbags read of the same bags (also: replay --bench)
  parallel   one eval on local workers and on Ray: wall times, their ratio, identical records
  selection  the outcome oracle over the policy's candidates: the headroom of any verifier
  recovery   the expert recovers after each push or flag: the headroom of any reflection layer
  perception the camera's object poses against the simulator's truth: error, lost objects, cost per frame

`bench graph`:

Runs the same episodes (same seeds, same checkpoints, same variant) twice: in this process with
graph.episode.run_episode, then through the full graph of separate node processes over DDS with
recording on; prints steps/s of each, their ratio, and each node's peak RSS (VmHWM). Figures on a
loaded 2-core machine are noisy: run it on a quiet one and read the ratio, which is measured in one
run.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from physreflect_ros.cli import module_doc
from physreflect_ros.cli.levels import LEVEL_NAMES

PERCEPTION_DOC = """The camera estimate against the simulator's truth: pose error, lost objects and per-frame cost.

Runs the noisy scripted expert (grasps, carries, drops and re-grasps) with camera perception and
compares, at every control step, each tracked object's estimate with its body pose in MuJoCo:
position error (mm) and orientation error (the angle of R_est^T R_true, degrees), split by the
track's status (fresh: the object is in view and detected; held: carried by the gripper out of
sight; occluded: its last pose). The cost per frame is split into rendering (the simulator's part,
which a real camera does for free) and detection + estimation + tracking (what a robot cell runs).
"""  # here, not in sim.camera_bench: importing that loads MuJoCo


def register(subparsers: Any) -> None:
    """Add the `bench` subcommand and its benchmarks."""
    from physreflect_ros.cli import replay
    from physreflect_ros.core import bench as energy_bench

    p = subparsers.add_parser("bench", help="benchmarks that print figures (graph, energy, replay, parallel, oracle, "
                              "perception)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="bench_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    g = sub.add_parser("graph", help="decision steps/s: ROS graph vs in-process, and peak RSS per node",
                       description=__doc__)
    g.add_argument("--task", default="drawer_cycle", help="task (default drawer_cycle)")
    g.add_argument("--variant", default="full", help="variant (default full)")
    g.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    g.add_argument("--episodes", type=int, default=3, help="episodes (default 3)")
    g.add_argument("--seed", type=int, default=100, help="base seed")
    g.add_argument("--max-steps", type=int, default=0, help="step limit per episode (0 = task default)")
    g.add_argument("--monitor", action="store_true",
                   help="run the episodes again with `physreflect monitor` attached and print both rates side by side")
    g.add_argument("--executor", choices=("static", "rclpy", "both"), default="",
                   help="executor of the node processes (default: $PHYSREFLECT_EXECUTOR, else static); "
                        "both = rclpy, then static, in one run")
    g.add_argument("--json", action="store_true", help="print JSON")
    g.set_defaults(func=run_graph_bench)
    so = sub.add_parser("soak", help="episodes through one graph for N episodes or T minutes: hangs, losses, "
                                     "RSS growth per node", description=run_soak_bench.__doc__)
    so.add_argument("--task", default="table_busy", help="task (default table_busy)")
    so.add_argument("--variant", default="full", help="variant (default full)")
    so.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    so.add_argument("--episodes", type=int, default=200, help="episodes (default 200; 0 = until --minutes)")
    so.add_argument("--minutes", type=float, default=0.0, help="stop after this long (0 = after --episodes)")
    so.add_argument("--max-steps", type=int, default=25, help="decision steps per episode (default 25)")
    so.add_argument("--seed", type=int, default=4000, help="base seed (default 4000)")
    so.add_argument("--hang-s", type=float, default=120.0,
                    help="an episode that has not ended after this long is a hang (default 120)")
    so.add_argument("--warmup", type=int, default=5, help="episodes before the first memory sample (default 5)")
    so.add_argument("--sample-every", type=int, default=10, help="episodes between memory samples (default 10)")
    so.add_argument("--bag", type=Path, default=None, help="keep the recording here (default: a temporary folder)")
    so.add_argument("--json", action="store_true", help="print JSON")
    so.set_defaults(func=run_soak_bench)
    en = sub.add_parser("energy", help="E_feas scoring latency (K candidates x H steps)",
                        description=energy_bench.__doc__)
    energy_bench.add_arguments(en)
    en.set_defaults(func=energy_bench.run_from_args)
    rp = sub.add_parser("replay", help="replay's transitions/s against a bare rosbags read of the same bags",
                        description=replay.__doc__)
    replay.add_arguments(rp)
    rp.set_defaults(func=replay.run, bench=True)
    par = sub.add_parser("parallel", help="one eval on local workers and on Ray: wall times, their ratio, same records",
                         description=run_parallel_bench.__doc__)
    par.add_argument("--tasks", default="all", help="comma list of tasks, or 'all' (default)")
    par.add_argument("--variants", default="all", help="comma list of variants, or 'all' (default)")
    par.add_argument("--episodes", type=int, default=2, help="episodes per seed (default 2)")
    par.add_argument("--seeds", default="555", help="base seeds, comma list (default 555, a development seed)")
    par.add_argument("--max-steps", type=int, default=0, help="step cap per episode (0 = the task's own)")
    par.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    par.add_argument("--ray", default="local", metavar="ADDRESS",
                     help="Ray cluster ('local': a private instance on this machine's cores, default; "
                          "'auto'; an address)")
    par.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    par.add_argument("--out", type=Path, default=None,
                     help="keep both runs' folders here (default: a temporary folder)")
    par.add_argument("--json", action="store_true", help="print JSON")
    par.set_defaults(func=run_parallel_bench)
    sel = sub.add_parser(
        "selection", help="headroom of candidate selection: an outcome oracle vs base, argmin E and the rule",
        description=module_doc("physreflect_ros.eval.oracle"), formatter_class=argparse.RawDescriptionHelpFormatter)
    sel.add_argument("--tasks", default="all", help="comma list of tasks, or 'all' (default)")
    sel.add_argument("--seed", type=int, default=560, help="base seed of the scenes (default 560, a development seed)")
    sel.add_argument("--episodes", type=int, default=6, help="episodes per task and mode (default 6)")
    sel.add_argument("--modes", default=",".join(("base", "oracle", "argmin", "rule")),
                     help="comma list of base, oracle, argmin, rule (default all)")
    sel.add_argument("--lookahead", type=int, default=8, help="policy steps after each candidate (default 8)")
    sel.add_argument("--max-steps", type=int, default=0, help="step cap per episode (0 = the task's own)")
    sel.add_argument("--disturb", choices=LEVEL_NAMES, default="none",
                     help="disturbance level (pushes etc. are drawn from (scene seed, step), so every copy sees them)")
    sel.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    sel.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    sel.add_argument("--params", type=Path, action="append", default=[], metavar="FILE",
                     help="parameter file read after params/<node>.yaml (K, H, temperature, ...), as eval does")
    sel.add_argument("--out", type=Path, default=None,
                     help="folder for episodes.jsonl, summary.json and labels/ (each oracle episode's labelled "
                          "states); a folder that holds episodes of a study with the same settings resumes it")
    sel.add_argument("--rescore", type=Path, default=None, metavar="DIR",
                     help="run nothing: judge --models' energies (full and ct) on the labels a previous study saved "
                          "in DIR (the same states and candidates)")
    sel.add_argument("--json", action="store_true", help="print the summary as JSON")
    sel.set_defaults(func=run_selection_bench)
    rc = sub.add_parser(
        "recovery", help="headroom of reflection: the re-planning expert recovers after each push or discrepancy flag",
        description=module_doc("physreflect_ros.eval.recovery"), formatter_class=argparse.RawDescriptionHelpFormatter)
    rc.add_argument("--tasks", default="drawer_cycle,lid_open",
                    help="comma list of tasks with a re-planning expert (default drawer_cycle,lid_open)")
    rc.add_argument("--seed", type=int, default=562, help="base seed of the scenes (default 562, a development seed)")
    rc.add_argument("--episodes", type=int, default=20, help="episodes per task and mode (default 20)")
    rc.add_argument("--modes", default=",".join(("base", "push", "flag", "expert")),
                    help="comma list of base, push, flag, expert (default all)")
    rc.add_argument("--steps", type=int, default=40, help="control steps the expert acts after a trigger (default 40)")
    rc.add_argument("--disturb", choices=LEVEL_NAMES, default="push", help="disturbance level (default push)")
    rc.add_argument("--max-steps", type=int, default=0, help="step cap per episode (0 = the task's own)")
    rc.add_argument("--workers", type=int, default=2, help="worker processes (default 2)")
    rc.add_argument("--models", type=Path, default=Path("models"), help="checkpoint folder")
    rc.add_argument("--params", type=Path, action="append", default=[], metavar="FILE",
                    help="parameter file read after params/<node>.yaml, as eval does")
    rc.add_argument("--out", type=Path, default=None, help="write episodes.jsonl and summary.json here")
    rc.add_argument("--json", action="store_true", help="print the summary as JSON")
    rc.set_defaults(func=run_recovery_bench)
    pc = sub.add_parser(
        "perception", help="camera object poses against the simulator's truth: error, lost share, cost per frame",
        description=PERCEPTION_DOC,
        formatter_class=argparse.RawDescriptionHelpFormatter)
    pc.add_argument("--tasks", default="all", help="comma list of tasks, or 'all' (default)")
    pc.add_argument("--episodes", type=int, default=3, help="noisy-expert episodes per task (default 3)")
    pc.add_argument("--seed", type=int, default=555, help="scene seed (default 555, a development seed)")
    pc.add_argument("--size", default="960x720", help="camera width x height in pixels (default 960x720)")
    pc.add_argument("--depth-noise", type=float, default=0.0,
                    help="depth noise std in metres at 1 m, growing with z^2 (a RealSense D435 is about 0.002)")
    pc.add_argument("--shadows", action="store_true", help="render shadows and reflections (slower)")
    pc.add_argument("--json", action="store_true", help="print the figures as JSON")
    pc.set_defaults(func=run_perception_bench)


def _rescore(args: argparse.Namespace) -> int:
    """AUROC and rank correlation of each checkpoint's E_feas on saved oracle labels."""
    import math
    import sys

    from physreflect_ros.core.errors import ConfigError
    from physreflect_ros.eval.oracle import energy_vs_labels, load_labels, rescore
    from physreflect_ros.eval.records import jsonable
    from physreflect_ros.graph.factory import load_bundle, set_single_thread

    set_single_thread()
    try:
        by_task = load_labels(args.rescore)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    doc: dict[str, Any] = {"labels": str(args.rescore), "models": str(args.models), "kinds": {}}
    for kind in ("full", "ct"):
        scorer = load_bundle(args.models, kind).build_scorer()
        rows = {}
        for task, states in [*by_task.items(), ("all", [s for v in by_task.values() for s in v])]:
            again = rescore(states, scorer)
            rows[task] = {"E": energy_vs_labels(again), "E_first": energy_vs_labels(again, "energy_first")}
        doc["kinds"][kind] = rows
    if args.json:
        print(json.dumps(jsonable(doc)))
        return 0
    print(f"{'kind':6s}{'task':15s}{'states':>8s}{'inform.':>9s}{'AUROC E':>9s}{'AUROC E1':>10s}{'rho E':>8s}")
    for kind, rows in doc["kinds"].items():
        for task, r in rows.items():
            e, e1 = r["E"], r["E_first"]
            print(f"{kind:6s}{task:15s}{e['states']:8d}{e['informative_states']:9d}{e.get('auroc', math.nan):9.3f}"
                  f"{e1.get('auroc', math.nan):10.3f}{e.get('spearman_mean', math.nan):8.2f}")
    return 0


def run_selection_bench(args: argparse.Namespace) -> int:
    """Run the selection study and print per task: success per mode and E_feas against the oracle's labels."""
    import sys

    from tqdm import tqdm

    from physreflect_ros.core.errors import ConfigError
    from physreflect_ros.eval.errors import EvalConfigError
    from physreflect_ros.eval.oracle import (
        MODES,
        StudyConfig,
        check_resume,
        finished_episodes,
        format_table,
        label_file,
        run_study,
        save_labels,
        summarize,
    )
    from physreflect_ros.eval.records import TASKS
    from physreflect_ros.eval.runner import parse_names
    from physreflect_ros.graph.params import execution_params

    if args.rescore is not None:
        return _rescore(args)
    try:
        tasks = parse_names(args.tasks, TASKS, "task")
        modes = parse_names(args.modes, MODES, "mode")
        execution, _ = execution_params(args.params)
        cfg = StudyConfig(tasks, args.seed, args.episodes, modes, args.lookahead, args.max_steps, args.workers,
                          str(args.models), execution, args.disturb)
    except (ConfigError, EvalConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out
    log = None
    finished: list[Any] = []
    if out is not None:
        # a folder that holds this study's episodes resumes it: an oracle episode costs minutes
        try:
            check_resume(out, cfg)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        finished = finished_episodes(out, cfg)
        if finished:
            print(f"[bench selection] resuming {out}: {len(finished)} of {len(cfg.jobs())} episodes already run",
                  file=sys.stderr)
        log = (out / "episodes.jsonl").open("a", encoding="utf-8")
    t0 = time.perf_counter()
    bar = tqdm(total=len(cfg.jobs()), initial=len(finished), desc="bench selection", unit="ep", file=sys.stderr,
               dynamic_ncols=True)

    def on_episode(ep: Any) -> None:
        bar.set_postfix_str(f"{ep.job.task}/{ep.job.mode}", refresh=False)
        bar.update(1)
        if log is not None:
            log.write(json.dumps(ep.summary()) + "\n")
            log.flush()
            if ep.labelled:  # each oracle episode's labels as it ends, so an interrupted study keeps them
                save_labels(label_file(out, ep.job), ep)

    try:
        episodes = run_study(cfg, on_episode, finished)
    finally:
        bar.close()
        if log is not None:
            log.close()
    summary = summarize(episodes, tasks, modes)
    summary["config"] = {"tasks": list(tasks), "seed": cfg.seed, "episodes": cfg.episodes, "modes": list(modes),
                         "lookahead": cfg.lookahead, "max_steps": cfg.max_steps, "models": cfg.models,
                         "disturb": cfg.disturb,
                         "execution": execution, "wall_s": round(time.perf_counter() - t0, 1),
                         "resumed_episodes": len(finished)}
    return _emit(summary, out, args.json, format_table(summary),
                 "success in %, Wilson 95% CI; AUROC of E_feas (E1: the executed step alone) for bad vs good "
                 "candidates on the oracle's states; rho: mean within-state Spearman")


def _emit(summary: dict[str, Any], out: Path | None, as_json: bool, table: str, legend: str) -> int:
    """A study's summary: to out/summary.json if given, then printed as JSON or as its table and legend."""
    from physreflect_ros.eval.records import jsonable

    if out is not None:
        (out / "summary.json").write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    if as_json:
        print(json.dumps(jsonable(summary)))
    else:
        print(table)
        print(f"wall {summary['config']['wall_s']} s; {legend}")
    return 0


def run_recovery_bench(args: argparse.Namespace) -> int:
    """Run the recovery study and print per task: success per mode and its paired difference from base."""
    import sys

    from tqdm import tqdm

    from physreflect_ros.core.errors import ConfigError
    from physreflect_ros.eval.errors import EvalConfigError
    from physreflect_ros.eval.records import TASKS
    from physreflect_ros.eval.recovery import MODES, RecoveryConfig, format_table, run_study, summarize
    from physreflect_ros.eval.runner import parse_names
    from physreflect_ros.graph.params import execution_params

    try:
        tasks = parse_names(args.tasks, TASKS, "task")
        modes = parse_names(args.modes, MODES, "mode")
        execution, _ = execution_params(args.params)
        cfg = RecoveryConfig(tasks, args.seed, args.episodes, modes, args.steps, args.disturb, args.max_steps,
                             args.workers, str(args.models), tuple(sorted(execution.items())))
    except (ConfigError, EvalConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    log = None
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        log = (args.out / "episodes.jsonl").open("w", encoding="utf-8")
    t0 = time.perf_counter()
    bar = tqdm(total=len(cfg.jobs()), desc="bench recovery", unit="ep", file=sys.stderr, dynamic_ncols=True)

    def on_episode(rec: dict[str, Any]) -> None:
        bar.set_postfix_str(f"{rec['task']}/{rec['mode']}", refresh=False)
        bar.update(1)
        if log is not None:
            log.write(json.dumps(rec) + "\n")
            log.flush()

    try:
        records = run_study(cfg, on_episode)
    finally:
        bar.close()
        if log is not None:
            log.close()
    summary = summarize(records, tasks, modes)
    summary["config"] = {"tasks": list(tasks), "seed": cfg.seed, "episodes": cfg.episodes, "modes": list(modes),
                         "steps": cfg.steps, "disturb": cfg.disturb, "max_steps": cfg.max_steps, "models": cfg.models,
                         "execution": execution, "wall_s": round(time.perf_counter() - t0, 1)}
    return _emit(summary, args.out, args.json, format_table(summary),
                 "success in %, Wilson 95% CI, then the paired difference from base in points with its bootstrap "
                 "95% CI")


# what differs between two runs of the same episode: how long it took, when and in which process, not what happened
TIMING_FIELDS = ("wall_s", "decision_ms", "step_period_ms", "finished_at", "pid")


def comparable(rec: dict[str, Any]) -> str:
    """An episode record without its timing fields, as canonical JSON."""
    return json.dumps({k: v for k, v in rec.items() if k not in TIMING_FIELDS}, sort_keys=True)


def run_parallel_bench(args: argparse.Namespace) -> int:
    """Run the same in-process eval on local worker processes, then as Ray tasks, and print both wall
    times, their ratio and whether the episode records (timing fields aside) are identical."""
    import shutil
    import sys

    from physreflect_ros.eval import runner
    from physreflect_ros.eval.errors import EvalConfigError, EvalError
    from physreflect_ros.eval.records import TASKS, VARIANTS, record_key
    from physreflect_ros.parallel import ParallelError, ray_cpus

    tmp = None
    try:
        tasks = runner.parse_names(args.tasks, TASKS, "task")
        variants = runner.parse_names(args.variants, VARIANTS, "variant")
        seeds = runner.parse_seeds(args.seeds)
        out = args.out or Path(tmp := tempfile.mkdtemp(prefix="bench_parallel_"))
        common = {"tasks": tasks, "variants": variants, "seeds": seeds, "episodes": args.episodes,
                  "models": args.models, "max_steps": args.max_steps}
        local = runner.EvalConfig(out=out / "local", workers=args.workers, **common)
        on_ray = runner.EvalConfig(out=out / "ray", workers=args.workers, ray=args.ray, **common)
        for c in (local, on_ray):
            if (c.out / "episodes.jsonl").exists():
                msg = f"{c.out} already holds a run: give a new --out"
                raise EvalConfigError(msg)
        print(f"[bench parallel] {len(local.jobs())} episodes, local: {args.workers} workers", file=sys.stderr)
        a = runner.run_eval(local)
        cpus = ray_cpus(args.ray)
        print(f"[bench parallel] the same on Ray ({args.ray}, {cpus} CPUs)", file=sys.stderr)
        b = runner.run_eval(on_ray)
    except (EvalConfigError, EvalError, ParallelError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    ra = {record_key(r): comparable(r) for r in a.records}
    rb = {record_key(r): comparable(r) for r in b.records}
    differ = sorted(k for k in ra.keys() | rb.keys() if ra.get(k) != rb.get(k))
    doc = {"episodes": len(ra), "local_workers": args.workers, "local_wall_s": round(a.wall_s, 1),
           "ray": args.ray, "ray_cpus": cpus, "ray_wall_s": round(b.wall_s, 1),
           "ratio_ray_to_local": round(b.wall_s / a.wall_s, 3) if a.wall_s > 0 else None,
           "identical_records": not differ, "differing": [str(k) for k in differ[:10]]}
    if args.json:
        print(json.dumps(doc))
    else:
        print(f"episodes {doc['episodes']}: local {args.workers} workers {doc['local_wall_s']} s, Ray ({args.ray}, "
              f"{cpus} CPUs) {doc['ray_wall_s']} s, ratio {doc['ratio_ray_to_local']}; records identical "
              f"(timing fields aside): {'yes' if not differ else f'no, {len(differ)} differ'}")
    return 0 if not differ else 1


def run_soak_bench(args: argparse.Namespace) -> int:
    """Run episodes through one recorded graph until --episodes or --minutes, and print the episodes
    run, the hangs (an episode without an end after --hang-s, with the last status seen), the
    messages recorded and lost per topic, and each node's RSS after the warm-up and at the end with
    its growth per hour (least-squares slope over the samples)."""
    import shutil
    import sys

    import rclpy

    from physreflect_ros.graph.episode import episode_seed
    from physreflect_ros.graph.launcher import Launcher
    from physreflect_ros.graph.soak import SoakLog, format_soak
    from physreflect_ros.graph.specs import graph_specs
    from physreflect_ros.nodes.episode_client import EpisodeClient, GraphTimeout

    if args.episodes < 0 or args.minutes < 0 or (args.episodes == 0 and args.minutes == 0) or args.hang_s <= 0:
        print("error: give --episodes N (>= 1) or --minutes T (> 0), and --hang-s > 0", file=sys.stderr)
        return 2
    tmp = None if args.bag is not None else Path(tempfile.mkdtemp(prefix="physreflect_soak_"))
    bag = args.bag or Path(tmp or ".") / "bag"
    logs = bag.with_name(bag.name + ".logs")
    launcher = Launcher(graph_specs(task=args.task, variant=args.variant, models_dir=args.models, bag_path=bag),
                        log_dir=logs)
    log = SoakLog()
    limit_s = args.minutes * 60 if args.minutes else float("inf")
    launcher.start()
    t0 = time.monotonic()
    hung_in_a_row = 0
    try:
        rclpy.init(domain_id=launcher.domain_id)
        client = EpisodeClient("soak_client")
        client.wait_for_graph(launcher.poll)
        t0 = time.monotonic()
        e = 0
        while (args.episodes == 0 or e < args.episodes) and time.monotonic() - t0 < limit_s:
            e += 1
            try:
                o = client.run_episode(e, episode_seed(args.seed, args.task, e - 1), task=args.task,
                                       max_steps=args.max_steps, timeout_s=args.hang_s, alive=launcher.poll)
                log.episode(o.success)
                hung_in_a_row = 0
            except GraphTimeout as exc:
                if not launcher.poll():
                    raise
                log.hang(e, args.hang_s, str(exc).rsplit("last status: ", 1)[-1])
                client.stop_episode(e)
                hung_in_a_row += 1
                if hung_in_a_row >= 3:
                    print("[soak] three hangs in a row: stopping", file=sys.stderr)
                    break
            if e == args.warmup or (e > args.warmup and (e - args.warmup) % args.sample_every == 0):
                log.sample(time.monotonic() - t0, launcher.rss_mb())
            if e % 10 == 0:
                print(f"[soak] {e} episodes, {len(log.hangs)} hangs, {time.monotonic() - t0:.0f} s", file=sys.stderr)
        log.sample(time.monotonic() - t0, launcher.rss_mb())
        client.destroy_node()
    finally:
        rclpy.try_shutdown()
        launcher.stop()
    wall = time.monotonic() - t0
    summary = log.summary(wall, _topic_counts(bag))
    summary.update({"task": args.task, "variant": args.variant, "max_steps": args.max_steps, "hang_s": args.hang_s,
                    "bag": None if tmp else str(bag)})
    if tmp is not None:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(summary, indent=2) if args.json else format_soak(summary))
    return 0 if not summary["hangs"] and not summary["lost"] else 1


def run_graph_bench(args: argparse.Namespace) -> int:
    """Measure and print."""
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import episode_seed, run_episode
    from physreflect_ros.graph.factory import load_controller

    seeds = [episode_seed(args.seed, args.task, e) for e in range(args.episodes)]
    ctrl = load_controller(args.models, ExecutionConfig(variant=args.variant))
    t0 = time.perf_counter()
    steps_in = 0
    for e, seed in enumerate(seeds):
        r = run_episode(args.task, seed, controller=ctrl, episode_id=e + 1, max_steps=args.max_steps or None)
        steps_in += r.steps
    wall_in = time.perf_counter() - t0

    from physreflect_ros.nodes.common import EXECUTOR_ENV

    default_kind = os.environ.get(EXECUTOR_ENV, "") or "static"
    kinds = ["rclpy", "static"] if args.executor == "both" else [args.executor or default_kind]
    runs: dict[str, dict[str, Any]] = {}
    for kind in kinds:
        with _environ(EXECUTOR_ENV, kind):
            runs[kind] = _graph_run(args, seeds, monitor=getattr(args, "monitor", False) and kind == kinds[-1])
    rate_in = steps_in / wall_in
    by_kind = {kind: _graph_figures(g, rate_in) for kind, g in runs.items()}
    graph, figures = runs[kinds[-1]], by_kind[kinds[-1]]
    result = {
        "task": args.task, "variant": args.variant, "episodes": args.episodes,
        "in_process": {"steps": steps_in, "wall_s": round(wall_in, 3), "steps_per_s": round(rate_in, 1)},
        "executor": kinds[-1],
        "graph": figures["graph"],
        "graph_slowdown": figures["graph_slowdown"],
        "peak_rss_mb": graph["rss"],
        "cpu_s_per_node": graph["cpu"],
    }
    if len(kinds) > 1:
        result["by_executor"] = by_kind
    if graph.get("monitor") is not None:
        result["monitor"] = graph["monitor"]
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"in-process: {steps_in} decision steps in {wall_in:.2f} s = {rate_in:.1f} steps/s")
    for kind, fig in by_kind.items():
        g, run = fig["graph"], runs[kind]
        print(f"ROS graph ({kind} executor): {g['steps']} decision steps in {g['wall_s']:.2f} s = "
              f"{g['steps_per_s']:.1f} steps/s (recording on; lost messages: {g['lost_messages'] or 'none'})")
        print(f"  graph is {fig['graph_slowdown']}x slower than in-process (target <= 3x, >= 20 steps/s)")
        print("  peak RSS per node (MiB): " + ", ".join(f"{k} {v:.0f}" for k, v in run["rss"].items() if v))
        print("  CPU s per node during the episodes: " + ", ".join(f"{k} {v}" for k, v in run["cpu"].items()))
    mon = graph.get("monitor")
    if mon is not None:
        print(f"decision rate  without monitor: {mon['without']['steps_per_s']:.1f} steps/s | "
              f"with monitor attached: {mon['with']['steps_per_s']:.1f} steps/s | "
              f"without again: {mon['without_after']['steps_per_s']:.1f} steps/s")
        print(f"  with/without = {mon['ratio']}; the monitor saw {mon['monitor_transitions']} of "
              f"{mon['with']['steps']} transitions, lost {mon['monitor_lost']}, used {mon['monitor_cpu_s']} CPU s "
              f"during its pass")
    return 0


def _graph_figures(graph: dict[str, Any], rate_in: float) -> dict[str, Any]:
    rate = graph["steps"] / graph["wall_s"] if graph["wall_s"] > 0 else 0.0
    return {
        "graph": {"steps": graph["steps"], "wall_s": round(graph["wall_s"], 3), "steps_per_s": round(rate, 1),
                  "lost_messages": graph["lost"]},
        "graph_slowdown": round(rate_in / rate, 2) if rate else None,
        "peak_rss_mb": graph["rss"],
        "cpu_s_per_node": graph["cpu"],
    }


@contextlib.contextmanager
def _environ(name: str, value: str) -> Iterator[None]:
    """os.environ[name] = value for the node processes started inside (the launcher copies os.environ)."""
    old = os.environ.get(name)
    os.environ[name] = value
    try:
        yield
    finally:
        if old is None:
            os.environ.pop(name, None)
        else:
            os.environ[name] = old


def _graph_run(args: argparse.Namespace, seeds: list[int], *, monitor: bool = False) -> dict[str, Any]:
    import rclpy

    from physreflect_ros.graph.launcher import Launcher
    from physreflect_ros.graph.specs import graph_specs
    from physreflect_ros.nodes.episode_client import EpisodeClient

    tmp = Path(tempfile.mkdtemp(prefix="physreflect_bench_"))
    bag = tmp / "bag"
    launcher = Launcher(graph_specs(task=args.task, variant=args.variant, models_dir=args.models, bag_path=bag),
                        log_dir=tmp / "logs")
    launcher.start()
    rss: dict[str, float | None] = {}
    cpu: dict[str, float] = {}
    monitor_result: dict[str, Any] | None = None
    steps, wall = 0, 0.0
    try:
        rclpy.init(domain_id=launcher.domain_id)
        client = EpisodeClient("bench_client")
        client.wait_for_graph(launcher.poll)
        cpu0 = launcher.cpu_seconds()
        own0 = time.process_time()
        t0 = time.perf_counter()
        for e, seed in enumerate(seeds):
            o = client.run_episode(e + 1, seed, task=args.task, max_steps=args.max_steps, alive=launcher.poll)
            steps += o.steps
        wall = time.perf_counter() - t0
        own = time.process_time() - own0
        cpu1 = launcher.cpu_seconds()
        cpu = {k: round((cpu1[k] or 0.0) - (cpu0[k] or 0.0), 2) for k in cpu1}
        cpu["bench_client"] = round(own, 2)  # this process: the EpisodeClient spinning, the launcher's log readers
        rss = launcher.peak_rss_mb()
        if monitor:
            monitor_result = _with_monitor(args, seeds, client, launcher, steps_without=steps, wall_without=wall)
        client.destroy_node()
    finally:
        rclpy.try_shutdown()
        launcher.stop()
    lost = {t: c["lost"] for t, c in _topic_counts(bag).items() if c.get("lost")}
    return {"steps": steps, "wall_s": wall, "rss": rss, "lost": lost, "cpu": cpu, "monitor": monitor_result}


def _topic_counts(bag: Path) -> dict[str, dict[str, Any]]:
    """Per topic, what the recorder wrote and what the publishers sent (the bag's metadata), {} if none."""
    from physreflect_ros.bag.reader import read_metadata
    from physreflect_ros.bag.writer import COUNTS_KEY

    meta = read_metadata(bag) or {}
    return json.loads((meta.get("custom_data") or {}).get(COUNTS_KEY, "{}"))


def _proc_cpu_s(pid: int) -> float | None:
    """user + system CPU seconds of a live process (Linux /proc), None when unreadable."""
    import os

    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def _with_monitor(args: argparse.Namespace, seeds: list[int], client: Any, launcher: Any, *, steps_without: int,
                  wall_without: float) -> dict[str, Any]:
    """The same episodes again on the same warm graph: with `physreflect monitor --json` attached, then without.

    Three passes (without, with, without again) so a warm-up trend cannot pass for the monitor's cost.
    """
    import contextlib
    import signal
    import subprocess
    import sys
    import threading

    from physreflect_ros.rosenv import ros_env

    first_id = [len(seeds)]

    def one_pass() -> tuple[int, float]:
        t0 = time.perf_counter()
        steps = 0
        for seed in seeds:
            first_id[0] += 1
            steps += client.run_episode(first_id[0], seed, task=args.task, max_steps=args.max_steps,
                                        alive=launcher.poll).steps
        return steps, time.perf_counter() - t0

    def settle(s: float, what: str) -> None:
        end = time.monotonic() + s
        client.spin_until(lambda: time.monotonic() > end, 5 + s, what)

    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.Popen([str(exe), "monitor", "--json", "--no-steps", "--domain-id", str(launcher.domain_id)],
                            env=ros_env(launcher.domain_id), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready = threading.Event()

    def _read_err() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            if "ready:" in line:
                ready.set()

    threading.Thread(target=_read_err, daemon=True).start()
    cpu_mon = None
    try:
        client.spin_until(lambda: ready.is_set() or proc.poll() is not None, 60, "the monitor to join", launcher.poll)
        settle(1.0, "the monitor's subscriptions to match")
        cpu0 = _proc_cpu_s(proc.pid)
        steps_with, wall_with = one_pass()
        settle(0.5, "the last messages")
        cpu1 = _proc_cpu_s(proc.pid)
        cpu_mon = None if cpu0 is None or cpu1 is None else round(cpu1 - cpu0, 2)
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=30)
    summary: dict[str, Any] = {}
    with contextlib.suppress(ValueError):
        summary = json.loads(out)
    settle(1.0, "the monitor to leave")
    steps_after, wall_after = one_pass()

    def rate(n: int, w: float) -> float:
        return n / w if w > 0 else 0.0

    without = (rate(steps_without, wall_without) + rate(steps_after, wall_after)) / 2
    trans = summary.get("topics", {}).get("/physreflect/transition", {})
    return {
        "without": {"steps": steps_without, "wall_s": round(wall_without, 3),
                    "steps_per_s": round(rate(steps_without, wall_without), 1)},
        "with": {"steps": steps_with, "wall_s": round(wall_with, 3),
                 "steps_per_s": round(rate(steps_with, wall_with), 1)},
        "without_after": {"steps": steps_after, "wall_s": round(wall_after, 3),
                          "steps_per_s": round(rate(steps_after, wall_after), 1)},
        "ratio": round(rate(steps_with, wall_with) / without, 3) if without else None,
        "monitor_transitions": trans.get("count"),
        "monitor_lost": sum(v.get("lost", 0) for v in summary.get("topics", {}).values()),
        "monitor_decision_rate_mean_hz": summary.get("decision_rate_mean_hz"),
        "monitor_cpu_s": cpu_mon,
        "monitor_exit_code": proc.returncode,
    }


def run_perception_bench(args: argparse.Namespace) -> int:
    """Per task: the camera estimate's pose error (in view and held), lost share and per-frame cost."""
    import sys

    from physreflect_ros.eval.records import TASKS
    from physreflect_ros.eval.runner import parse_names
    from physreflect_ros.graph.readiness import camera_problem
    from physreflect_ros.sim import camera_bench
    from physreflect_ros.sim.errors import SimError

    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        tasks = parse_names(args.tasks, TASKS, "task")
        w, h = (int(v) for v in args.size.lower().split("x"))
        if not (16 <= w <= 1280 and 16 <= h <= 960):
            raise ValueError
    except ValueError:
        print(f"error: --size must be WIDTHxHEIGHT within 16x16 .. 1280x960, got {args.size!r}", file=sys.stderr)
        return 2
    except Exception as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.episodes < 1 or args.depth_noise < 0:
        print("error: --episodes must be >= 1 and --depth-noise >= 0", file=sys.stderr)
        return 2
    why = camera_problem(tasks[0], 32)
    if why:
        print(f"error: {why}", file=sys.stderr)
        return 1
    try:
        res = camera_bench.run(tasks, args.episodes, args.seed, size=(w, h), depth_noise=args.depth_noise,
                               shadows=args.shadows, progress=lambda m: print(m, file=sys.stderr, flush=True))
    except SimError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    res["command"] = "physreflect bench perception " + " ".join(sys.argv[3:]) if len(sys.argv) > 3 else (
        "physreflect bench perception")
    print(json.dumps(res, indent=1) if args.json else camera_bench.format_table(res))
    return 0
