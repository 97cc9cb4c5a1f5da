"""Headroom of candidate selection: an oracle that labels each of the policy's K candidates by outcome.

At every decision step of a closed-loop episode the policy draws K candidates (the first attempt of
the feasibility loop: same K, H, temperature and seeds as no_reflection). For the oracle, the
simulator is copied K times, candidate i's executed action(s) run in copy i, and then the policy
itself continues in every copy for `lookahead` steps, with common random numbers: copy i's t-th
draw uses the same random stream for every candidate, so two copies differ by what the candidate
did, not by the continuation's luck (without them the best of K noisy rollouts is mostly the
luckiest one). Candidate i's score is what happened in its copy:

    score = stages completed in the window (+1 if the task succeeded) - 2 if the task failed
            (drop, jam, out of the workspace: Task.failed) + 0.5 * how early the first stage came
            - 0.01 * clamped steps

so a candidate that makes the stage complete, or completes it sooner, outranks one that hesitates,
and one that leads into a failure ranks last. Ties keep the policy's order (lowest index). The
modes run closed loop on the same scenes (paired sim seeds):

  base     the policy's first candidate (no selection)
  oracle   the highest score (the ceiling of any verifier over these candidates at this K)
  argmin   the lowest E_feas of the set (Algorithm 2 without resampling)
  rule     first_feasible: the first candidate in the policy's order with E <= tau_E, else the first

On the oracle's own states, E_feas is judged against the labels: at each state where the scores
differ, the best-scoring candidates are "good" and the rest "bad"; AUROC of E for bad vs good,
pooled, and the mean within-state Spearman correlation of -E with the score.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

MODES = ("base", "oracle", "argmin", "rule")
FAIL_PENALTY = 2.0
EARLY_BONUS = 0.5
CLAMP_PENALTY = 0.01


@dataclass(frozen=True)
class OracleJob:
    """One closed-loop episode of one mode (of this study, and of eval.recovery's)."""

    task: str
    mode: str
    seed: int  # base seed (graph.episode.episode_seed(seed, task, episode) is the scene)
    episode: int

    @property
    def sim_seed(self) -> int:
        """The scene's seed, the same for every mode."""
        from physreflect_ros.graph.episode import episode_seed

        return episode_seed(self.seed, self.task, self.episode)


@dataclass
class LabelledState:
    """The K candidates' energies and oracle scores at one state."""

    energy: np.ndarray  # (K,) E_feas over the whole segment
    energy_first: np.ndarray  # (K,) E_feas of the executed step alone
    score: np.ndarray  # (K,)
    stage: int
    state: np.ndarray | None = None  # (D,) s_t, so other scorers can be judged on the same labels offline
    candidates: np.ndarray | None = None  # (K,H,A)


@dataclass
class OracleEpisode:
    """Outcome of one study episode."""

    job: OracleJob
    success: bool
    failed: bool
    steps: int
    stages_done: int
    chosen_nonfirst: int  # steps where the mode executed another than the policy's first candidate
    labelled: list[LabelledState] = field(default_factory=list)
    wall_s: float = 0.0

    def summary(self) -> dict[str, Any]:
        """JSON-ready record (labels summarised, not listed)."""
        return {"task": self.job.task, "mode": self.job.mode, "seed": self.job.seed, "episode": self.job.episode,
                "sim_seed": self.job.sim_seed, "success": self.success, "failed": self.failed, "steps": self.steps,
                "stages_done": self.stages_done, "chosen_nonfirst": self.chosen_nonfirst,
                "labelled_states": len(self.labelled), "wall_s": round(self.wall_s, 2)}


def score_outcomes(stages_gained: np.ndarray, first_at: np.ndarray, success: np.ndarray, failed: np.ndarray,
                   clamped: np.ndarray, *, window: int) -> np.ndarray:
    """Scores (K,) of K lookahead outcomes (see the module docstring); first_at is -1 where no stage came."""
    gained = np.asarray(stages_gained, dtype=np.float64)
    early = np.where(np.asarray(first_at) >= 0, (window - np.asarray(first_at, dtype=np.float64)) / max(window, 1), 0.0)
    return (gained + np.asarray(success, dtype=np.float64) - FAIL_PENALTY * np.asarray(failed, dtype=np.float64)
            + EARLY_BONUS * early - CLAMP_PENALTY * np.asarray(clamped, dtype=np.float64))


def best_index(scores: np.ndarray) -> int:
    """The highest score; ties go to the lowest index (the policy's own order)."""
    s = np.asarray(scores, dtype=np.float64)
    return int(np.nonzero(s >= s.max() - 1e-9)[0][0])


class Snapshot:
    """Everything of an Env a lookahead must restore: physics, task bookkeeping, perception history."""

    def __init__(self, env: Any) -> None:
        self.sim = env.get_sim_state()
        self.history = list(env.history)
        self.events = list(env.events)

    def restore(self, env: Any) -> None:
        """Put env back to the snapshot."""
        env.set_sim_state(self.sim)
        env._history = list(self.history)  # perception's o_{t-3..t}: not in the sim state
        env.events = list(self.events)


def label_candidates(copies: Sequence[Any], snap: Snapshot, candidates: np.ndarray, policy: Any, instruction: str,
                     *, execute_steps: int, lookahead: int, temperature: float, seed: int,
                     limit: int) -> np.ndarray:
    """Scores (K,) of the candidates, each run in its own copy of the env and followed by the policy."""
    k = candidates.shape[0]
    gained = np.zeros(k, dtype=np.int64)
    first_at = np.full(k, -1, dtype=np.int64)
    success = np.zeros(k, dtype=bool)
    failed = np.zeros(k, dtype=bool)
    clamped = np.zeros(k, dtype=np.int64)
    done = np.zeros(k, dtype=bool)
    start = np.zeros(k, dtype=np.int64)
    for i, env in enumerate(copies[:k]):
        snap.restore(env)
        start[i] = env.completed

    def advance(i: int, action: np.ndarray, t: int) -> None:
        env = copies[i]
        out = env.step(np.asarray(action, dtype=np.float64))
        clamped[i] += int(bool(out.clamped))
        if env.completed > start[i] + gained[i]:
            if first_at[i] < 0:
                first_at[i] = t
            gained[i] = env.completed - start[i]
        if out.success:
            success[i] = True
        if out.info.get("failed", False):
            failed[i] = True
        if out.done or env.step_count >= limit:
            done[i] = True

    for i in range(k):
        for a in candidates[i, :execute_steps]:
            if not done[i]:
                advance(i, a, 0)
    for t in range(1, lookahead + 1):
        live = [i for i in range(k) if not done[i]]
        if not live:
            break
        for i in live:
            # the same stream for every copy at step t (common random numbers)
            rng = np.random.default_rng([seed & 0xFFFFFFFF, t])
            act = policy._draw(copies[i].abstract_state()[None], instruction, float(temperature), rng)
            advance(i, act[0, 0], t)
    return score_outcomes(gained, first_at, success, failed, clamped, window=lookahead)


def choose(mode: str, energies: np.ndarray, tau_e: float, scores: np.ndarray | None) -> int:
    """The candidate a mode executes."""
    if mode == "base":
        return 0
    if mode == "oracle":
        if scores is None:
            msg = "the oracle needs scores"
            raise ValueError(msg)
        return best_index(scores)
    e = np.where(np.isfinite(energies), energies, np.inf)
    if mode == "argmin":
        return int(np.argmin(e))
    if mode == "rule":
        ok = np.nonzero(e <= tau_e)[0]
        return int(ok[0]) if ok.size else 0
    msg = f"unknown mode {mode!r}; known: {MODES}"
    raise ValueError(msg)


def run_study_episode(job: OracleJob, controller: Any, *, lookahead: int = 8, max_steps: int = 0,
                      disturbances: str | None = None) -> OracleEpisode:
    """One closed-loop episode of job.mode with the controller's sampler and scorer (see the module docstring)."""
    from physreflect_ros.sim.env import make_env

    t0 = time.perf_counter()
    env = make_env(job.task, job.sim_seed, disturbances)
    env.reset()
    controller.start_episode(job.sim_seed, env.instruction)
    limit = env.max_steps if not max_steps else min(max_steps, env.max_steps)
    cfg = controller.config
    copies: list[Any] = []
    if job.mode == "oracle":
        copies = [make_env(job.task, job.sim_seed, disturbances) for _ in range(cfg.k)]
        for c in copies:
            c.reset()
    ep = OracleEpisode(job, False, False, 0, 0, 0)
    step = 0
    out = None
    while env.step_count < limit:
        s = env.abstract_state()
        req = controller.sample_request(step, 0)
        cands = controller.sample(s, req)
        energies = controller.scorer.score(s, cands).energies.astype(np.float64)
        scores = None
        if job.mode == "oracle":
            e_first = controller.scorer.score(s, cands[:, : cfg.execute_steps]).energies.astype(np.float64)
            scores = label_candidates(copies, Snapshot(env), cands, controller.policy, req.instruction,
                                      execute_steps=cfg.execute_steps, lookahead=lookahead,
                                      temperature=req.temperature, seed=req.seed, limit=limit)
            ep.labelled.append(LabelledState(energies, e_first, scores, env.completed, s, cands))
        i = choose(job.mode, energies, controller.tau_e, scores)
        ep.chosen_nonfirst += int(i != 0)
        for a in cands[i, : cfg.execute_steps]:
            out = env.step(np.asarray(a, dtype=np.float64))
            if out.done:
                break
        step += 1
        if out is not None and out.done:
            break
    ep.steps = step
    if out is not None:
        ep.success = bool(out.success)
        ep.failed = bool(out.info.get("failed", False))
    ep.stages_done = int(env.completed)
    ep.wall_s = time.perf_counter() - t0
    for c in copies:
        c.close()
    env.close()
    return ep


# ------------------------------------------------------------------------------------------------
# judging E_feas against the labels


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation with average ranks (nan when either side is constant)."""
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    from physreflect_ros.core.calibration import average_ranks

    return float(np.corrcoef(average_ranks(x), average_ranks(y))[0, 1])


def energy_vs_labels(states: Sequence[LabelledState], field_name: str = "energy") -> dict[str, Any]:
    """AUROC of E (bad vs good) over informative states, and the mean within-state Spearman of -E vs score."""
    from physreflect_ros.core.calibration import auroc

    bad_e, good_e, rhos = [], [], []
    informative = 0
    for st in states:
        e = getattr(st, field_name)
        if np.ptp(st.score) < 1e-9 or not np.all(np.isfinite(e)):
            continue
        informative += 1
        good = st.score >= st.score.max() - 1e-9
        good_e.append(e[good])
        bad_e.append(e[~good])
        r = spearman(-e, st.score)
        if not math.isnan(r):
            rhos.append(r)
    out: dict[str, Any] = {"states": len(states), "informative_states": informative}
    if informative:
        out["auroc"] = auroc(np.concatenate(bad_e), np.concatenate(good_e))
        out["spearman_mean"] = float(np.mean(rhos)) if rhos else math.nan
    else:
        out["auroc"] = math.nan
        out["spearman_mean"] = math.nan
    return out


# ------------------------------------------------------------------------------------------------
# the study


@dataclass
class StudyConfig:
    """What the selection study runs."""

    tasks: tuple[str, ...]
    seed: int = 560
    episodes: int = 6
    modes: tuple[str, ...] = MODES
    lookahead: int = 8
    max_steps: int = 0
    workers: int = 1
    models: str = "models"
    execution: dict[str, Any] = field(default_factory=dict)
    disturb: str = "none"

    def __post_init__(self) -> None:
        from physreflect_ros.core.errors import ConfigError

        bad = [m for m in self.modes if m not in MODES]
        if bad or not self.modes:
            msg = f"unknown mode(s) {bad}; known: {list(MODES)}"
            raise ConfigError(msg)
        if self.episodes < 1 or self.lookahead < 1 or self.workers < 1 or self.max_steps < 0:
            msg = (f"episodes, lookahead and workers must be >= 1 and max_steps >= 0, got {self.episodes}, "
                   f"{self.lookahead}, {self.workers}, {self.max_steps}")
            raise ConfigError(msg)

    def jobs(self) -> list[OracleJob]:
        """Oracle jobs first (the long ones), then the rest."""
        jobs = [OracleJob(t, m, self.seed, e) for m in self.modes for t in self.tasks for e in range(self.episodes)]
        return sorted(jobs, key=lambda j: j.mode != "oracle")

    def identity(self) -> dict[str, Any]:
        """What decides how a job (task, mode, seed, episode) runs: a study resumed in the same folder must
        match it (tasks, episodes and modes may differ: finished jobs are kept by name)."""
        from pathlib import Path

        from physreflect_ros.eval.runner import checkpoint_hashes

        return {"lookahead": self.lookahead, "max_steps": self.max_steps, "disturb": self.disturb,
                "execution": dict(self.execution), "checkpoints": checkpoint_hashes(Path(self.models), ["full"])}


def label_file(folder: Any, job: OracleJob) -> Any:
    """Where `bench selection --out folder` keeps an oracle episode's labelled states."""
    from pathlib import Path

    return Path(folder) / "labels" / f"{job.task}_{job.seed}_{job.episode}.npz"


def save_labels(path: Any, ep: OracleEpisode) -> None:
    """One oracle episode's labelled states (s_t, the K candidates, E, E of the first step, scores)."""
    from pathlib import Path

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    lab = ep.labelled
    states, cands = [], []
    for st in lab:
        if st.state is None or st.candidates is None:
            msg = "labelled states without s_t or candidates cannot be saved (they could not be rescored)"
            raise ValueError(msg)
        states.append(st.state)
        cands.append(st.candidates)
    np.savez(path, task=ep.job.task, sim_seed=ep.job.sim_seed, stage=np.array([st.stage for st in lab]),
             energy=np.stack([st.energy for st in lab]), energy_first=np.stack([st.energy_first for st in lab]),
             score=np.stack([st.score for st in lab]), state=np.stack(states), candidates=np.stack(cands))


def _read_label_file(path: Any) -> tuple[str, list[LabelledState]]:
    with np.load(path) as z:
        return str(z["task"]), [LabelledState(z["energy"][i], z["energy_first"][i], z["score"][i], int(z["stage"][i]),
                                              z["state"][i], z["candidates"][i]) for i in range(len(z["score"]))]


STUDY_FILE = "study.json"


def check_resume(folder: Any, cfg: StudyConfig) -> None:
    """Refuse to add cfg's episodes to a folder whose study ran with other settings (ConfigError), and
    write the settings to folder/study.json for the next resume."""
    from pathlib import Path

    from physreflect_ros.core.errors import ConfigError

    folder = Path(folder)
    ident = json.loads(json.dumps(cfg.identity()))  # as it reads back
    path, log = folder / STUDY_FILE, folder / "episodes.jsonl"
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except json.JSONDecodeError as exc:
            msg = f"{path} is not a study file: {exc}"
            raise ConfigError(msg) from None
        diffs = [f"{k}: {old.get(k)!r} there, {ident[k]!r} now" for k in ident if old.get(k) != ident[k]]
        if diffs:
            msg = f"{folder} holds a study run with other settings ({'; '.join(diffs)}); use another --out"
            raise ConfigError(msg)
    elif log.is_file() and log.stat().st_size > 0:
        msg = f"{log} exists but {path} does not; cannot tell how its episodes were run (use another --out)"
        raise ConfigError(msg)
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(ident, indent=2) + "\n", encoding="utf-8")


