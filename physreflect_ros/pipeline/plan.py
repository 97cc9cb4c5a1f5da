"""Which stages are stale, and why: the pipeline's declaration against its lock and the files on disk.

A stage is up to date when its command, the parsed content of its parameter files and the content
of its inputs are what its last run recorded, and its committed outputs are what that run wrote.
An input that is not committed (data/, bags/) and absent on this clone counts by the hash its
producer recorded; when a stage must run and needs it, the producer runs first to restore it.
The code's hash is recorded but is not a reason to rebuild (every commit would be one): the plan
says where it differs, and `--force` rebuilds.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.pipeline.hashing import digest, files_of, params_sha256, subset
from physreflect_ros.pipeline.spec import Pipeline, Stage

LOCK_VERSION = 1


@dataclass
class StageStatus:
    """What the plan says of one stage."""

    name: str
    stale: bool
    reasons: list[str] = field(default_factory=list)
    restore: list[str] = field(default_factory=list)  # runs (though up to date) to restore these for a later stage
    code_differs: bool = False

    @property
    def runs(self) -> bool:
        """Whether a run executes it."""
        return self.stale or bool(self.restore)

    def line(self) -> str:
        """One line for the console."""
        if self.stale:
            why = "; ".join(self.reasons)
            return f"{self.name}: stale ({why})"
        if self.restore:
            return f"{self.name}: up to date, runs to restore {', '.join(self.restore)} (not committed)"
        note = " (made by other code; --force rebuilds)" if self.code_differs else ""
        return f"{self.name}: up to date{note}"


def read_lock(path: Path) -> dict[str, Any]:
    """The lock's content ({'version', 'stages': {name: record}}); an empty lock if the file is absent."""
    p = Path(path)
    if not p.is_file():
        return {"version": LOCK_VERSION, "stages": {}}
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        msg = f"{p}: not valid JSON ({exc}); restore it from git or delete it to rebuild everything"
        raise ConfigError(msg) from None
    if not isinstance(doc, dict) or doc.get("version") != LOCK_VERSION or not isinstance(doc.get("stages"), dict):
        msg = f"{p}: not a pipeline lock of version {LOCK_VERSION}"
        raise ConfigError(msg)
    return doc


def write_lock(path: Path, lock: dict[str, Any]) -> None:
    """Write the lock atomically (a crash leaves the old one or the new one, never half of one)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=p.parent, prefix=".lock-", suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(lock, f, indent=1, sort_keys=True)
        f.write("\n")
    os.replace(tmp, p)


def recorded_hash(pipe: Pipeline, lock: dict[str, Any], path: str) -> str | None:
    """The hash the producer of path recorded for it (None if nobody recorded it)."""
    hit = pipe.producer(path)
    if hit is None:
        return None
    stage, out = hit
    rec = lock["stages"].get(stage.name, {}).get("outs", {}).get(out)
    if rec is None:
        return None
    files = subset(rec["files"], path)
    return digest(files, path) if files else None


def current_hash(root: Path, path: str, ignore: tuple[str, ...]) -> str | None:
    """The hash of path on disk (None if absent)."""
    files = files_of(root, path, ignore)
    return None if files is None else digest(files, path)


def params_of(root: Path, stage: Stage) -> dict[str, str]:
    """{parameter file: hash of its parsed content}; ConfigError naming a missing one."""
    out = {}
    for p in stage.params:
        h = params_sha256(Path(root) / p)
        if h is None:
            msg = f"stage {stage.name}: parameter file {p} not found"
            raise ConfigError(msg)
        out[p] = h
    return out


def plan(pipe: Pipeline, lock: dict[str, Any], root: Path, *, code: str = "", force: tuple[str, ...] = (),
         only: tuple[str, ...] = ()) -> list[StageStatus]:
    """Every stage's status in run order; only limits what runs to those stages (and what they must restore)."""
    for n in (*force, *only):
        pipe.stage(n)  # names an unknown stage
    root = Path(root)
    status: dict[str, StageStatus] = {}
    for stage in pipe.stages:
        st = StageStatus(stage.name, False)
        rec = lock["stages"].get(stage.name)
        if stage.name in force:
            st.reasons.append("forced")
        if rec is None:
            st.reasons.append("never run")
        else:
            if rec.get("cmd") != stage.cmd:
                st.reasons.append("command changed")
            now = params_of(root, stage)
            for p in sorted(set(now) | set(rec.get("params", {}))):
                if rec.get("params", {}).get(p) != now.get(p):
                    st.reasons.append(f"{p} changed" if p in now else f"{p} no longer read")
            for d in stage.deps:
                hit = pipe.producer(d)
                if hit is not None and status[hit[0].name].stale:
                    st.reasons.append(f"upstream {hit[0].name} reruns")
                    continue
                cur = current_hash(root, d, pipe.ignore)
                if cur is None:
                    cur = recorded_hash(pipe, lock, d)
                if cur is None:
                    st.reasons.append(f"input {d} is missing")
                elif rec.get("deps", {}).get(d) != cur:
                    st.reasons.append(f"input {d} changed")
            for o in stage.writes:
                cur = current_hash(root, o, pipe.ignore)
                made = rec.get("outs", {}).get(o)
                if made is None:
                    st.reasons.append(f"output {o} was not recorded")
                elif cur is None:
                    if o in stage.outs:
                        st.reasons.append(f"output {o} is missing")
                elif cur != made["digest"]:
                    st.reasons.append(f"output {o} differs from what the stage wrote")
            st.code_differs = bool(code) and rec.get("code") != code
        st.reasons = list(dict.fromkeys(st.reasons))  # two inputs from one upstream stage: said once
        st.stale = bool(st.reasons)
        status[stage.name] = st
    if only:
        for st in status.values():
            if st.name not in only:
                st.stale = False
    # a stage that runs needs its uncommitted inputs on disk: their producers run first
    for stage in reversed(pipe.stages):
        if not status[stage.name].runs:
            continue
        for d in stage.deps:
            hit = pipe.producer(d)
            if hit is None or (Path(root) / d).exists():
                continue
            prod = status[hit[0].name]
            if not prod.stale and d not in prod.restore:
                prod.restore.append(d)
    return [status[s.name] for s in pipe.stages]


def check_committed(pipe: Pipeline, lock: dict[str, Any], root: Path) -> list[str]:
    """Problems that make a committed model or result stale (empty when every one is what its stage made).

    Each stage must have run with today's command and parameter files, read what its producers
    recorded, and its committed outputs must be on disk as it wrote them.
    """
    problems = []
    for st in plan(pipe, lock, root):
        if st.stale:
            problems.append(st.line())
    return problems + fingerprint_problems(root)


def fingerprint_problems(root: Path, results: str = "results", models: str = "models") -> list[str]:
    """Reports that name a checkpoint other than the committed one (results/*/config.json's fingerprint).

    An independent check of the lock: each evaluation records the sha256 of every checkpoint it
    loaded, so a report left behind by a retrained model is caught even if the lock was edited.
    """
    from physreflect_ros.pipeline.hashing import file_sha256

    root = Path(root)
    problems = []
    for cfg in sorted((root / results).glob("*/config.json")):
        try:
            fp = json.loads(cfg.read_text(encoding="utf-8"))["fingerprint"]
        except (json.JSONDecodeError, KeyError, TypeError):
            problems.append(f"{cfg.relative_to(root)}: no fingerprint (not an eval report)")
            continue
        for kind, sha in sorted((fp.get("checkpoints") or {}).items()):
            ck = root / models / kind / "checkpoint.pt"
            now = file_sha256(ck) if ck.is_file() else None
            if now != sha:
                problems.append(f"{cfg.parent.relative_to(root)} ran with {kind} checkpoint {sha[:12]}, but "
                                f"{ck.relative_to(root)} is {now[:12] if now else 'missing'}")
    return problems
