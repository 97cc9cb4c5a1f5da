"""Headroom of recovery: what a perfect reflector would gain, by handing the arm to the expert after a failure.

The reflection layer exists to recover after a discrepancy between predicted and observed
transitions. Before tuning it, this measures what a perfect one would reach with this policy: the
policy runs closed loop (base: first candidate, no selection, no guidance), and after each trigger
the re-planning scripted expert (sim.env.Expert(replan=True), which chooses each phase from the
state it finds) acts for `steps` control steps; then the policy goes on. Modes, closed loop on the
same scenes (paired sim seeds):

  base    the policy alone
  push    the expert recovers after every push (a detector that never misses and never errs, and a
          recovery that knows the task): the ceiling of any reflection layer at this budget
  flag    the expert recovers after every step whose delta_t exceeds tau_delta (the method's own
          discrepancy test with a perfect recovery): how much of the ceiling our detector leaves
  expert  the scripted expert alone (the reports' reference row)

Only tasks whose expert can re-plan from any state take part (drawer_cycle, lid_open). Per task
it prints success with Wilson 95% CIs, each mode's paired difference from base (bootstrap over
scenes), the takeovers per episode and the share of steps the expert acted.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.eval.oracle import OracleJob as RecoveryJob
from physreflect_ros.eval.oracle import run_jobs

MODES = ("base", "push", "flag", "expert")


@dataclass(frozen=True)
class RecoveryConfig:
    """What the recovery study runs."""

    tasks: tuple[str, ...]
    seed: int = 562
    episodes: int = 20
    modes: tuple[str, ...] = MODES
    steps: int = 40
    disturb: str = "push"
    max_steps: int = 0
    workers: int = 1
    models: str = "models"
    execution: tuple[tuple[str, Any], ...] = ()

    def __post_init__(self) -> None:
        from physreflect_ros.core.errors import ConfigError
        from physreflect_ros.sim.env import replans

        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            msg = f"unknown mode(s) {bad}; known: {list(MODES)}"
            raise ConfigError(msg)
        no_replan = [t for t in self.tasks if not replans(t)]
        if no_replan or not self.tasks:
            msg = (f"task(s) {no_replan} have no re-planning expert to recover with; "
                   "tasks that have one: drawer_cycle, lid_open")
            raise ConfigError(msg)
        if self.episodes < 1 or self.steps < 1 or self.workers < 1 or self.max_steps < 0:
            msg = (f"episodes, steps and workers must be >= 1 and max_steps >= 0, got {self.episodes}, "
                   f"{self.steps}, {self.workers}, {self.max_steps}")
            raise ConfigError(msg)

    def jobs(self) -> list[RecoveryJob]:
        """Every (task, mode, episode) of the study."""
        return [RecoveryJob(t, m, self.seed, e) for m in self.modes for t in self.tasks for e in range(self.episodes)]


def run_job(job: RecoveryJob, cfg: RecoveryConfig) -> dict[str, Any]:
    """One episode of one mode in this process; its outcome as a plain dict."""
    from physreflect_ros.eval.runner import _controller
    from physreflect_ros.graph.episode import Takeover, run_episode

    disturb = None if cfg.disturb == "none" else cfg.disturb
    max_steps = cfg.max_steps or None
    if job.mode == "expert":
        res = run_episode(job.task, job.sim_seed, source="expert", disturbances=disturb, episode_id=job.episode,
                          max_steps=max_steps, record_sim_state=False)
    else:
        ctrl = _controller(cfg.models, "base", None, dict(cfg.execution))
        takeover = None if job.mode == "base" else Takeover(job.mode, cfg.steps)
        res = run_episode(job.task, job.sim_seed, controller=ctrl, disturbances=disturb, episode_id=job.episode,
                          max_steps=max_steps, record_sim_state=False, takeover=takeover)
    pushes = sum(1 for e in res.events if e.get("kind") == "push")
    return {"task": job.task, "mode": job.mode, "seed": job.seed, "episode": job.episode, "sim_seed": job.sim_seed,
            "success": bool(res.success), "failed": bool(res.failed), "steps": res.steps,
            "stages_done": int(sum(res.stages_done)), "pushes": pushes, "takeovers": res.takeovers,
            "expert_steps": res.expert_steps, "discrepancies": res.discrepancies, "wall_s": round(res.wall_s, 3)}


def _run(args: tuple[RecoveryJob, RecoveryConfig]) -> dict[str, Any]:
    return run_job(*args)


def run_study(cfg: RecoveryConfig, on_episode: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    """Every job of the study, in worker processes when workers > 1 (one torch thread each)."""
    done: list[dict[str, Any]] = []

    def take(rec: dict[str, Any]) -> None:
        done.append(rec)
        if on_episode is not None:
            on_episode(rec)

    run_jobs(_run, [(j, cfg) for j in cfg.jobs()], cfg.workers, take)
    return done


def summarize(records: Sequence[dict[str, Any]], tasks: Sequence[str], modes: Sequence[str]) -> dict[str, Any]:
    """Per task (and all): success per mode (Wilson CI), the paired difference from base, takeovers."""
    from physreflect_ros.eval.stats import paired_bootstrap_diff, wilson_interval

    out: dict[str, Any] = {"tasks": {}, "modes": list(modes)}
    for t in [*tasks, "all"]:
        row: dict[str, Any] = {}
        by_mode = {m: {(r["task"], r["episode"]): r for r in records if r["mode"] == m and t in ("all", r["task"])}
                   for m in modes}
        for m in modes:
            eps = list(by_mode[m].values())
            if not eps:
                continue
            n, k = len(eps), sum(r["success"] for r in eps)
            lo, hi = wilson_interval(k, n)
            steps = sum(r["steps"] for r in eps)
            row[m] = {"n": n, "success": k / n, "lo": lo, "hi": hi,
                      "takeovers_per_episode": float(np.mean([r["takeovers"] for r in eps])),
                      "expert_step_share": sum(r["expert_steps"] for r in eps) / max(1, steps),
                      "pushes_per_episode": float(np.mean([r["pushes"] for r in eps]))}
            if m != "base" and by_mode.get("base"):
                keys = sorted(set(by_mode[m]) & set(by_mode["base"]))
                diff = paired_bootstrap_diff([float(by_mode[m][k_]["success"]) for k_ in keys],
                                             [float(by_mode["base"][k_]["success"]) for k_ in keys],
                                             strata=[k_[0] for k_ in keys])
                row[m]["vs_base"] = {"diff": diff["diff"], "lo": diff["lo"], "hi": diff["hi"], "n_pairs": len(keys)}
        if "push" in row and "flag" in row and "base" in row:
            head = row["push"]["success"] - row["base"]["success"]
            row["flag"]["headroom_realized"] = ((row["flag"]["success"] - row["base"]["success"]) / head
                                                if head > 0 else float("nan"))
        out["tasks"][t] = row
    return out


def format_table(summary: dict[str, Any]) -> str:
    """The study as a text table: success per mode with its difference from base, and the expert's share."""
    modes = summary["modes"]
    lines = [f"{'task':14s}" + "".join(f"{m:>30s}" for m in modes)]
    for t, row in summary["tasks"].items():
        cells = []
        for m in modes:
            if m not in row:
                cells.append(f"{'-':>30s}")
                continue
            c = row[m]
            vs = c.get("vs_base")
            d = f" {100 * vs['diff']:+4.0f} [{100 * vs['lo']:+3.0f},{100 * vs['hi']:+3.0f}]" if vs else ""
            cells.append(f"{100 * c['success']:4.0f}% [{100 * c['lo']:2.0f},{100 * c['hi']:3.0f}]{d}".rjust(30))
        lines.append(f"{t:14s}" + "".join(cells))
    shares = "; ".join(f"{m}: {row[m]['takeovers_per_episode']:.1f} takeovers/episode, expert on "
                       f"{100 * row[m]['expert_step_share']:.0f}% of steps"
                       for m in ("push", "flag") if m in (row := summary["tasks"].get("all", {})))
    if shares:
        lines.append(f"all tasks: {shares}")
    return "\n".join(lines)
