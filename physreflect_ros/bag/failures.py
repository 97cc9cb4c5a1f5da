"""Bag replay -> D_fail (paper Sec. III-C): the transitions whose discrepancy exceeded tau_delta.

A failure record is (s_t, a_fail, delta_t, l) with its provenance (bag, topic, log time, episode,
step), the simulator state before the step when the bag has it (so the step can be replayed and
corrected), the privileged diagnostics, and the guidance in force. Transitions are found by
message type, so any rosbag2 MCAP bag with our Transition topic works, under any namespace.

Streaming: records go to shards of `shard_size` (data/d_fail/part_00000.npz ...) as they are
found, so memory stays bounded by one shard whatever the size of the bags; provenance goes to
index.jsonl. Bags are read in sorted order and records in file order, so a replay is deterministic.
A damaged bag contributes what was readable and is reported; with `repair=True` it is first
finalized in place (the damaged file is kept beside it).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.bag.errors import BagError
from physreflect_ros.bag.reader import ReadReport, is_finalized, iter_messages
from physreflect_ros.bag.repair import repair_bag
from physreflect_ros.bag.typestore import store_for, typestore
from physreflect_ros.graph.records import TRANSITION_TYPE


@dataclass
class FailureRecord:
    """One discrepancy-triggered failure."""

    s_t: np.ndarray
    a_fail: np.ndarray  # (n, 7) executed actions of the failing step
    delta: np.ndarray  # (D,)
    delta_norm: float
    tau_delta: float
    instruction: str
    guidance_token: str
    task: str
    variant: str
    provenance: dict[str, Any]
    sim_state: np.ndarray
    diagnostic_names: list[str]
    diagnostics: np.ndarray
    layout_digest: str = ""  # StateSpec digest of s_t (Phase II refuses another layout)
    s_next: np.ndarray | None = None  # (D,) observed s_{t+1} (checks a restored replay of the step)


@dataclass
class ReplayReport:
    """What a replay read and found."""

    bags: list[dict[str, Any]] = field(default_factory=list)
    transitions: int = 0
    failures: int = 0
    unscored: int = 0  # transitions without a prediction (variant base): no delta to test
    wall_s: float = 0.0
    shards: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"bags": self.bags, "transitions": self.transitions, "failures": self.failures,
                "unscored": self.unscored, "wall_s": round(self.wall_s, 3), "shards": self.shards,
                "transitions_per_s": round(self.transitions / self.wall_s, 1) if self.wall_s else None}


def is_failure(rec: dict[str, Any], tau_delta: float | None, flagged: bool = False) -> bool | None:
    """Whether a Transition is a failure: recorded ||delta|| > tau_delta (None when it was not scored).

    flagged: the recorded discrepancy verdict instead (global norm or any calibrated block, the test
    that triggers the reflector at run time), so D_fail holds the contexts the reflector will see.
    """
    norm = float(rec["delta_norm"])
    tau = float(rec["tau_delta"]) if tau_delta is None else float(tau_delta)
    if math.isnan(norm) or math.isnan(tau) or len(rec["delta"]) == 0:
        return None
    if flagged:
        return bool(rec["discrepancy"])
    return norm > tau


def iter_failures(
    bags: Iterable[Path], tau_delta: float | None = None, report: ReplayReport | None = None,
    repair: bool = False, progress: Any = None, *, flagged: bool = False,
) -> Iterator[FailureRecord]:
    """Stream the failures of every bag (tau_delta None = the tolerance recorded with each step)."""
    rep = report if report is not None else ReplayReport()
    for bag in bags:
        entry: dict[str, Any] = {"bag": str(bag), "transitions": 0, "failures": 0, "error": None, "repaired": False}
        rep.bags.append(entry)
        try:
            if repair and bag.is_dir() and not is_finalized(bag):
                r = repair_bag(bag)
                entry["repaired"] = True
                entry["repair"] = r.summary()
            read = ReadReport(bag)
            for m in iter_messages(bag, report=read, typenames=[TRANSITION_TYPE]):
                # an older Transition decodes as its bag recorded it (ours when the definitions agree)
                msg: Any = store_for(m).deserialize_cdr(m.data, TRANSITION_TYPE)
                entry["transitions"] += 1
                rep.transitions += 1
                if progress is not None:
                    progress.update(1)
                # fields are read off the deserialized message: converting every message to a plain
                # dict first was most of the per-message cost
                verdict = is_failure({"delta_norm": msg.delta_norm, "tau_delta": msg.tau_delta, "delta": msg.delta,
                                      "discrepancy": msg.discrepancy}, tau_delta, flagged)
                if verdict is None:
                    rep.unscored += 1
                    continue
                if not verdict:
                    continue
                entry["failures"] += 1
                rep.failures += 1
                yield _record(msg, bag, m.topic, m.log_time, tau_delta)
            if read.error:
                entry["error"] = read.error
        except BagError as exc:  # unreadable bag: report it, go on with the others
            entry["error"] = str(exc)


def _record(msg: Any, bag: Path, topic: str, log_time: int, tau: float | None) -> FailureRecord:
    """The FailureRecord of a deserialized Transition (read by attribute: no plain-dict conversion)."""
    n = int(msg.execute_steps) or 1
    return FailureRecord(
        s_t=np.asarray(msg.s_t, dtype=np.float32),
        a_fail=np.asarray(msg.actions, dtype=np.float32).reshape(n, -1),
        delta=np.asarray(msg.delta, dtype=np.float32),
        delta_norm=float(msg.delta_norm),
        tau_delta=float(msg.tau_delta) if tau is None else float(tau),
        instruction=str(msg.instruction),
        guidance_token=str(msg.guidance_token),
        task=str(msg.task),
        variant=str(msg.variant),
        provenance={"bag": str(bag), "topic": topic, "log_time_ns": int(log_time),
                    "episode_id": int(msg.episode_id), "step_id": int(msg.step_id)},
        sim_state=np.asarray(msg.sim_state, dtype=np.float64),
        diagnostic_names=list(msg.diagnostic_names),
        diagnostics=np.asarray(msg.diagnostics, dtype=np.float32),
        layout_digest=str(msg.layout_digest),
        s_next=np.asarray(msg.s_next, dtype=np.float32),
    )


class ShardWriter:
    """Writes failure records to fixed-size npz shards plus an index.jsonl of provenance."""

    def __init__(self, out: Path, shard_size: int = 5000) -> None:
        if shard_size < 1:
            msg = f"shard_size must be >= 1, got {shard_size}"
            raise BagError(msg)
        if out.exists() and any(out.iterdir()):
            msg = f"{out} exists and is not empty; choose a fresh --out"
            raise BagError(msg)
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.shard_size = shard_size
        self.buffer: list[FailureRecord] = []
        self.shards: list[str] = []
        self.index = (out / "index.jsonl").open("w")
        self.count = 0

    def add(self, rec: FailureRecord) -> None:
        """Buffer one record; write a shard when the buffer is full."""
        self.index.write(json.dumps({"row": self.count, "shard": len(self.shards), **rec.provenance,
                                     "task": rec.task, "variant": rec.variant,
                                     "instruction": rec.instruction, "guidance_token": rec.guidance_token,
                                     "delta_norm": rec.delta_norm, "tau_delta": rec.tau_delta}) + "\n")
        self.buffer.append(rec)
        self.count += 1
        if len(self.buffer) >= self.shard_size:
            self._flush()

    def _flush(self) -> None:
        if not self.buffer:
            return
        b = self.buffer
        path = self.out / f"part_{len(self.shards):05d}.npz"
        sim = [r.sim_state for r in b]
        width = max((s.size for s in sim), default=0)
        sim_arr = np.full((len(b), width), np.nan)
        for i, s in enumerate(sim):
            sim_arr[i, : s.size] = s
        # uncompressed: zlib took about half of the replay's own time; the shards are a working
        # dataset (a few MB per thousand failures), read back with np.load either way
        np.savez(
            path,
            s_t=np.stack([r.s_t for r in b]),
            a_fail=np.stack([r.a_fail[0] for r in b]),  # the first executed action (what F predicted from)
            delta=np.stack([r.delta for r in b]),
            delta_norm=np.array([r.delta_norm for r in b], dtype=np.float32),
            tau_delta=np.array([r.tau_delta for r in b], dtype=np.float32),
            instruction=np.array([r.instruction for r in b]),
            task=np.array([r.task for r in b]),
            episode_id=np.array([r.provenance["episode_id"] for r in b], dtype=np.int64),
            step_id=np.array([r.provenance["step_id"] for r in b], dtype=np.int64),
            sim_state=sim_arr,
            diagnostic_names=np.array(b[0].diagnostic_names),
            diagnostics=np.stack([_diag(r, b[0].diagnostic_names) for r in b]),
            layout_digest=np.array([r.layout_digest for r in b]),
            s_next=np.stack([r.s_next if r.s_next is not None else np.full_like(r.s_t, np.nan) for r in b]),
        )
        self.shards.append(path.name)
        self.buffer = []

    def close(self) -> None:
        """Write the last shard and the index."""
        self._flush()
        self.index.close()


def _diag(rec: FailureRecord, names: list[str]) -> np.ndarray:
    lookup = dict(zip(rec.diagnostic_names, rec.diagnostics.tolist(), strict=False))
    return np.array([lookup.get(n, np.nan) for n in names], dtype=np.float32)


def build_d_fail(
    paths: Iterable[str | Path], out: Path, *, tau_delta: float | None = None, repair: bool = False,
    shard_size: int = 5000, progress: bool = True, flagged: bool = False,
) -> ReplayReport:
    """Replay bags into D_fail under `out` (shards + index.jsonl + report.json)."""
    from tqdm import tqdm

    from physreflect_ros.bag.dataset import find_bags

    # the message types are built once per process, before wall_s starts, so wall_s and
    # transitions_per_s measure the per-transition work, comparable across bag sizes
    typestore()
    try:
        bags = sorted(find_bags(paths))
    except Exception as exc:
        raise BagError(str(exc)) from exc
    report = ReplayReport()
    writer = ShardWriter(out, shard_size)
    t0 = time.perf_counter()
    bar = tqdm(desc="replay", unit=" transitions", disable=not progress, dynamic_ncols=True)
    try:
        for rec in iter_failures(bags, tau_delta, report, repair=repair, progress=bar, flagged=flagged):
            writer.add(rec)
            bar.set_postfix(failures=report.failures, refresh=False)
    finally:
        bar.close()
        writer.close()
    report.wall_s = time.perf_counter() - t0
    report.shards = writer.shards
    (out / "report.json").write_text(json.dumps(report.to_dict(), indent=2))
    return report
