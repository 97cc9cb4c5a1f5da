"""Run the stale stages in order, each a `physreflect` subprocess, and record what each one made.

Before a stage runs, a marker (data/.pipeline/<stage>.json) records the identity it runs with; if
the run is interrupted, the next run with the same identity resumes (the outputs are left in place
for the command's own resume: eval's sessions, phase1's train_state.pt); with another identity the
stage's outputs are removed first, so nothing of an older run is mixed in. After each stage the
lock is rewritten atomically with the hashes of its parameters, inputs and outputs, the code's
hash, its wall time and the machine.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.pipeline.hashing import code_sha256, digest, files_of
from physreflect_ros.pipeline.plan import current_hash, params_of, plan, read_lock, recorded_hash, write_lock
from physreflect_ros.pipeline.spec import Pipeline, Stage

MARKERS = Path("data/.pipeline")


class StageFailed(RuntimeError):
    """A stage's command exited non-zero."""


def identity(pipe: Pipeline, stage: Stage, root: Path, lock: dict[str, Any]) -> tuple[str, dict[str, str],
                                                                                        dict[str, str]]:
    """(hash of command + parameters + inputs, the parameter hashes, the input hashes) a run would record."""
    params = params_of(root, stage)
    deps = {}
    for d in stage.deps:
        h = current_hash(root, d, pipe.ignore) or recorded_hash(pipe, lock, d)
        if h is None:
            msg = f"stage {stage.name}: input {d} is missing and no stage records it"
            raise ConfigError(msg)
        deps[d] = h
    key = hashlib.sha256(json.dumps([stage.cmd, params, deps], sort_keys=True).encode()).hexdigest()
    return key, params, deps


def _remove(root: Path, paths: Sequence[str]) -> None:
    for rel in paths:
        p = Path(root) / rel
        if p.is_dir():
            shutil.rmtree(p)
        elif p.exists():
            p.unlink()


def command(stage: Stage) -> list[str]:
    """The stage's argv, run by this interpreter's physreflect (the same venv)."""
    return [sys.executable, "-m", "physreflect_ros.cli.main", *stage.argv]


def run_stage(pipe: Pipeline, stage: Stage, root: Path, lock: dict[str, Any], *, code: str,
              runner: Callable[[list[str], Path], int] | None = None) -> dict[str, Any]:
    """Run one stage and return its lock record (StageFailed if the command fails or writes nothing)."""
    root = Path(root)
    key, params, deps = identity(pipe, stage, root, lock)
    marker = root / MARKERS / f"{stage.name}.json"
    resumed = False
    if marker.is_file():
        try:
            resumed = json.loads(marker.read_text(encoding="utf-8")).get("key") == key
        except json.JSONDecodeError:
            resumed = False
    if not resumed:
        _remove(root, stage.writes)
    marker.parent.mkdir(parents=True, exist_ok=True)
    marker.write_text(json.dumps({"key": key, "started": _now()}) + "\n", encoding="utf-8")
    for w in stage.writes:  # commands write into folders they expect to exist
        parent = (root / w).parent
        parent.mkdir(parents=True, exist_ok=True)
    argv = command(stage)
    t0 = time.perf_counter()
    rc = (runner or _subprocess)(argv, root)
    wall = time.perf_counter() - t0
    if rc != 0:
        msg = (f"stage {stage.name} failed (exit {rc}): {stage.cmd}; its outputs were kept so that the next "
               "`physreflect reproduce` resumes it")
        raise StageFailed(msg)
    outs = {}
    for o in stage.writes:
        files = files_of(root, o, pipe.ignore)
        if not files:
            msg = f"stage {stage.name} exited 0 but did not write {o}: {stage.cmd}"
            raise StageFailed(msg)
        outs[o] = {"digest": digest(files, o), "files": files, "committed": o in stage.outs}
    marker.unlink(missing_ok=True)
    return {"cmd": stage.cmd, "params": params, "deps": deps, "outs": outs, "code": code,
            "wall_s": round(wall, 1), "resumed": resumed, "finished": _now(),
            "machine": f"{platform.machine()}, {os.cpu_count()} cpus, Python {platform.python_version()}"}


def _now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _subprocess(argv: list[str], root: Path) -> int:
    return subprocess.call(argv, cwd=root)


def reproduce(pipe: Pipeline, root: Path, lock_path: Path, *, only: tuple[str, ...] = (),
              force: tuple[str, ...] = (), dry_run: bool = False, echo: Callable[[str], None] = print,
              runner: Callable[[list[str], Path], int] | None = None) -> int:
    """Print the plan; unless dry_run, run what it says, rewriting the lock after each stage. Returns an exit code."""
    root = Path(root)
    lock = read_lock(root / lock_path)
    code = code_sha256(root)
    first = plan(pipe, lock, root, code=code, force=force, only=only)
    todo = [s.name for s in first if s.runs]
    for st in first:
        echo(("  run  " if st.runs else "  ok   ") + st.line())
    if dry_run or not todo:
        echo(f"{len(todo)} of {len(first)} stages would run" if dry_run else "every stage is up to date")
        return 0
    done: set[str] = set()
    t_all = time.perf_counter()
    while True:
        # re-plan after each stage: a restored or rebuilt output that comes out identical leaves its readers alone
        now = plan(pipe, lock, root, code=code, force=tuple(f for f in force if f not in done), only=only)
        nxt = next((s for s in now if s.runs and s.name not in done), None)
        if nxt is None:
            break
        stage = pipe.stage(nxt.name)
        echo(f"[{len(done) + 1}/{len(todo)}] {stage.name}: {stage.cmd}")
        if stage.about:
            echo(f"      {stage.about}")
        rec = run_stage(pipe, stage, root, lock, code=code, runner=runner)
        lock["stages"][stage.name] = rec
        write_lock(root / lock_path, lock)
        done.add(stage.name)
        echo(f"      done in {rec['wall_s']:.0f} s" + (" (resumed)" if rec["resumed"] else ""))
        if len(done) > 4 * len(pipe.stages):
            msg = "the pipeline keeps finding stale stages (an output that changes every run?)"
            raise StageFailed(msg)
    echo(f"{len(done)} stage(s) run in {time.perf_counter() - t_all:.0f} s; lock: {lock_path}")
    return 0
