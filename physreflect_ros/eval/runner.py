"""Run every (task, variant, seed, episode) job of an evaluation, resumably, in-process or over the graph.

In-process (default): graph.episode.run_episode with graph.factory.load_controller, the same core
calls the nodes make. With workers > 1 the jobs go to a multiprocessing pool (spawn context: no
forked torch/MuJoCo state); each worker runs torch on one thread and loads each variant's controller
once, on first use. Results come back to this process, the only writer of OUT/episodes.jsonl.

Episode records do not depend on the worker that ran them: the scene, instruction and disturbances
are functions of the sim seed, the candidates of (sim seed, step, attempt), and Controller.start_episode
resets the policy and the guidance; so a resumed or parallel run gives the same numbers.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from physreflect_ros import parallel
from physreflect_ros.eval.errors import EvalConfigError, EvalError, ResumeError
from physreflect_ros.eval.records import (
    DISTURBANCE_LEVELS,
    EPISODES_FILE,
    EXPERT,
    RECORD_VERSION,
    TASKS,
    VARIANTS,
    EpisodeLog,
    Job,
    StepCollector,
    build_record,
    make_jobs,
    missing,
    read_episodes,
    record_key,
)

CONFIG_FILE = "config.json"
SESSIONS_FILE = "sessions.jsonl"
MODES = ("in_process", "graph")
# settings that change what an episode does: a resumed run must match them exactly
FINGERPRINT_KEYS = ("disturb", "max_steps", "mode", "record_version", "reflector", "execution", "perception",
                    "camera")
# keys added later, with the value the runs before them had
FINGERPRINT_DEFAULTS: dict[str, Any] = {"perception": "privileged", "camera": {}}
Log = Callable[[str], None]


def parse_names(text: str, known: Sequence[str], what: str) -> tuple[str, ...]:
    """'all' or a comma list of known names (order kept, duplicates dropped); EvalConfigError otherwise."""
    items = [t.strip() for t in str(text).split(",") if t.strip()]
    if items == ["all"]:
        return tuple(known)
    bad = [t for t in items if t not in known]
    if bad or not items:
        msg = f"unknown {what} {', '.join(map(repr, bad)) or repr(text)}; known: {', '.join(known)} (or 'all')"
        raise EvalConfigError(msg)
    return tuple(dict.fromkeys(items))


def parse_seeds(text: str) -> tuple[int, ...]:
    """'1000' or '1000,1001,...' -> base seeds (non-negative ints, duplicates dropped)."""
    try:
        seeds = [int(s) for s in str(text).split(",") if s.strip()]
    except ValueError:
        msg = f"--seeds must be an integer or a comma list of integers, got {text!r}"
        raise EvalConfigError(msg) from None
    if not seeds or any(s < 0 for s in seeds):
        msg = f"--seeds must list non-negative integers, got {text!r}"
        raise EvalConfigError(msg)
    return tuple(dict.fromkeys(seeds))


@dataclass
class EvalConfig:
    """What to evaluate and how; validated on construction."""

    tasks: tuple[str, ...] = TASKS
    variants: tuple[str, ...] = VARIANTS
    seeds: tuple[int, ...] = (1000,)
    episodes: int = 20
    out: Path = Path("results/eval")
    models: Path = Path("models")
    disturb: str = "none"
    max_steps: int = 0  # decision-step cap per episode; 0 = the task's own
    workers: int = 1
    mode: str = "in_process"
    expert: bool = True  # add the scripted expert's row (upper bound)
    episode_timeout_s: float = 300.0  # graph mode: seconds one episode may take
    domain_id: int | None = None  # graph mode: ROS_DOMAIN_ID (None: this process's own)
    argv: list[str] = field(default_factory=list)
    # `train phase2` output: variants that reflect use its learned reflector and guidance-conditioned policy
    reflector: Path | None = None
    # `--params FILE`s, read after params/<node>.yaml in both modes (graph.params.execution_params)
    params_files: tuple[Path, ...] = ()
    # in-process: run the episodes as Ray tasks on this cluster ('auto', 'local' or an address); None: workers
    ray: str | None = None
    # where the objects in the state come from: the simulator's poses or the RGB-D camera (sim.camera)
    perception: str = "privileged"

    def __post_init__(self) -> None:
        from physreflect_ros.core.errors import ConfigError
        from physreflect_ros.graph.params import camera_track_params, execution_params

        self.out, self.models = Path(self.out), Path(self.models)
        self.reflector = None if self.reflector is None else Path(self.reflector)
        self.params_files = tuple(Path(f) for f in self.params_files)
        try:
            # the decision parameters in force: the graph's nodes read the same files
            self.execution, rest = execution_params(self.params_files)
        except ConfigError as exc:
            raise EvalConfigError(str(exc)) from None
        # camera perception's track bounds, as perception_state reads them (none without the camera)
        try:
            self.camera = camera_track_params(self.params_files) if self.perception == "camera" else {}
        except ConfigError as exc:
            raise EvalConfigError(str(exc)) from None
        if rest.get("reflector") == "learned" and self.reflector is None:
            self.reflector = Path(rest["reflector_path"])
        if self.mode == "in_process" and rest.get("policy_backend"):
            msg = (f"policy_sampler.policy_backend {rest['policy_backend']!r}: the in-process eval runs the "
                   "checkpoint's built-in policy; evaluate a policy server with --graph")
            raise EvalConfigError(msg)
        bad_tasks = [t for t in self.tasks if t not in TASKS]
        bad_vars = [v for v in self.variants if v not in VARIANTS]
        checks = {
            "tasks": (bool(self.tasks) and not bad_tasks, f"known: {TASKS}"),
            "variants": (bool(self.variants) and not bad_vars, f"known: {VARIANTS}"),
            "seeds": (bool(self.seeds) and all(int(s) >= 0 for s in self.seeds), "non-negative integers"),
            "episodes": (self.episodes >= 1, ">= 1"),
            "disturb": (self.disturb in DISTURBANCE_LEVELS, f"one of {DISTURBANCE_LEVELS}"),
            "max_steps": (self.max_steps >= 0, ">= 0 (0 = task default)"),
            "workers": (self.workers >= 1, ">= 1"),
            "mode": (self.mode in MODES, f"one of {MODES}"),
            "episode_timeout_s": (self.episode_timeout_s > 0, "> 0"),
            "domain_id": (self.domain_id is None or 0 <= self.domain_id <= 232, "in [0, 232] or None"),
            "perception": (self.perception in ("privileged", "camera"), "privileged or camera"),
        }
        for name, (ok, want) in checks.items():
            if not ok:
                msg = f"EvalConfig.{name} must be {want}, got {getattr(self, name)!r}"
                raise EvalConfigError(msg)
        if self.ray is not None and (self.mode != "in_process" or not str(self.ray).strip()):
            msg = (f"--ray runs in-process episodes on a Ray cluster: it needs an address and --in-process, "
                   f"got {self.ray!r}")
            raise EvalConfigError(msg)
        if self.mode == "graph" and self.workers != 1:
            msg = f"--graph runs one graph launch at a time: --workers must be 1, got {self.workers}"
            raise EvalConfigError(msg)

    def jobs(self) -> list[Job]:
        """Every job of this evaluation (see records.make_jobs for the order)."""
        return make_jobs(self.tasks, self.variants, self.seeds, self.episodes, self.expert)

    def checkpoint_kinds(self) -> tuple[str, ...]:
        """Checkpoint kinds the variants load ('full' always: every variant runs its policy; 'ct' for -CT's F, G)."""
        kinds = {"ct" if v == "no_cycle_training" else "full" for v in self.variants} | {"full"}
        return tuple(sorted(kinds))

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form for config.json and results.json."""
        return {
            "tasks": list(self.tasks), "variants": list(self.variants), "seeds": list(self.seeds),
            "episodes": self.episodes, "out": str(self.out), "models": str(self.models), "disturb": self.disturb,
            "max_steps": self.max_steps, "workers": self.workers, "mode": self.mode, "expert": self.expert,
            "episode_timeout_s": self.episode_timeout_s, "record_version": RECORD_VERSION,
            "reflector": None if self.reflector is None else str(self.reflector),
            "params_files": [str(f) for f in self.params_files], "execution": dict(self.execution),
            "ray": self.ray, "perception": self.perception, "camera": dict(self.camera),
        }


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def checkpoint_hashes(models: Path, kinds: Sequence[str], reflector: Path | None = None) -> dict[str, str]:
    """sha256 of each checkpoint kind the run loads (a retrained model must not be mixed into a resumed run),
    and of the learned reflector's files when one is used."""
    from physreflect_ros.core.errors import CheckpointError
    from physreflect_ros.graph.factory import checkpoint_path

    out = {}
    for kind in kinds:
        try:
            out[kind] = _sha256(checkpoint_path(models, kind))
        except CheckpointError as exc:
            raise EvalConfigError(str(exc)) from None
    if reflector is not None:
        rdir = reflector if reflector.is_dir() else reflector.parent
        rfile = reflector if reflector.is_file() else rdir / "reflector.pt"
        if not rfile.is_file():
            msg = f"--reflector {reflector}: no reflector.pt there (train one with `physreflect train phase2`)"
            raise EvalConfigError(msg)
        out["reflector"] = _sha256(rfile)
        if (rdir / "policy.pt").is_file():
            out["guided_policy"] = _sha256(rdir / "policy.pt")
    return out


def fingerprint(cfg: EvalConfig, hashes: Mapping[str, str]) -> dict[str, Any]:
    """The settings a resumed run must share with the records already in OUT."""
    d = cfg.to_dict()
    return {**{k: d[k] for k in FINGERPRINT_KEYS}, "checkpoints": dict(hashes)}


def check_resume(out: Path, fp: Mapping[str, Any]) -> dict[str, Any]:
    """Compare with OUT/config.json (ResumeError on a mismatch) and return the merged fingerprint to save."""
    path = out / CONFIG_FILE
    if not path.is_file():
        if (out / EPISODES_FILE).is_file() and (out / EPISODES_FILE).stat().st_size > 0:
            msg = f"{out / EPISODES_FILE} exists but {path} does not; cannot tell how its episodes were run"
            raise ResumeError(msg)
        return dict(fp)
    try:
        old = json.loads(path.read_text())["fingerprint"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        msg = f"{path} is not a config written by `physreflect eval`: {exc}"
        raise ResumeError(msg) from None
    def was(k: str) -> Any:  # a key added since that run: its value then was the default
        return old.get(k, FINGERPRINT_DEFAULTS.get(k))
    diffs = [f"{k}: {was(k)!r} there, {fp[k]!r} now" for k in FINGERPRINT_KEYS if was(k) != fp[k]]
    old_ck, new_ck = dict(old.get("checkpoints", {})), dict(fp["checkpoints"])
    diffs += [f"checkpoint '{k}' changed (sha256 {old_ck[k][:12]}... there, {new_ck[k][:12]}... now)"
              for k in sorted(set(old_ck) & set(new_ck)) if old_ck[k] != new_ck[k]]
    if diffs:
        msg = f"{out} holds episodes run with other settings ({'; '.join(diffs)}); use another --out"
        raise ResumeError(msg)
    return {**dict(fp), "checkpoints": {**old_ck, **new_ck}}


def machine_info() -> dict[str, Any]:
    """Where the run ran: OS, CPU, cores, Python and library versions."""
    info: dict[str, Any] = {
        "platform": platform.platform(), "machine": platform.machine(), "processor": platform.processor(),
        "node": platform.node(), "cpu_count": os.cpu_count(), "python": platform.python_version(),
    }
    try:
        info["cpus_usable"] = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        info["cpus_usable"] = os.cpu_count()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
        info["cpu_model"] = model
    except OSError:
        pass
    for mod in ("numpy", "torch", "mujoco"):
        m = sys.modules.get(mod)
        if m is not None:
            info[mod] = getattr(m, "__version__", "")
    return info


def run_meta(cfg: EvalConfig, argv: Sequence[str], checkpoints: dict[str, str]) -> dict[str, Any]:
    """What results.json and report.md say about the run: the command, its config and checkpoints,
    the machine, the git revision, the sessions logged in the output folder, the working directory."""
    from physreflect_ros.eval.report import command_line

    return {"command": command_line(argv), "config": cfg.to_dict(), "checkpoints": checkpoints,
            "machine": machine_info(), "git": git_revision(), "sessions": sessions(cfg.out), "cwd": os.getcwd()}


def git_revision(root: Path | None = None) -> dict[str, Any]:
    """HEAD commit and whether the tree had local changes (read-only git calls; empty outside a checkout)."""
    import subprocess

    cwd = root or Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=10, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"commit": head, "dirty": bool(dirty)}


# ---------------------------------------------------------------------------------------------------
# one episode -> one record


_CONTROLLERS: dict[tuple[str, str, str, str], Any] = {}


def _controller(models: str, variant: str, reflector: str | None = None,
                execution: Mapping[str, Any] | None = None) -> Any:
    """This process's controller of a variant, loaded on first use (cache per worker)."""
    key = (str(models), variant, str(reflector or ""), json.dumps(dict(execution or {}), sort_keys=True))
    if key not in _CONTROLLERS:
        from physreflect_ros.core.controller import ExecutionConfig
        from physreflect_ros.graph.factory import load_controller

        config = ExecutionConfig(variant=variant, **dict(execution or {}))
        _CONTROLLERS[key] = load_controller(models, config, reflector_path=reflector)
    return _CONTROLLERS[key]


def run_job(job: Job, cfg_d: Mapping[str, Any]) -> dict[str, Any]:
    """Run one job in this process and return its record."""
    from physreflect_ros.graph.episode import run_episode

    ctrl = None if job.variant == EXPERT else _controller(cfg_d["models"], job.variant, cfg_d.get("reflector"),
                                                          cfg_d.get("execution"))
    col = StepCollector()
    res = run_episode(job.task, job.sim_seed, source=job.source, controller=ctrl, disturbances=cfg_d["disturb"],
                      episode_id=job.episode, max_steps=cfg_d["max_steps"] or None, sink=col,
                      record_sim_state=False, perception=cfg_d.get("perception", "privileged"),
                      camera_track=cfg_d.get("camera") or None)
    disturbances = [f"{e['kind']}@{e['step']}" for e in res.events if e.get("kind") != "stage"]
    rec = build_record(
        job, cfg_d, success=res.success, failed=res.failed, steps=res.steps, stage_names=res.stage_names,
        stages_done=res.stages_done, resamples=res.resamples, reflections=res.reflections, collector=col,
        wall_s=res.wall_s, decision_ms=res.decision_ms, instruction=res.instruction, disturbances=disturbances,
        mode="in_process",
    )
    # cross-check with the runner's own counters: a mismatch means the per-step view lost steps
    if len(col.steps["energy"]) != res.steps or rec["discrepancies"] != res.discrepancies:
        msg = (f"{job.key}: collected {len(col.steps['energy'])} steps / {rec['discrepancies']} discrepancies, "
               f"the runner counted {res.steps} / {res.discrepancies}")
        raise EvalError(msg)
    return rec


# the local pool and the Ray tasks live in physreflect_ros.parallel (single_thread_pool kept importable here)
THREAD_VARS = parallel.THREAD_VARS
single_thread_pool = parallel.single_thread_pool


def _worker_run(args: tuple[Job, dict[str, Any]]) -> dict[str, Any]:
    job, cfg_d = args
    try:
        return run_job(job, cfg_d)
    except Exception as exc:
        # the traceback of a spawned worker does not reach the parent: name the job in the message
        import traceback

        msg = f"job {job.key} (sim seed {job.sim_seed}) failed: {exc}\n{traceback.format_exc()}"
        raise EvalError(msg) from None


# ---------------------------------------------------------------------------------------------------
# the whole run


@dataclass
class RunOutcome:
    """What run_eval did."""

    records: list[dict[str, Any]]  # every record of the requested jobs, in job order
    n_jobs: int
    n_skipped: int  # already in episodes.jsonl
    n_run: int
    wall_s: float
    interrupted: bool = False
    repaired_bytes: int = 0
    bad_lines: int = 0


def _progress(total: int, initial: int, enabled: bool, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="ep", disable=not enabled, dynamic_ncols=True,
                smoothing=0.05, file=sys.stderr)


def run_eval(cfg: EvalConfig, *, progress: bool = True, log: Log | None = None) -> RunOutcome:
    """Run the jobs missing from OUT/episodes.jsonl and return every requested record."""
    say = log or (lambda _m: None)
    t0 = time.perf_counter()
    started = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    cfg.out.mkdir(parents=True, exist_ok=True)
    fp = check_resume(cfg.out, fingerprint(cfg, checkpoint_hashes(cfg.models, cfg.checkpoint_kinds(), cfg.reflector)))
    (cfg.out / CONFIG_FILE).write_text(json.dumps({"fingerprint": fp, "last_config": cfg.to_dict(),
                                                   "argv": cfg.argv}, indent=2) + "\n")
    jobs = cfg.jobs()
    log_path = cfg.out / EPISODES_FILE
    cfg_d = cfg.to_dict()
    n_run, n_skip, interrupted, repaired = 0, 0, False, 0
    bar = None
    try:
        with EpisodeLog(log_path) as elog:
            # read after the tail repair: a record cut before its newline is dropped there, so it must run again
            repaired = elog.repaired_bytes
            if repaired:
                say(f"[eval] removed a torn last line ({repaired} bytes) from {log_path}")
            todo = missing(jobs, (record_key(r) for r in read_episodes(log_path).records))
            n_skip = len(jobs) - len(todo)
            if n_skip:
                say(f"[eval] resuming: {n_skip} of {len(jobs)} episodes are in {log_path}; running {len(todo)}")
            bar = _progress(len(jobs), n_skip, progress, f"eval {cfg.mode}")

            def emit(rec: dict[str, Any]) -> None:
                nonlocal n_run
                elog.append(rec)
                n_run += 1
                if bar is not None:
                    bar.set_postfix_str(f"{rec['task']}/{rec['variant']}", refresh=False)
                    bar.update(1)

            if cfg.mode == "graph":
                from physreflect_ros.eval.graph_mode import run_graph_jobs

                # the expert row has no graph: in-process, before the launches
                for job in (j for j in todo if j.variant == EXPERT):
                    emit(run_job(job, cfg_d))
                run_graph_jobs([j for j in todo if j.variant != EXPERT], cfg, emit, say)
            elif cfg.ray is None and (cfg.workers == 1 or len(todo) <= 1):
                for job in todo:
                    emit(run_job(job, cfg_d))
            else:
                for rec in parallel.map_unordered(_worker_run, [(j, cfg_d) for j in todo], workers=cfg.workers,
                                                  ray=cfg.ray):
                    emit(rec)
    except KeyboardInterrupt:
        interrupted = True
        say(f"[eval] interrupted after {n_run} new episodes; rerun the same command to resume")
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t0
        with (cfg.out / SESSIONS_FILE).open("a", encoding="utf-8") as f:
            f.write(json.dumps({"started": started, "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                                "wall_s": round(wall, 2), "jobs": len(jobs), "skipped": n_skip, "run": n_run,
                                "workers": cfg.workers, "ray": cfg.ray, "mode": cfg.mode, "interrupted": interrupted,
                                "argv": cfg.argv}) + "\n")
    contents = read_episodes(log_path)
    by_key = {record_key(r): r for r in contents.records}
    records = [by_key[j.key] for j in jobs if j.key in by_key]
    return RunOutcome(records, len(jobs), n_skip, n_run, time.perf_counter() - t0, interrupted, repaired,
                      contents.bad_lines)


def load_records(cfg: EvalConfig) -> list[dict[str, Any]]:
    """The records of cfg's jobs that OUT/episodes.jsonl holds, in job order (for --report-only)."""
    contents = read_episodes(cfg.out / EPISODES_FILE)
    by_key = {record_key(r): r for r in contents.records}
    return [by_key[j.key] for j in cfg.jobs() if j.key in by_key]


def sessions(out: Path) -> list[dict[str, Any]]:
    """Every session logged in OUT/sessions.jsonl (torn lines skipped)."""
    path = out / SESSIONS_FILE
    rows = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows
