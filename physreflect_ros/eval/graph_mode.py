"""`physreflect eval --graph`: the same jobs through the ROS graph of node processes over DDS.

One launch per (task, variant), its episodes one after another (what `physreflect run` does, with
graph.launcher.Launcher, graph.specs.graph_specs and nodes.episode_client.EpisodeClient). The
per-step fields of each record come from the Transition messages the reflector publishes, so the
records have the same fields as in-process ones; decision latency is not observable from outside
the graph, so `decision_ms` is null and `step_period_ms` (time between consecutive Transitions as
received here) stands in. The expert row has no graph: runner.run_eval runs it in-process.

runner.run_eval calls this module, so it takes its records' pieces from eval.records and reads the
config through LaunchConfig (what a launch needs of runner.EvalConfig) instead of importing runner.
rclpy is imported inside the functions: the eval package stays importable without ROS.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from itertools import groupby, pairwise
from pathlib import Path
from typing import Any, Protocol

from physreflect_ros.eval.errors import EvalError
from physreflect_ros.eval.records import EXPERT, Job, StepCollector, build_record
from physreflect_ros.eval.stats import describe

GRAPH_READY_TIMEOUT_S = 180.0  # torch + MuJoCo imports in six processes on a loaded 2-core machine
SETTLE_S = 1.0  # discovery between the node processes completes a little after we see them


class LaunchConfig(Protocol):
    """What a graph launch reads of runner.EvalConfig."""

    out: Path
    models: Path
    disturb: str
    max_steps: int
    episode_timeout_s: float
    domain_id: int | None
    reflector: Path | None
    params_files: tuple[Path, ...]
    perception: str

    def to_dict(self) -> dict[str, Any]: ...


def run_graph_jobs(jobs: Sequence[Job], cfg: LaunchConfig, emit: Callable[[dict[str, Any]], None],
                   log: Callable[[str], None]) -> None:
    """Run every policy job through graph launches, one per (task, variant), and emit its record."""
    expert = [j.key for j in jobs if j.variant == EXPERT]
    if expert:
        msg = f"the expert row has no graph (runner.run_eval runs it in-process), got {expert[:3]}"
        raise EvalError(msg)
    policy = sorted(jobs, key=lambda j: (j.task, j.variant, j.seed, j.episode))
    for (task, variant), group in groupby(policy, key=lambda j: (j.task, j.variant)):
        _run_launch(task, variant, list(group), cfg, emit=emit, log=log)


def _run_launch(task: str, variant: str, jobs: list[Job], cfg: LaunchConfig, *,
                emit: Callable[[dict[str, Any]], None], log: Callable[[str], None]) -> None:
    import rclpy
    from physreflect_msgs.msg import Transition

    from physreflect_ros.graph.launcher import Launcher, LaunchError
    from physreflect_ros.graph.specs import DECISION_NODES, graph_specs
    from physreflect_ros.nodes.common import RELIABLE_QOS, Topics, subscribe
    from physreflect_ros.nodes.episode_client import EpisodeClient, GraphTimeout

    # no recorder: the records go to episodes.jsonl, and 100 episodes of bags would be gigabytes
    learned: dict[str, Any] = {"reflector": "learned", "reflector_path": str(cfg.reflector)} if cfg.reflector else {}
    specs = graph_specs(task=task, variant=variant, models_dir=cfg.models, disturbances=cfg.disturb,
                        record=False, extra_params_files=cfg.params_files,
                        overrides={n: learned for n in DECISION_NODES} if learned else None,
                        perception=cfg.perception)
    log_dir = Path(cfg.out) / "graph_logs" / f"{task}_{variant}"
    launcher = Launcher(specs, log_dir=log_dir, domain_id=cfg.domain_id, on_death="stop", echo=log)
    log(f"[eval] graph for {task}/{variant}: {len(specs)} nodes, ROS_DOMAIN_ID={launcher.domain_id}, "
        f"{len(jobs)} episodes, logs in {log_dir}")
    steps: dict[int, list[tuple[int, float, dict[str, Any]]]] = {}

    def on_transition(msg: Any) -> None:
        # never blocks: copy the scalar fields, build the record after the episode ends
        steps.setdefault(int(msg.episode_id), []).append((int(msg.step_id), time.monotonic(), {
            "energy": msg.energy, "delta_norm": msg.delta_norm, "feasible": msg.feasible,
            "discrepancy": msg.discrepancy, "stage_advanced": msg.stage_advanced, "clamped": msg.clamped,
            "attempts": msg.attempts, "reflection_triggered": msg.reflection_triggered, "tau_e": msg.tau_e,
            "tau_delta": msg.tau_delta, "instruction": msg.instruction, "guidance_token": msg.guidance_token,
        }))

    cfg_d = cfg.to_dict()
    launcher.start()
    rclpy.init(args=None, domain_id=launcher.domain_id)
    client = EpisodeClient(f"eval_client_{launcher.domain_id}")
    subscribe(client, Transition, Topics.TRANSITION, on_transition, RELIABLE_QOS)
    try:
        client.spin_until(client.graph_ready, GRAPH_READY_TIMEOUT_S, "every node of the graph to come up",
                          launcher.poll)
        end = time.monotonic() + SETTLE_S
        client.spin_until(lambda: time.monotonic() > end, SETTLE_S + 5.0, "discovery to settle", launcher.poll)
        for i, job in enumerate(jobs):
            eid = i + 1
            o = client.run_episode(eid, job.sim_seed, task=task, disturbances=cfg.disturb, max_steps=cfg.max_steps,
                                   timeout_s=cfg.episode_timeout_s, alive=launcher.poll)
            # the client counts Transitions in its own callback: ours may still be queued behind it
            def all_in(e: int = eid, n: int = o.steps) -> bool:
                return len(steps.get(e, [])) >= n

            try:
                client.spin_until(all_in, 5.0, f"{o.steps} transitions of episode {eid}", launcher.poll)
            except GraphTimeout as exc:
                log(f"[eval] {exc}")
            got = sorted(steps.pop(eid, []), key=lambda x: x[0])
            if [s for s, _, _ in got] != list(range(o.steps)):
                msg = (f"{job.key}: the graph reported {o.steps} steps but {len(got)} Transitions arrived "
                       f"(step ids {[s for s, _, _ in got][:5]}...)")
                raise EvalError(msg)
            col = StepCollector()
            for _, _, fields in got:
                col.add(fields)
            arrivals = [t for _, t, _ in got]
            period = [1e3 * (b - a) for a, b in pairwise(arrivals)]
            emit(build_record(
                job, cfg_d, success=o.success, failed=o.reason == "failed", steps=o.steps,
                stage_names=o.stage_names, stages_done=o.stages_done, resamples=o.resamples,
                reflections=o.reflections, collector=col, wall_s=o.wall_s, decision_ms=None,
                instruction=got[0][2]["instruction"] if got else "", disturbances=o.disturbances, mode="graph",
                extra={"step_period_ms": describe(period), "termination_reason": o.reason},
            ))
    except (LaunchError, GraphTimeout) as exc:
        msg = f"graph run of {task}/{variant} failed: {exc} (node logs in {log_dir})"
        raise EvalError(msg) from None
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        codes = launcher.stop()
        bad = {n: c for n, c in codes.items() if c not in (0, -2, 130, None)}
        if bad:
            log(f"[eval] nodes of {task}/{variant} exited with errors: {bad}")
