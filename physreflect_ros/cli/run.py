"""`physreflect run`: launch the graph, run episodes end to end over DDS, leave a bag."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from physreflect_ros.cli.levels import LEVEL_NAMES

TASKS = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")
VARIANTS = ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")
# = policies.remote.config.BACKENDS (a test keeps them equal; not imported, so --help stays fast)
POLICIES = ("builtin", "openvla", "openvla_oft", "http")
CAMERA_RATE_HZ = 10.0
CAMERA_SIZE = 256  # = policy_sampler image_size default, so the sampler sends frames without resampling


def add_graph_arguments(p: argparse.ArgumentParser) -> None:
    """Options shared by `run`, `launch` and `demo`."""
    p.add_argument("--task", choices=TASKS, default="drawer_cycle", help="simulated task (default drawer_cycle)")
    p.add_argument("--variant", choices=VARIANTS, default="full", help="ablation variant (default full)")
    p.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ and ct/ checkpoints")
    p.add_argument("--params", type=Path, action="append", default=[],
                   help="extra ROS 2 parameter file(s), applied after params/<node>.yaml")
    p.add_argument("--disturb", choices=LEVEL_NAMES, default=None, help="disturbance level")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: this run's own)")
    p.add_argument("--log-dir", type=Path, default=None, help="node logs (default: <bag>.logs or logs/<time>)")
    p.add_argument("--on-death", choices=("stop", "restart", "ignore"), default="stop",
                   help="what to do when a node dies (default stop)")
    p.add_argument("--bridge", nargs="?", const="sim", choices=("sim", "robot"), default=None,
                   help="through trajectory_bridge: sim = the simulated arm behind it, robot = a real arm's driver")
    p.add_argument("--policy", choices=POLICIES, default=None,
                   help="policy backend of policy_sampler (default: its params file, builtin); a server backend "
                        "turns the arm driver's overhead camera on")
    p.add_argument("--policy-url", default=None,
                   help="policy server base URL, e.g. http://127.0.0.1:8000 (keep it on loopback; "
                        "SSH-tunnel a GPU host)")
    p.add_argument("--perception", choices=("privileged", "camera"), default=None,
                   help="where the objects in the state come from: the simulator's poses (privileged) or the "
                        "RGB-D camera and the tags on the objects (camera); default: params/perception_state.yaml")
    p.add_argument("--camera-rate", type=float, default=None,
                   help=f"overhead camera rate (Hz) when a server backend needs images (default {CAMERA_RATE_HZ})")


def policy_overrides(policy: str | None, url: str | None,
                     camera_rate_hz: float | None = None) -> dict[str, dict[str, Any]]:
    """graph_specs overrides for --policy/--policy-url: the sampler's backend, and the camera it needs."""
    sampler: dict[str, Any] = {}
    if policy:
        sampler["policy_backend"] = policy
    if url:
        sampler["policy_url"] = url
    out: dict[str, dict[str, Any]] = {"policy_sampler": sampler} if sampler else {}
    if policy and policy != "builtin":
        # VLA servers see the scene through the overhead camera, rendered at the size the sampler sends
        rate = CAMERA_RATE_HZ if camera_rate_hz is None else float(camera_rate_hz)
        out["arm_driver"] = {"camera_rate_hz": rate, "camera_size": CAMERA_SIZE}
    return out


def policy_args(args: argparse.Namespace) -> tuple[str | None, str | None, float | None]:
    """(--policy, --policy-url, --camera-rate) of parsed arguments, None where absent."""
    # getattr: callers that build their own Namespace (demo) predate these options
    return getattr(args, "policy", None), getattr(args, "policy_url", None), getattr(args, "camera_rate", None)