def finished_episodes(folder: Any, cfg: StudyConfig) -> list[OracleEpisode]:
    """The episodes of cfg an interrupted study in folder already finished (episodes.jsonl, and each oracle
    episode's labels); an oracle episode whose labels are missing or unreadable is run again."""
    from pathlib import Path

    log = Path(folder) / "episodes.jsonl"
    if not log.is_file():
        return []
    raw = log.read_bytes()
    if raw and not raw.endswith(b"\n"):  # a record cut off by the interruption: its episode runs again
        raw = raw[: raw.rfind(b"\n") + 1]
        with log.open("r+b") as f:
            f.truncate(len(raw))
    wanted = set(cfg.jobs())
    done: dict[OracleJob, OracleEpisode] = {}
    for line in raw.decode("utf-8").splitlines():
        try:
            r = json.loads(line)
            job = OracleJob(r["task"], r["mode"], int(r["seed"]), int(r["episode"]))
            ep = OracleEpisode(job, bool(r["success"]), bool(r["failed"]), int(r["steps"]), int(r["stages_done"]),
                               int(r["chosen_nonfirst"]), wall_s=float(r.get("wall_s", 0.0)))
        except (ValueError, KeyError, TypeError):
            continue  # not a record of this study's format
        if job not in wanted:
            continue
        if job.mode == "oracle":
            try:
                ep.labelled = _read_label_file(label_file(folder, job))[1]
            except (OSError, ValueError, KeyError):
                continue
            if len(ep.labelled) != int(r.get("labelled_states", len(ep.labelled))):
                continue
        done[job] = ep
    return list(done.values())


