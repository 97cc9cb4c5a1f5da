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


# corrections for Phase II: the expert's recovery after each flag, as D_ref rows --------------------------------

@dataclass(frozen=True)
class CorrectionsConfig:
    """What `train recovery` collects: the deployed loop under pushes, the expert recovering after each flag.

    The controller is the variant that will be deployed (full, with the reflector of `reflector`, a
    `train phase2` folder, or the rule reflector when None). At every step whose delta_t exceeds
    tau_delta the reflector names a guidance token g, and the re-planning expert acts for the longest
    window any token can have plus H - 1 steps (so every state of g's window has a whole H-step
    label); then the policy goes on. Each state of g's window (the steps g stays in force, or
    `window`) becomes a D_ref row (s, l, g, a_succ = the expert's next H commanded actions). Every
    `keep_every`-th policy step is kept, with the plain instruction, as an anchor of the unguided
    behaviour (L_keep).
    """

    tasks: tuple[str, ...]
    seeds: tuple[int, ...] = (0,)
    episodes: int = 40
    disturb: str = "push"
    horizon: int = 8
    window: int = 0  # steps per window; 0: the token's own active_steps
    max_steps: int = 0
    workers: int = 1
    models: str = "models"
    reflector: str | None = None
    execution: tuple[tuple[str, Any], ...] = ()
    keep_every: int = 4

    def __post_init__(self) -> None:
        from physreflect_ros.core.errors import ConfigError
        from physreflect_ros.sim.env import replans

        no_replan = [t for t in self.tasks if not replans(t)]
        if no_replan or not self.tasks:
            msg = (f"task(s) {no_replan} have no re-planning expert to label a recovery with; "
                   "tasks that have one: drawer_cycle, lid_open")
            raise ConfigError(msg)
        if (self.episodes < 1 or self.horizon < 1 or self.window < 0 or self.workers < 1 or self.max_steps < 0
                or self.keep_every < 1 or not self.seeds):
            msg = (f"episodes, horizon, workers and keep_every must be >= 1, window and max_steps >= 0 and seeds "
                   f"given, got {self.episodes}, {self.horizon}, {self.workers}, {self.keep_every}, {self.window}, "
                   f"{self.max_steps}, {list(self.seeds)}")
            raise ConfigError(msg)

    def jobs(self) -> list[RecoveryJob]:
        """Every (task, seed, episode) collected."""
        return [RecoveryJob(t, "collect", s, e) for s in self.seeds for t in self.tasks for e in range(self.episodes)]


def window_steps(token: str, window: int) -> int:
    """Steps a guidance window lasts: `window`, or the token's own active_steps when 0 (at least 1)."""
    from physreflect_ros.core.guidance import lookup

    return max(1, window or lookup(token).active_steps)


def collect_job(job: RecoveryJob, cfg: CorrectionsConfig) -> dict[str, Any]:
    """One collection episode: its outcome, its D_ref rows and its keep states."""
    from physreflect_ros.core.guidance import TOKENS
    from physreflect_ros.eval.runner import _controller
    from physreflect_ros.graph.episode import Takeover, run_episode

    ctrl = _controller(cfg.models, "full", cfg.reflector, dict(cfg.execution))
    longest = max(window_steps(t, cfg.window) for t in TOKENS)
    keep: list[np.ndarray] = []

    def sink(_topic: str, _type: str, rec: dict[str, Any], _stamp: int) -> None:
        # a policy decision (energy scored), unguided: its state anchors what the policy does without guidance
        if rec["step_id"] % cfg.keep_every == 0 and not rec["guidance_token"] and np.isfinite(rec["energy"]):
            keep.append(np.asarray(rec["s_t"], dtype=np.float32))

    res = run_episode(job.task, job.sim_seed, controller=ctrl, disturbances=None if cfg.disturb == "none" else
                      cfg.disturb, episode_id=job.episode, max_steps=cfg.max_steps or None, record_sim_state=False,
                      takeover=Takeover("flag", longest + cfg.horizon - 1, record=True), sink=sink)
    rows: list[dict[str, Any]] = []
    for w in res.takeover_log:
        if not w["token"]:
            continue
        states, cmd = w["states"], np.asarray(w["commanded"], dtype=np.float32).reshape(-1, 7)
        for j in range(min(window_steps(w["token"], cfg.window), len(states) - cfg.horizon + 1)):
            rows.append({"s_t": states[j], "a_fail": w["a_fail"], "delta": w["delta"], "token": w["token"],
                         "instruction": w["instruction"], "a_succ": cmd[j: j + cfg.horizon], "step": w["start"] + j})
    return {"task": job.task, "seed": job.seed, "episode": job.episode, "sim_seed": job.sim_seed,
            "success": bool(res.success), "steps": res.steps, "takeovers": res.takeovers,
            "expert_steps": res.expert_steps, "rows": rows, "keep": keep, "instruction": res.instruction}


def _collect(args: tuple[RecoveryJob, CorrectionsConfig]) -> dict[str, Any]:
    return collect_job(*args)


def collect_corrections(cfg: CorrectionsConfig, on_episode: Callable[[dict[str, Any]], None] | None = None,
                        ) -> tuple[Any, tuple[np.ndarray, list[str]], list[dict[str, Any]]]:
    """(D_ref of the expert's recoveries, (keep states, their plain instructions), per-episode summaries)."""
    from physreflect_ros.core.corrective import DRef
    from physreflect_ros.core.errors import DatasetError
    from physreflect_ros.state_spec import STATE_SPEC as spec

    eps: list[dict[str, Any]] = []

    def take(rec: dict[str, Any]) -> None:
        eps.append(rec)
        if on_episode is not None:
            on_episode(rec)

    run_jobs(_collect, [(j, cfg) for j in cfg.jobs()], cfg.workers, take)
    eps.sort(key=lambda r: (r["seed"], r["task"], r["episode"]))
    rows = [(r, x) for r in eps for x in r["rows"]]
    if not rows:
        msg = "no flag started a recovery in these episodes: no D_ref rows (more episodes, or another disturbance)"
        raise DatasetError(msg)
    d_ref = DRef(
        s_t=np.stack([x["s_t"] for _, x in rows]), a_fail=np.stack([x["a_fail"] for _, x in rows]),
        delta=np.stack([x["delta"] for _, x in rows]), instructions=[x["instruction"] for _, x in rows],
        tokens=[x["token"] for _, x in rows], a_succ=np.stack([x["a_succ"] for _, x in rows]),
        groups=np.array([f"{r['task']}/{r['seed']}/{r['episode']}" for r, _ in rows]),
        rows=np.array([x["step"] for _, x in rows], dtype=np.int64), layout_digest=spec.digest,
    )
    keep_s = [k for r in eps for k in r["keep"]]
    keep_i = [r["instruction"] for r in eps for _ in r["keep"]]
    keep = (np.stack(keep_s) if keep_s else np.zeros((0, spec.dim), np.float32), keep_i)
    summaries = [{k: v for k, v in r.items() if k not in ("rows", "keep")} | {"rows": len(r["rows"])} for r in eps]
    return d_ref, keep, summaries
