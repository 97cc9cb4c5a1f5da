"""Evaluation jobs and the per-episode JSON-lines log that makes a run resumable.

One finished episode is one line of OUT/episodes.jsonl, appended, flushed and fsync'ed before the
next job's result is taken, so a killed run loses at most the episodes in flight. A restart reads
the log and skips every job whose key (task, variant, seed, episode) is already there.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any

from physreflect_ros.eval.errors import EvalError
from physreflect_ros.eval.stats import describe
from physreflect_ros.levels import LEVEL_NAMES

TASKS = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")
VARIANTS = ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")
EXPERT = "expert"  # the scripted expert's row: an upper bound, not an ablation
DISTURBANCE_LEVELS = LEVEL_NAMES
EPISODES_FILE = "episodes.jsonl"
RECORD_VERSION = 1
# per-step fields kept in every record (the histograms and the recovery statistics are built from them)
STEP_FIELDS = ("energy", "delta_norm", "feasible", "discrepancy", "stage_advanced", "clamped", "attempts",
               "reflection")

Key = tuple[str, str, int, int]


@dataclass(frozen=True, order=True)
class Job:
    """One episode to run: a task, a variant (or 'expert'), a base seed and an episode index."""

    task: str
    variant: str
    seed: int  # the base seed given on the command line
    episode: int  # index within (task, seed)

    @property
    def key(self) -> Key:
        """The resume key."""
        return (self.task, self.variant, self.seed, self.episode)

    @property
    def sim_seed(self) -> int:
        """Simulator seed: graph.episode.episode_seed, the same for every variant (paired episodes)."""
        from physreflect_ros.graph.episode import episode_seed

        return episode_seed(self.seed, self.task, self.episode)

    @property
    def source(self) -> str:
        """run_episode's source: the scripted expert for the expert row, the policy otherwise."""
        return "expert" if self.variant == EXPERT else "policy"


def record_key(rec: Mapping[str, Any]) -> Key:
    """The resume key of an episode record."""
    return (str(rec["task"]), str(rec["variant"]), int(rec["seed"]), int(rec["episode"]))


def jsonable(obj: Any) -> Any:
    """obj with NaN/inf floats as None and numpy scalars as Python numbers, so json.dumps is strict JSON."""
    if isinstance(obj, Mapping):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item) and getattr(obj, "ndim", 1) == 0:
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def round_sig(x: float, digits: int = 6) -> float | None:
    """x to `digits` significant digits (None for NaN/inf): per-step lists stay small in the log."""
    if x is None or not math.isfinite(x):
        return None
    return float(f"{x:.{digits}g}")


def dumps(rec: Mapping[str, Any]) -> str:
    """One compact, strict-JSON line."""
    return json.dumps(jsonable(rec), allow_nan=False, separators=(",", ":"))


def repair_tail(path: Path) -> int:
    """Cut a last line that a killed run left without its newline; returns the bytes removed."""
    if not path.is_file():
        return 0
    size = path.stat().st_size
    if size == 0:
        return 0
    with path.open("rb+") as f:
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return 0
        # scan back in blocks for the last complete line
        pos, block = size, 1 << 16
        keep = 0
        while pos > 0:
            start = max(0, pos - block)
            f.seek(start)
            chunk = f.read(pos - start)
            i = chunk.rfind(b"\n")
            if i >= 0:
                keep = start + i + 1
                break
            pos = start
        f.truncate(keep)
        return size - keep