def _run(args: tuple[OracleJob, StudyConfig]) -> OracleEpisode:
    from physreflect_ros.eval.runner import _controller

    job, cfg = args
    return run_study_episode(job, _controller(cfg.models, "no_reflection", None, cfg.execution),
                             lookahead=cfg.lookahead, max_steps=cfg.max_steps,
                             disturbances=None if cfg.disturb == "none" else cfg.disturb)


def run_jobs(fn: Callable[[Any], Any], items: Sequence[Any], workers: int, take: Callable[[Any], None]) -> None:
    """fn(item) for every item, in this process (one torch thread) or in `workers` single-thread worker
    processes; each result goes to `take` as it ends (in any order across workers)."""
    if not items:
        return
    if workers == 1:
        from physreflect_ros.graph.factory import set_single_thread

        set_single_thread()
        for item in items:
            take(fn(item))
        return
    from physreflect_ros.eval.runner import single_thread_pool

    with single_thread_pool(min(workers, len(items))) as pool:
        for out in pool.imap_unordered(fn, items, chunksize=1):
            take(out)


def run_study(cfg: StudyConfig, on_episode: Callable[[OracleEpisode], None] | None = None,
              finished: Sequence[OracleEpisode] = ()) -> list[OracleEpisode]:
    """Every job of the study not in `finished` (a resumed study), in worker processes when workers > 1;
    returns the finished ones and the new ones."""
    skip = {e.job for e in finished}
    done: list[OracleEpisode] = list(finished)

    def take(ep: OracleEpisode) -> None:
        done.append(ep)
        if on_episode is not None:
            on_episode(ep)

    run_jobs(_run, [(j, cfg) for j in cfg.jobs() if j not in skip], cfg.workers, take)
    return done