def register(subparsers: Any) -> None:
    """Add the `run` subcommand."""
    p = subparsers.add_parser("run", help="launch the graph and run episodes over DDS, recording a bag",
                              description=__doc__)
    add_graph_arguments(p)
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--seed", type=int, default=0, help="base seed; episode e uses episode_seed(seed, task, e)")
    p.add_argument("--bag", type=Path, default=None, help="bag folder to create (default bags/run_<time>)")
    p.add_argument("--max-steps", type=int, default=0, help="decision step limit per episode (0 = task default)")
    p.add_argument("--episode-timeout", type=float, default=300.0, help="seconds one episode may take")
    p.add_argument("--json", action="store_true", help="print a JSON summary on stdout")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Run the episodes; exit 0 when the graph ran them all (whatever their success)."""
    from physreflect_ros.graph.episode import episode_seed
    from physreflect_ros.graph.launcher import Launcher, LaunchError
    from physreflect_ros.graph.specs import graph_specs

    if args.episodes < 1:
        print(f"error: --episodes must be >= 1, got {args.episodes}", file=sys.stderr)
        return 2
    bag = args.bag or Path("bags") / f"run_{time.strftime('%Y%m%d_%H%M%S')}"
    if bag.exists():
        print(f"error: {bag} exists already; choose another --bag", file=sys.stderr)
        return 2
    if not (args.models / "full").is_dir() and not (args.models / "checkpoint.pt").is_file():
        print(f"error: no checkpoints under {args.models} (expected {args.models}/full/checkpoint.pt)", file=sys.stderr)
        return 2
    bag.parent.mkdir(parents=True, exist_ok=True)
    log_dir = args.log_dir or bag.with_name(bag.name + ".logs")
    specs = graph_specs(task=args.task, variant=args.variant, models_dir=args.models, bag_path=bag,
                        disturbances=args.disturb, extra_params_files=args.params,
                        overrides=policy_overrides(*policy_args(args)), bridge=getattr(args, "bridge", None),
                        perception=getattr(args, "perception", None))
    launcher = Launcher(specs, log_dir=log_dir, domain_id=args.domain_id, on_death=args.on_death)
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else (lambda m: print(m, flush=True))
    say(f"[run] graph of {len(specs)} nodes, ROS_DOMAIN_ID={launcher.domain_id}, logs in {log_dir}")
    outcomes: list[Any] = []  # filled episode by episode, so an interrupted run still reports the finished ones
    code = 0
    launcher.start()
    try:
        _drive(args, launcher, say, episode_seed, outcomes)
    except (LaunchError, RuntimeError) as exc:
        say(f"[run] error: {exc}")
        code = 1
    except KeyboardInterrupt:
        say(f"[run] interrupted after {len(outcomes)} finished episode(s) of {args.episodes}")
        code = 130
    finally:
        codes = launcher.stop()
    bad = {n: c for n, c in codes.items() if c not in (0, -2, 130, None)}
    if bad:
        say(f"[run] nodes exited with errors: {bad}")
    summary = {
        "task": args.task, "variant": args.variant, "bag": str(bag), "episodes": [o.summary() for o in outcomes],
        "success_rate": (sum(o.success for o in outcomes) / len(outcomes)) if outcomes else 0.0,
        "node_exit_codes": codes, "interrupted": code == 130,
    }
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for o in outcomes:
            stages = " ".join(f"{n}={'ok' if d else '--'}" for n, d in zip(o.stage_names, o.stages_done, strict=False))
            print(f"episode {o.episode_id} seed {o.seed}: {'SUCCESS' if o.success else 'failure'} "
                  f"({o.reason}, {o.steps} steps, {o.resamples} resamples, {o.reflections} reflections, "
                  f"{o.wall_s:.1f} s) stages: {stages}")
        cut = f" (interrupted: {len(outcomes)} of {args.episodes} episodes finished)" if code == 130 else ""
        print(f"success {sum(o.success for o in outcomes)}/{len(outcomes)}{cut}; bag: {bag}")
    return code


def _drive(args: argparse.Namespace, launcher: Any, say: Any, episode_seed: Any, outcomes: list[Any]) -> None:
    """Run the episodes through the graph, appending each outcome to `outcomes` as it ends."""
    import rclpy

    from physreflect_ros.nodes.episode_client import EpisodeClient

    # the client joins the graph's domain, whatever this process's environment says
    rclpy.init(args=None, domain_id=launcher.domain_id)
    client = EpisodeClient(f"run_client_{launcher.domain_id}")
    alive = launcher.poll
    try:
        client.wait_for_graph(alive)
        for e in range(args.episodes):
            seed = episode_seed(args.seed, args.task, e)
            say(f"[run] episode {e + 1}/{args.episodes} (task {args.task}, variant {args.variant}, seed {seed})")
            o = client.run_episode(e + 1, seed, task=args.task, disturbances=args.disturb or "",
                                   max_steps=args.max_steps, timeout_s=args.episode_timeout, alive=alive)
            outcomes.append(o)
        # let the recorder write the last messages before the graph stops
        end = time.monotonic() + 0.5
        client.spin_until(lambda: time.monotonic() > end, 5.0, "the last messages", alive)
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