class EpisodeLog:
    """Append-only episodes.jsonl: one record per line, durable once append() returns."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.repaired_bytes = 0
        self._f: Any = None

    def __enter__(self) -> EpisodeLog:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.repaired_bytes = repair_tail(self.path)
        self._f = self.path.open("a", encoding="utf-8")
        return self

    def append(self, rec: Mapping[str, Any]) -> None:
        """Write one record, flush and fsync (a crash right after loses nothing that was appended)."""
        if self._f is None:
            msg = f"{self.path} is not open; use EpisodeLog as a context manager"
            raise EvalError(msg)
        self._f.write(dumps(rec) + "\n")
        self._f.flush()
        os.fsync(self._f.fileno())

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


@dataclass
class LogContents:
    """What read_episodes found."""

    records: list[dict[str, Any]]
    bad_lines: int = 0  # lines that are not a JSON object with a key (a torn write)
    duplicates: int = 0  # records whose key came earlier in the file (the first one is kept)


def read_episodes(path: Path) -> LogContents:
    """Every record of an episodes.jsonl in file order, first record per key, skipping torn lines."""
    out = LogContents([])
    if not Path(path).is_file():
        return out
    seen: set[Key] = set()
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                key = record_key(rec)
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                out.bad_lines += 1
                continue
            if key in seen:
                out.duplicates += 1
                continue
            seen.add(key)
            out.records.append(rec)
    return out


def make_jobs(tasks: Sequence[str], variants: Sequence[str], seeds: Sequence[int], episodes: int,
              expert: bool) -> list[Job]:
    """Every job, ordered so that each (seed, episode) runs all tasks and variants before the next:
    an interrupted run then holds complete pairs for every variant, and the ETA is representative."""
    rows = [*variants, *([EXPERT] if expert else [])]
    return [Job(t, v, s, e) for s in seeds for e in range(episodes) for t in tasks for v in rows]


def missing(jobs: Iterable[Job], done: Iterable[Key]) -> list[Job]:
    """The jobs whose key is not in done, in job order."""
    have = set(done)
    return [j for j in jobs if j.key not in have]


# ---------------------------------------------------------------------------------------------------
# one finished episode's record, the same fields in-process (runner.run_job) and over the graph (graph_mode)


class StepCollector:
    """run_episode's sink: keeps the per-step fields of every Transition record (no arrays)."""

    def __init__(self) -> None:
        self.steps: dict[str, list[Any]] = {k: [] for k in STEP_FIELDS}
        self.tau_e = float("nan")
        self.tau_delta = float("nan")

    def __call__(self, _topic: str, _typename: str, rec: Mapping[str, Any], _stamp: int) -> None:
        """Take one Transition record."""
        self.add(rec)

    def add(self, rec: Mapping[str, Any]) -> None:
        """Append one step (an in-process Transition record or the same fields of a Transition message)."""
        s = self.steps
        s["energy"].append(round_sig(float(rec["energy"])))
        s["delta_norm"].append(round_sig(float(rec["delta_norm"])))
        s["feasible"].append(int(bool(rec["feasible"])))
        s["discrepancy"].append(int(bool(rec["discrepancy"])))
        s["stage_advanced"].append(int(bool(rec["stage_advanced"])))
        s["clamped"].append(int(bool(rec["clamped"])))
        s["attempts"].append(int(rec["attempts"]))
        s["reflection"].append(int(bool(rec["reflection_triggered"])))
        self.tau_e, self.tau_delta = float(rec["tau_e"]), float(rec["tau_delta"])


def build_record(job: Job, cfg_d: Mapping[str, Any], *, success: bool, failed: bool, steps: int,
                 stage_names: Sequence[str], stages_done: Sequence[bool], resamples: int, reflections: int,
                 collector: StepCollector, wall_s: float, decision_ms: Sequence[float] | None,
                 instruction: str, disturbances: Sequence[str], mode: str,
                 extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The episodes.jsonl record of one finished episode (the same fields in both modes)."""
    st = collector.steps
    scored = sum(1 for e in st["energy"] if e is not None)
    above = sum(1 for e, f in zip(st["energy"], st["feasible"], strict=True) if e is not None and not f)
    # the selector flags a step infeasible only when it selects by energy (relax/hold/policy fallback); without
    # selection every executed segment is "accepted", whatever its energy: above_tau_e_steps counts both alike
    selects = False
    if job.variant != EXPERT:
        from physreflect_ros.core.selection import variant_config

        selects = variant_config(job.variant).feasibility_selection
    rec: dict[str, Any] = {
        "task": job.task, "variant": job.variant, "seed": job.seed, "episode": job.episode,
        "sim_seed": job.sim_seed, "source": job.source, "mode": mode, "disturb": cfg_d["disturb"],
        "max_steps": cfg_d["max_steps"], "success": bool(success), "failed": bool(failed), "steps": int(steps),
        "stage_names": list(stage_names), "stages_done": [bool(x) for x in stages_done],
        "resamples": int(resamples), "reflections": int(reflections),
        "discrepancies": int(sum(st["discrepancy"])),
        "infeasible_steps": above if selects else 0,
        "scored_steps": scored, "above_tau_e_steps": above, "clamped_steps": int(sum(st["clamped"])),
        "tau_e": round_sig(collector.tau_e), "tau_delta": round_sig(collector.tau_delta),
        "instruction": instruction, "disturbances": list(disturbances),
        "wall_s": round(float(wall_s), 4),
        "decision_ms": describe(decision_ms) if decision_ms is not None else None,
        "per_step": st, "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "pid": os.getpid(),
        "record_version": RECORD_VERSION,
    }
    if extra:
        rec.update(extra)
    return rec