def summarize(episodes: Sequence[OracleEpisode], tasks: Sequence[str], modes: Sequence[str]) -> dict[str, Any]:
    """Per task and mode: success (Wilson CI), E_feas against the oracle's labels, the headroom each mode realizes."""
    from physreflect_ros.eval.stats import wilson_interval

    out: dict[str, Any] = {"tasks": {}, "modes": list(modes)}
    for t in [*tasks, "all"]:
        row: dict[str, Any] = {}
        for m in modes:
            eps = [e for e in episodes if e.job.mode == m and t in ("all", e.job.task)]
            if not eps:
                continue
            n, k = len(eps), sum(e.success for e in eps)
            lo, hi = wilson_interval(k, n)
            row[m] = {"n": n, "success": k / n, "lo": lo, "hi": hi,
                      "stages_mean": float(np.mean([e.stages_done for e in eps])),
                      "nonfirst_share": float(sum(e.chosen_nonfirst for e in eps) / max(1, sum(e.steps for e in eps)))}
        labelled = [s for e in episodes if e.job.mode == "oracle" and t in ("all", e.job.task)
                    for s in e.labelled]
        if labelled:
            row["energy_vs_labels"] = energy_vs_labels(labelled, "energy")
            row["first_step_energy_vs_labels"] = energy_vs_labels(labelled, "energy_first")
        if "base" in row and "oracle" in row:
            head = row["oracle"]["success"] - row["base"]["success"]
            row["headroom"] = head
            for m in modes:
                if m not in ("base", "oracle") and m in row:
                    row[m]["headroom_realized"] = ((row[m]["success"] - row["base"]["success"]) / head
                                                   if head > 0 else math.nan)
        out["tasks"][t] = row
    return out


def format_table(summary: dict[str, Any]) -> str:
    """The study as a text table: success per mode, AUROC and Spearman of E on the oracle's labels."""
    modes = summary["modes"]
    head = f"{'task':14s}" + "".join(f"{m:>16s}" for m in modes) + f"{'AUROC E':>9s}{'AUROC E1':>9s}{'rho E':>7s}"
    lines = [head]
    for t, row in summary["tasks"].items():
        cells = "".join(f"{100 * row[m]['success']:5.0f}% [{100 * row[m]['lo']:2.0f},{100 * row[m]['hi']:3.0f}]"
                        if m in row else f"{'-':>16s}" for m in modes)
        ev = row.get("energy_vs_labels", {})
        e1 = row.get("first_step_energy_vs_labels", {})
        lines.append(f"{t:14s}{cells}{ev.get('auroc', math.nan):9.3f}{e1.get('auroc', math.nan):9.3f}"
                     f"{ev.get('spearman_mean', math.nan):7.2f}")
    return "\n".join(lines)


def load_labels(folder: Any) -> dict[str, list[LabelledState]]:
    """The labelled states `bench selection --out` saved under folder/labels, by task."""
    from pathlib import Path

    out: dict[str, list[LabelledState]] = {}
    files = sorted(Path(folder).glob("labels/*.npz"))
    if not files:
        from physreflect_ros.core.errors import ConfigError

        msg = f"no labels under {Path(folder) / 'labels'} (run `physreflect bench selection --out {folder}` first)"
        raise ConfigError(msg)
    for f in files:
        task, states = _read_label_file(f)
        out.setdefault(task, []).extend(states)
    return out


def rescore(states: Sequence[LabelledState], scorer: Any, execute_steps: int = 1) -> list[LabelledState]:
    """The same labelled states with another scorer's energies (a selector judged on the same candidates)."""
    out = []
    for st in states:
        if st.state is None or st.candidates is None:
            msg = "these labels carry no states and candidates to rescore"
            raise ValueError(msg)
        e = scorer.score(st.state, st.candidates).energies.astype(np.float64)
        e1 = scorer.score(st.state, st.candidates[:, :execute_steps]).energies.astype(np.float64)
        out.append(LabelledState(e, e1, st.score, st.stage, st.state, st.candidates))
    return out
