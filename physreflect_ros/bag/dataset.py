"""Bags -> TransitionDataset: stream the Transition topic of one or many bags into training arrays.

Each physreflect_msgs/msg/Transition is one executed decision step (graph.records). A row of the
dataset is (s_t, first executed action, s_{t+1}): the *applied* action (after the controller's
clamps), which is what the physics actually received. Records that executed more than one action
per decision (execute_steps > 1) have no intermediate states, so they are skipped and counted.

Checks: every record's layout_digest must equal the expected StateSpec's digest (records of another
layout are refused by name, never mixed in). A corrupt or truncated bag keeps what was readable up
to the damage (the streaming reader stops at the first bad byte); a bag that cannot be opened at all
is reported and skipped. Neither is fatal; `LoadReport` says what happened per bag.

Episode ids are renumbered 0..E-1 in reading order (bag, then episode id), so episodes of different
bags never merge; the original (bag, episode id, task, source, success) of each renumbered episode
is kept in LoadReport.episodes.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.bag.errors import BagError
from physreflect_ros.bag.reader import ReadReport, iter_messages
from physreflect_ros.core.dataset import TransitionDataset, concat
from physreflect_ros.core.errors import DatasetError
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.graph.records import TRANSITION_TOPIC, TRANSITION_TYPE


@dataclass
class EpisodeInfo:
    """Where a renumbered episode came from and how it ended."""

    episode: int  # id in the dataset
    bag: str
    source_episode_id: int
    task: str
    source: str
    steps: int = 0
    success: bool = False
    failed_read: bool = False  # the bag was damaged inside this episode (it may be cut short)


@dataclass
class BagReport:
    """One bag's outcome."""

    path: str
    read: ReadReport | None = None
    rows: int = 0
    skipped_multi_step: int = 0
    skipped_layout: int = 0
    skipped_filter: int = 0
    error: str | None = None  # could not be read at all, or damaged part-way (read.error)

    @property
    def ok(self) -> bool:
        """True when the bag was read to its end without damage."""
        return self.error is None


@dataclass
class LoadReport:
    """What loading several bags found."""

    bags: list[BagReport] = field(default_factory=list)
    episodes: list[EpisodeInfo] = field(default_factory=list)

    @property
    def rows(self) -> int:
        """Rows kept over all bags."""
        return sum(b.rows for b in self.bags)

    @property
    def damaged(self) -> list[BagReport]:
        """Bags that were unreadable or cut short."""
        return [b for b in self.bags if not b.ok]

    def lines(self) -> list[str]:
        """Human-readable summary, one line per bag."""
        out = []
        for b in self.bags:
            skipped = b.skipped_multi_step + b.skipped_layout + b.skipped_filter
            state = "ok" if b.ok else f"DAMAGED ({b.error})"
            out.append(f"{b.path}: {b.rows} transitions, {skipped} skipped, {state}")
        return out


def find_bags(paths: Iterable[str | Path]) -> list[Path]:
    """Expand paths into bags: an .mcap file, a bag folder (holding .mcap files), or a folder of bag folders."""
    found: list[Path] = []
    for raw in paths:
        p = Path(raw)
        if p.is_file():
            found.append(p)
        elif p.is_dir():
            if any(p.glob("*.mcap")):
                found.append(p)
            else:
                subs = sorted(d for d in p.rglob("*") if d.is_dir() and any(d.glob("*.mcap")))
                if not subs:
                    msg = f"{p} holds no bag (no .mcap file below it)"
                    raise DatasetError(msg)
                found.extend(subs)
        else:
            msg = f"{p}: no such bag, folder or file"
            raise DatasetError(msg)
    return found


def iter_transitions(path: str | Path, report: ReadReport | None = None) -> Iterator[dict[str, Any]]:
    """Plain Transition records of one bag, in file order (damage ends the stream, see report)."""
    from physreflect_ros.bag.plain import from_rosbags
    from physreflect_ros.bag.typestore import store_for

    for m in iter_messages(path, topics=[TRANSITION_TOPIC], report=report):
        if m.typename != TRANSITION_TYPE:
            continue
        st = store_for(m)  # a bag of an older Transition decodes as recorded
        yield from_rosbags(st.deserialize_cdr(m.data, TRANSITION_TYPE), st)


def load_bags(
    paths: Sequence[str | Path],
    spec: StateSpec,
    *,
    sources: Sequence[str] | None = None,
    tasks: Sequence[str] | None = None,
    successful_only: bool = False,
    report: LoadReport | None = None,
) -> tuple[TransitionDataset, LoadReport]:
    """Transitions of all bags (filters: record source, task, only episodes that ended in success)."""
    ds, rep, _ = _load(paths, spec, sources, tasks, successful_only=successful_only, report=report, keep_sim=False)
    return ds, rep


def load_bags_with_sim_states(
    paths: Sequence[str | Path],
    spec: StateSpec,
    *,
    sources: Sequence[str] | None = None,
    tasks: Sequence[str] | None = None,
    successful_only: bool = False,
) -> tuple[TransitionDataset, LoadReport, list[np.ndarray]]:
    """Like load_bags, plus each row's recorded simulator state (for replaying from a dataset row)."""
    return _load(paths, spec, sources, tasks, successful_only=successful_only, report=None, keep_sim=True)


def _load(
    paths: Sequence[str | Path],
    spec: StateSpec,
    sources: Sequence[str] | None,
    tasks: Sequence[str] | None,
    *,
    successful_only: bool,
    report: LoadReport | None,
    keep_sim: bool,
) -> tuple[TransitionDataset, LoadReport, list[np.ndarray]]:
    rep = report if report is not None else LoadReport()
    digest = spec.digest
    d = spec.dim
    rows_s: list[np.ndarray] = []
    rows_a: list[np.ndarray] = []
    rows_lab: list[np.ndarray] = []
    rows_sn: list[np.ndarray] = []
    rows_ep: list[int] = []
    rows_step: list[int] = []
    rows_instr: list[int] = []
    rows_sim: list[np.ndarray] = []
    instr_index: dict[str, int] = {}
    want_src = None if sources is None else set(sources)
    want_task = None if tasks is None else set(tasks)
    for bag in find_bags(paths):
        br = BagReport(str(bag), ReadReport(bag))
        rep.bags.append(br)
        # episodes of this bag: (source episode id) -> rows buffered until we know how it ended
        pending: dict[int, dict[str, Any]] = {}
        try:
            for rec in iter_transitions(bag, br.read):
                if want_src is not None and rec["source"] not in want_src:
                    br.skipped_filter += 1
                    continue
                if want_task is not None and rec["task"] not in want_task:
                    br.skipped_filter += 1
                    continue
                if rec["layout_digest"] != digest:
                    br.skipped_layout += 1
                    continue
                if int(rec["execute_steps"]) != 1:
                    br.skipped_multi_step += 1
                    continue
                s, sn = np.asarray(rec["s_t"], np.float32), np.asarray(rec["s_next"], np.float32)
                if s.shape != (d,) or sn.shape != (d,):
                    br.skipped_layout += 1
                    continue
                eid = int(rec["episode_id"])
                ep = pending.setdefault(
                    eid, {"task": rec["task"], "source": rec["source"], "rows": [], "success": False}
                )
                ep["rows"].append(
                    (
                        s,
                        np.asarray(rec["actions"], np.float32)[:7],
                        np.asarray(rec["commanded_actions"], np.float32)[:7],
                        sn,
                        int(rec["step_id"]),
                        str(rec["instruction"]),
                        np.asarray(rec["sim_state"], np.float64) if keep_sim else None,
                    )
                )
                ep["success"] = bool(rec["success"]) or ep["success"]
        except BagError as exc:
            br.error = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # a malformed message inside an otherwise readable bag
            br.error = f"{type(exc).__name__}: {exc}"
        if br.error is None and br.read is not None and br.read.error is not None:
            br.error = br.read.error
        for eid in sorted(pending):
            ep = pending[eid]
            if successful_only and not ep["success"]:
                br.skipped_filter += len(ep["rows"])
                continue
            new_id = len(rep.episodes)
            rep.episodes.append(
                EpisodeInfo(new_id, str(bag), eid, ep["task"], ep["source"], len(ep["rows"]), ep["success"],
                            br.error is not None)
            )
            for s, a, lab, sn, step, instr, sim in sorted(ep["rows"], key=lambda r: r[4]):
                rows_s.append(s)
                rows_a.append(a)
                rows_lab.append(lab if lab.shape == a.shape else a)
                rows_sn.append(sn)
                rows_ep.append(new_id)
                rows_step.append(step)
                rows_instr.append(instr_index.setdefault(instr, len(instr_index)))
                if keep_sim and sim is not None:
                    rows_sim.append(sim)
            br.rows += len(ep["rows"])
    if not rows_s:
        msg = "no usable transitions in " + ", ".join(str(p) for p in paths) + ": " + "; ".join(rep.lines())
        raise DatasetError(msg)
    ds = TransitionDataset(
        np.stack(rows_s),
        np.stack(rows_a),
        np.stack(rows_sn),
        np.asarray(rows_ep),
        np.asarray(rows_step),
        np.asarray(rows_instr),
        tuple(instr_index),
        labels=np.stack(rows_lab),
    )
    return ds, rep, rows_sim


def load_dataset(
    paths: Sequence[str | Path],
    spec: StateSpec | None,
    *,
    sources: Sequence[str] | None = None,
    successful_only: bool = False,
    report: LoadReport | None = None,
) -> tuple[TransitionDataset, StateSpec | None]:
    """One dataset from .npz files and/or bags (concatenated, episode ids kept distinct).

    spec: the layout bags are checked against (required when any path is a bag); an .npz's own
    StateSpec is checked against it when both exist.
    """
    parts: list[TransitionDataset] = []
    out_spec = spec
    bag_paths = [p for p in paths if not str(p).endswith(".npz")]
    for p in paths:
        if str(p).endswith(".npz"):
            ds, npz_spec = TransitionDataset.load_npz(p)
            if npz_spec is not None:
                if out_spec is not None:
                    out_spec.check_same(npz_spec, f"{p}")
                out_spec = npz_spec
            parts.append(ds)
    if bag_paths:
        if out_spec is None:
            msg = "reading bags needs the expected StateSpec"
            raise DatasetError(msg)
        ds, _ = load_bags(bag_paths, out_spec, sources=sources, successful_only=successful_only, report=report)
        parts.append(ds)
    if not parts:
        msg = "no dataset paths given"
        raise DatasetError(msg)
    return concat(parts), out_spec
