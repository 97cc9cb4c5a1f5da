"""`physreflect bag export --format lerobot`: the episodes of bags as a LeRobotDataset (codebase v3.0).

Written with pyarrow and PyAV from LeRobot's layout, without importing lerobot (its wheels pin a
torch older than ours); `scripts/check_lerobot.sh` loads the result with LeRobot's own class.

    meta/info.json                            codebase_version v3.0, fps, features, path templates, totals
    meta/stats.json                           per feature min/max/mean/std/count/q01..q99 (images: per channel, 0..1)
    meta/tasks.parquet                        task (the episode's instruction l) -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, tasks, where its rows and frames lie
    data/chunk-000/file-000.parquet           one row per frame
    videos/observation.images.NAME/chunk-000/file-000.mp4   every episode's frames, one after the other

A frame is one executed decision step, from its Transition: observation.state = s_t, action = the
actions applied after the driver's clamps (commanded_action: as selected), next.done/next.success,
and the failure and guidance columns (discrepancy, delta_norm, energy, guidance_token in force,
new_guidance_token issued, the instruction l (+) g the segment was sampled with). Files roll over to
file-001... past the size limits, at episode boundaries, as LeRobot's writer does.

Time: the policy acts at 10 Hz (sim/physics.py), so fps = 10 / execute_steps and
timestamp = frame_index / fps, monotonic from 0 in every episode. The graph in simulation runs
faster than real time; when each step really happened is kept in bag_time_s.

Images (any sensor_msgs/Image topic; the recorder takes the camera with `extra_topics`): frame t
shows the newest image the camera took at or before the command of step t was issued
(ActionSegment stamp; else when s_t was observed), what the policy could have seen when it acted,
never the outcome of its own action. images.NAME.age_s says how old that image was then: a
camera slower than the decision loop repeats its last image (age grows); where an episode has no
image that early, its first image is used (age < 0); where it has none at all, a black frame (NaN).
"""

from __future__ import annotations

import json
import os
import re
import shutil
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.bag.errors import BagError

CODEBASE_VERSION = "v3.0"
CONTROL_HZ = 10  # one action per 0.1 s (sim/physics.py; trajectory_bridge's control_period_s)
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
VCODECS = ("libsvtav1", "h264")  # LeRobot's default (AV1) and the one every decoder has
ACTION_NAMES = ("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper")
IMAGE_TYPE = "sensor_msgs/msg/Image"
IMAGE_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8")
IMAGE_STATS_FRAMES = 64  # frames sampled per episode for image stats (LeRobot samples too)
MB = 1024 * 1024  # bytes of the *_size_in_mb limits (a module constant, so a test can make files roll over)

TRANSITION = "physreflect_msgs/msg/Transition"
ACTION_SEGMENT = "physreflect_msgs/msg/ActionSegment"
EPISODE_STATUS = "physreflect_msgs/msg/EpisodeStatus"
OBSERVATION = "physreflect_msgs/msg/ArmObservation"
STATE = "physreflect_msgs/msg/AbstractState"


class LeRobotExportError(BagError):
    """The bags cannot be exported as asked (no Transitions, an existing output, a bad setting...)."""


@dataclass
class LeRobotConfig:
    """How to write the dataset; every value is checked here, with the bad value in the message."""

    fps: int | None = None  # None: 10 Hz / execute_steps
    vcodec: str = "libsvtav1"
    crf: int = 30  # LeRobot's default quality
    gop: int = 2  # a key frame every 2 frames (LeRobot's g=2): random access stays cheap
    encoder_threads: int = 1  # a 2-core machine shares them with the rest
    robot_type: str = "physreflect_sim_7dof"
    chunks_size: int = 1000
    data_files_size_in_mb: int = 100
    video_files_size_in_mb: int = 200

    def __post_init__(self) -> None:
        if self.fps is not None and not (isinstance(self.fps, int) and 1 <= self.fps <= 1000):
            msg = f"fps must be an integer in 1..1000, got {self.fps!r}"
            raise LeRobotExportError(msg)
        if self.vcodec not in VCODECS:
            msg = f"vcodec must be one of {VCODECS}, got {self.vcodec!r}"
            raise LeRobotExportError(msg)
        for name, low, high in (("crf", 0, 63), ("gop", 1, 1000), ("encoder_threads", 1, 64), ("chunks_size", 1, 10**6),
                                ("data_files_size_in_mb", 1, 10**5), ("video_files_size_in_mb", 1, 10**5)):
            v = getattr(self, name)
            if not (isinstance(v, int) and low <= v <= high):
                msg = f"{name} must be an integer in {low}..{high}, got {v!r}"
                raise LeRobotExportError(msg)


@dataclass
class ExportReport:
    """What an export wrote and what it met on the way."""

    out: Path
    fps: int = 0
    episodes: int = 0
    frames: int = 0
    tasks: int = 0
    cameras: dict[str, dict[str, Any]] = field(default_factory=dict)
    damage: list[str] = field(default_factory=list)  # per damaged bag: where reading stopped
    skipped: Counter[str] = field(default_factory=Counter)  # reason -> Transitions (or images) left out
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"out": str(self.out), "fps": self.fps, "episodes": self.episodes, "frames": self.frames,
                "tasks": self.tasks, "cameras": self.cameras, "damage": self.damage,
                "skipped": dict(self.skipped), "notes": self.notes}


# ---------------------------------------------------------------------------------------------
# pass 1: what the bags hold (everything but image pixels)


@dataclass
class _Episode:
    bag: Path
    episode_id: int
    steps: dict[int, dict[str, Any]] = field(default_factory=dict)
    command_ns: dict[int, int] = field(default_factory=dict)  # step -> ActionSegment stamp
    start_ns: int | None = None  # reset: EpisodeStatus START or the step-0 ArmObservation
    task: str = ""
    variant: str = ""
    source: str = ""
    instruction: str = ""  # l, without guidance
    seed: int = -1
    success: bool = False
    termination: str = ""
    cut_short: bool = False


@dataclass
class _Camera:
    topic: str
    key: str
    height: int = 0
    width: int = 0
    stamps: list[int] = field(default_factory=list)  # by ordinal on the topic; -1: refused
    refused: Counter[str] = field(default_factory=Counter)


@dataclass
class _BagScan:
    path: Path
    episodes: dict[int, _Episode] = field(default_factory=dict)
    cameras: dict[str, _Camera] = field(default_factory=dict)
    state_names: dict[str, list[str]] = field(default_factory=dict)  # layout digest -> field names
    damage: str | None = None
    undecodable: int = 0


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def camera_key(topic: str) -> str:
    """'/camera/overhead/image_raw' -> 'observation.images.overhead' (the camera's name in the topic)."""
    parts = [p for p in topic.strip("/").split("/") if p]
    while len(parts) > 1 and (parts[-1].startswith("image") or parts[-1] in ("color", "rgb")):
        parts.pop()
    name = re.sub(r"[^A-Za-z0-9_]+", "_", parts[-1] if parts else "camera").strip("_") or "camera"
    return f"observation.images.{name}"


# the Transition fields a frame is made of, and what a bag recorded before a field existed gets instead
_KEPT: dict[str, Any] = {
    "step_id": 0, "execute_steps": 1, "s_t": (), "actions": (), "commanded_actions": (), "delta_norm": float("nan"),
    "tau_delta": float("nan"), "energy": float("nan"), "tau_e": float("nan"), "feasible": True, "attempts": 1,
    "discrepancy": False, "reflection_triggered": False, "new_guidance_token": "", "instruction": "",
    "guidance_token": "", "stage_index": 0, "stage_advanced": False, "success": False, "done": False,
    "clamped": False, "layout_digest": "",
}


def _scan_bag(path: Path, progress: Callable[[int], None] | None) -> _BagScan:
    from physreflect_ros.bag.reader import ReadReport, iter_messages
    from physreflect_ros.bag.typestore import store_for

    scan = _BagScan(path)
    rep = ReadReport(path)
    wanted = {TRANSITION, ACTION_SEGMENT, EPISODE_STATUS, OBSERVATION, STATE, IMAGE_TYPE}
    order: list[int] = []  # episode ids in the order their first message came
    for i, m in enumerate(iter_messages(path, report=rep, typenames=wanted)):
        if progress is not None and i % 256 == 0:
            progress(i)
        try:
            msg: Any = store_for(m).deserialize_cdr(m.data, m.typename)
        except Exception:  # one malformed message: counted, the rest of the bag still counts
            scan.undecodable += 1
            if m.typename == IMAGE_TYPE:  # it keeps its place: pass 2 numbers the topic's images the same way
                _refuse(scan, m.topic, "undecodable message")
            continue
        if m.typename == IMAGE_TYPE:
            _scan_image(scan, m.topic, msg)
            continue
        eid = int(msg.episode_id)
        ep = scan.episodes.get(eid)
        if ep is None:
            ep = scan.episodes[eid] = _Episode(path, eid)
            order.append(eid)
        if m.typename == TRANSITION:
            step = int(msg.step_id)
            if step not in ep.steps:  # a repeat (a re-sent record) keeps the first
                rec = {k: getattr(msg, k, default) for k, default in _KEPT.items()}
                rec["stamp_ns"] = _stamp(msg)
                ep.steps[step] = rec
            ep.task = ep.task or str(msg.task)
            ep.variant = ep.variant or str(msg.variant)
            ep.source = ep.source or str(msg.source)
            ep.success = ep.success or bool(msg.success)
        elif m.typename == ACTION_SEGMENT:
            ep.command_ns.setdefault(int(msg.step_id), _stamp(msg))
        elif m.typename == EPISODE_STATUS:
            ep.task, ep.variant = ep.task or str(msg.task), ep.variant or str(msg.variant)
            ep.instruction = ep.instruction or str(msg.instruction)
            ep.seed = int(msg.seed)
            if int(msg.event) == 0 and ep.start_ns is None:
                ep.start_ns = _stamp(msg)
            if msg.done:
                ep.success, ep.termination = bool(msg.success), str(msg.termination_reason)
        elif m.typename == OBSERVATION:
            if int(msg.step_id) == 0 and ep.start_ns is None:
                ep.start_ns = _stamp(msg)
            ep.instruction = ep.instruction or str(msg.instruction)
        elif m.typename == STATE:
            ep.instruction = ep.instruction or str(msg.instruction)
            if len(msg.field_names):
                scan.state_names.setdefault(str(msg.layout_digest), [str(n) for n in msg.field_names])
    scan.episodes = {eid: scan.episodes[eid] for eid in order if scan.episodes[eid].steps}
    if rep.error is not None:
        scan.damage = f"{path}: {rep.error}"
        if scan.episodes:  # the episode being written when the bag was cut may lack its last steps
            scan.episodes[order[-1] if order[-1] in scan.episodes else list(scan.episodes)[-1]].cut_short = True
    return scan


def _camera(scan: _BagScan, topic: str) -> _Camera:
    cam = scan.cameras.get(topic)
    if cam is None:
        cam = scan.cameras[topic] = _Camera(topic, camera_key(topic))
    return cam


def _refuse(scan: _BagScan, topic: str, why: str) -> None:
    cam = _camera(scan, topic)
    cam.refused[why] += 1
    cam.stamps.append(-1)


def _scan_image(scan: _BagScan, topic: str, msg: Any) -> None:
    cam = _camera(scan, topic)
    h, w, enc, step, size = int(msg.height), int(msg.width), str(msg.encoding), int(msg.step), len(msg.data)
    why = ""
    if enc not in IMAGE_ENCODINGS:
        why = f"encoding {enc!r} (not one of {', '.join(IMAGE_ENCODINGS)})"
    elif h < 1 or w < 1 or step < w * (4 if enc.endswith("a8") else 3) or size != h * step:
        why = f"size {w}x{h}, step {step} and {size} bytes do not agree"
    elif cam.height and (h, w) != (cam.height, cam.width):
        why = f"size {w}x{h} (the camera's first image is {cam.width}x{cam.height})"
    elif h % 2 or w % 2:
        why = f"size {w}x{h} is odd (yuv420p video needs an even width and height)"
    if why:
        _refuse(scan, topic, why)
        return
    cam.height, cam.width = h, w
    cam.stamps.append(_stamp(msg))


# ---------------------------------------------------------------------------------------------
# frames: the episodes' columns and, per camera, which image each frame shows


@dataclass
class _Frames:
    episode: _Episode
    records: list[dict[str, Any]]
    picks: dict[str, np.ndarray] = field(default_factory=dict)  # camera topic -> image ordinal per frame (-1 black)
    ages: dict[str, np.ndarray] = field(default_factory=dict)  # camera topic -> age in s per frame


def _select(scans: Sequence[_BagScan], report: ExportReport) -> list[_Frames]:
    """Episodes in reading order, each a list of step records of one layout and one execute_steps."""
    layouts: Counter[tuple[str, int]] = Counter()
    ns: Counter[int] = Counter()
    for scan in scans:
        for ep in scan.episodes.values():
            for r in ep.steps.values():
                layouts[(str(r["layout_digest"]), len(r["s_t"]))] += 1
                ns[int(r["execute_steps"])] += 1
    if not layouts:
        return []
    # the layout and segment length of most Transitions; others are left out by name, never mixed in
    layout, n = layouts.most_common(1)[0][0], ns.most_common(1)[0][0]
    out: list[_Frames] = []
    for scan in scans:
        for ep in scan.episodes.values():
            recs = [ep.steps[k] for k in sorted(ep.steps)]
            bad_layout = [r for r in recs if (str(r["layout_digest"]), len(r["s_t"])) != layout]
            bad_n = [r for r in recs if int(r["execute_steps"]) != n or len(r["actions"]) != 7 * n]
            if bad_layout or bad_n:
                why = (f"another state layout than {layout[0] or 'unnamed'} ({layout[1]} dims)" if bad_layout
                       else f"execute_steps other than {n}")
                report.skipped[f"episode with {why}"] += len(recs)
                report.notes.append(f"{ep.bag} episode {ep.episode_id}: left out ({why})")
                continue
            gaps = int(recs[-1]["step_id"]) - int(recs[0]["step_id"]) + 1 - len(recs)
            if gaps:
                report.notes.append(f"{ep.bag} episode {ep.episode_id}: {gaps} decision steps missing in the bag "
                                    "(frames are consecutive; step_id keeps the bag's numbering)")
            out.append(_Frames(ep, recs))
    return out


def _pick_images(frames: list[_Frames], scans: Sequence[_BagScan]) -> None:
    """For every camera and frame: the image ordinal to show and its age (see the module docstring)."""
    by_bag: dict[Path, list[_Frames]] = {}
    for f in frames:
        by_bag.setdefault(f.episode.bag, []).append(f)
    topics = sorted({t for s in scans for t in s.cameras})
    for scan in scans:
        bag_frames = by_bag.get(scan.path, [])
        prev_end = -(2**62)
        for f in bag_frames:
            ep, recs = f.episode, f.records
            step_ns = np.array([int(r["stamp_ns"]) for r in recs], dtype=np.int64)
            start = ep.start_ns if ep.start_ns is not None else prev_end
            end = int(step_ns.max())
            prev_end = end
            # reference time of frame t: the command of step t; else when s_t was observed (step t-1's Transition)
            ref = np.empty(len(recs), dtype=np.int64)
            for t, r in enumerate(recs):
                cmd = ep.command_ns.get(int(r["step_id"]))
                ref[t] = cmd if cmd is not None else (step_ns[t - 1] if t else start)
            for topic in topics:
                cam = scan.cameras.get(topic)
                stamps = np.asarray(cam.stamps if cam else [], dtype=np.int64)
                ordinals = np.flatnonzero((stamps >= start) & (stamps <= end) & (stamps >= 0))
                pick = np.full(len(recs), -1, dtype=np.int64)
                age = np.full(len(recs), np.nan, dtype=np.float32)
                if ordinals.size:
                    order = ordinals[np.argsort(stamps[ordinals], kind="stable")]
                    sorted_ns = stamps[order]
                    pos = np.searchsorted(sorted_ns, ref, side="right") - 1  # newest at or before ref
                    pos = np.where(pos < 0, 0, pos)  # none that early: the episode's first image
                    pick = order[pos]
                    age = ((ref - sorted_ns[pos]) / 1e9).astype(np.float32)
                f.picks[topic], f.ages[topic] = pick, age


# ---------------------------------------------------------------------------------------------
# statistics, as LeRobot's compute_stats lays them out


def _stats(values: np.ndarray) -> dict[str, np.ndarray] | None:
    """min/max/mean/std/count/quantiles over axis 0 of finite rows; None when no row is finite."""
    arr = np.asarray(values, dtype=np.float64)
    arr = arr.reshape(len(arr), -1) if arr.ndim > 1 else arr.reshape(-1, 1)
    arr = arr[np.isfinite(arr).all(axis=1)]
    if not len(arr):
        return None
    out = {"min": arr.min(0), "max": arr.max(0), "mean": arr.mean(0), "std": arr.std(0),
           "count": np.array([len(arr)])}
    for q, v in zip(QUANTILES, np.quantile(arr, QUANTILES, axis=0), strict=True):
        out[f"q{round(q * 100):02d}"] = v
    return out


def _image_stats(samples: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of (K, H, W, 3) uint8 frames in [0, 1], each of shape (3, 1, 1)."""
    px = samples.reshape(-1, 3).astype(np.float64) / 255.0
    st = _stats(px)
    if st is None:  # pragma: no cover - uint8 pixels are always finite
        msg = "image statistics over no pixels"
        raise LeRobotExportError(msg)
    return {k: (v if k == "count" else v.reshape(3, 1, 1)) for k, v in st.items()} | {"count": np.array([len(samples)])}


def _aggregate(per_episode: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Dataset statistics from episode statistics: count-weighted, as LeRobot's aggregate_stats."""
    counts = np.array([float(s["count"][0]) for s in per_episode])
    total = counts.sum()

    def weighted(key: str) -> np.ndarray:
        stacked = np.stack([s[key] for s in per_episode])
        w = counts.reshape((-1,) + (1,) * (stacked.ndim - 1))
        return np.asarray((stacked * w).sum(0) / total)

    mean = weighted("mean")
    var = sum((s["std"] ** 2 + (s["mean"] - mean) ** 2) * c for s, c in zip(per_episode, counts, strict=True)) / total
    out = {"min": np.min(np.stack([s["min"] for s in per_episode]), 0),
           "max": np.max(np.stack([s["max"] for s in per_episode]), 0),
           "mean": mean, "std": np.sqrt(var), "count": np.array([int(total)])}
    for q in QUANTILES:
        key = f"q{round(q * 100):02d}"
        out[key] = weighted(key)
    return out


def _jsonable(stats: dict[str, np.ndarray]) -> dict[str, Any]:
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


# ---------------------------------------------------------------------------------------------
# writers: parquet and mp4 files that roll over at episode boundaries


def _next_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    return (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)


class _RollingParquet:
    """Tables appended to TEMPLATE's chunk-CCC/file-FFF.parquet, a new file once the current one is full."""

    def __init__(self, root: Path, template: str, schema: Any, limit_mb: int, chunks_size: int) -> None:
        self.root, self.template, self.schema = root, template, schema
        self.limit = limit_mb * MB
        self.chunks_size = chunks_size
        self.chunk, self.file, self.bytes = 0, 0, 0
        self.writer: Any = None

    def place(self, nbytes: int) -> tuple[int, int]:
        """(chunk, file) the next table of nbytes goes to, rolling over when it would overflow the file."""
        if self.writer is not None and self.bytes and self.bytes + nbytes > self.limit:
            self.writer.close()
            self.writer = None
            self.chunk, self.file = _next_file(self.chunk, self.file, self.chunks_size)
            self.bytes = 0
        return self.chunk, self.file

    def write(self, table: Any) -> tuple[int, int]:
        """Append one table (one episode's rows); returns where it went."""
        import pyarrow.parquet as pq

        where = self.place(int(table.nbytes))
        if self.writer is None:
            path = self.root / self.template.format(chunk_index=self.chunk, file_index=self.file)
            path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(str(path), self.schema, compression="snappy")
        self.writer.write_table(table)
        self.bytes += int(table.nbytes)
        return where

    def close(self) -> None:
        """Finish the open file."""
        if self.writer is not None:
            self.writer.close()
            self.writer = None


class _VideoWriter:
    """One camera's frames, every episode after the previous, into mp4 files of yuv420p video."""

    def __init__(self, root: Path, cam: _Camera, fps: int, cfg: LeRobotConfig) -> None:
        self.root, self.key, self.fps, self.cfg = root, cam.key, fps, cfg
        self.height, self.width = cam.height, cam.width
        self.chunk, self.file = 0, 0
        self.container: Any = None
        self.stream: Any = None
        self.frames_in_file = 0
        self.bytes = 0
        self.first_path: Path | None = None

    def begin_episode(self) -> tuple[int, int, float]:
        """(chunk, file, from_timestamp s) of the episode about to start, rolling over a full file first."""
        if self.container is not None and self.bytes >= self.cfg.video_files_size_in_mb * MB:
            self._close()
            self.chunk, self.file = _next_file(self.chunk, self.file, self.cfg.chunks_size)
        if self.container is None:
            self._open()
        return self.chunk, self.file, self.frames_in_file / self.fps

    def _open(self) -> None:
        import av

        path = self.root / VIDEO_PATH.format(video_key=self.key, chunk_index=self.chunk, file_index=self.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.first_path = self.first_path or path
        opts = {"g": str(self.cfg.gop), "crf": str(self.cfg.crf)}
        if self.cfg.vcodec == "libsvtav1":
            opts["preset"] = "12"  # LeRobot's: the fastest
            opts["svtav1-params"] = f"lp={self.cfg.encoder_threads}"
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr otherwise; errors only
        else:
            opts["threads"] = str(self.cfg.encoder_threads)
        self.container = av.open(str(path), "w")
        self.stream = self.container.add_stream(self.cfg.vcodec, rate=self.fps, options=opts)
        self.stream.width, self.stream.height, self.stream.pix_fmt = self.width, self.height, "yuv420p"
        self.frames_in_file, self.bytes = 0, 0

    def add(self, rgb: np.ndarray) -> None:
        """Encode one (H, W, 3) uint8 frame at the next frame time of the file."""
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")
        frame.pts, frame.time_base = self.frames_in_file, Fraction(1, self.fps)
        self._mux(self.stream.encode(frame))
        self.frames_in_file += 1

    def end_episode(self) -> float:
        """to_timestamp (s) of the episode just fed."""
        return self.frames_in_file / self.fps

    def _mux(self, packets: Iterable[Any]) -> None:
        for p in packets:
            self.bytes += int(p.size)
            self.container.mux(p)

    def _close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode())  # flush the encoder's delayed frames
            self.container.close()
            self.container = self.stream = None

    def close(self) -> None:
        """Finish the open file."""
        self._close()

    def info(self) -> dict[str, Any]:
        """The feature's video info, read back from the first file as LeRobot's get_video_info does."""
        import av

        if self.first_path is None:
            return {}
        with av.open(str(self.first_path)) as c:
            s = c.streams.video[0]
            return {"video.height": s.height, "video.width": s.width,
                    "video.codec": s.codec_context.codec.canonical_name, "video.pix_fmt": s.pix_fmt,
                    "video.is_depth_map": False, "video.fps": int(s.base_rate or self.fps), "video.channels": 3,
                    "has_audio": False}


# ---------------------------------------------------------------------------------------------
# the export


def _features(dim: int, n: int, state_names: list[str] | None, cameras: Sequence[_Camera]) -> dict[str, dict[str, Any]]:
    act_names = list(ACTION_NAMES) if n == 1 else [f"{k}.{a}" for k in range(n) for a in ACTION_NAMES]

    def scalar(dtype: str) -> dict[str, Any]:
        return {"dtype": dtype, "shape": [1], "names": None}

    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [dim],
                              "names": state_names or [f"s{i}" for i in range(dim)]},
        "action": {"dtype": "float32", "shape": [7 * n], "names": act_names},
        # the names below start with neither 'observation' nor 'action', so LeRobot's policies take none as input
        "commanded_action": {"dtype": "float32", "shape": [7 * n], "names": act_names},
        "next.done": scalar("bool"),
        "next.success": scalar("bool"),
        "discrepancy": scalar("bool"),
        "delta_norm": scalar("float32"),
        "tau_delta": scalar("float32"),
        "energy": scalar("float32"),
        "tau_e": scalar("float32"),
        "feasible": scalar("bool"),
        "attempts": scalar("int64"),
        "clamped": scalar("bool"),
        "reflection_triggered": scalar("bool"),
        "guidance_token": scalar("string"),
        "new_guidance_token": scalar("string"),
        "instruction": scalar("string"),
        "stage_index": scalar("int64"),
        "stage_advanced": scalar("bool"),
        "step_id": scalar("int64"),
        "bag_time_s": scalar("float64"),
    }
    for cam in cameras:
        feats[cam.key.replace("observation.images.", "images.") + ".age_s"] = scalar("float32")
    for cam in cameras:
        feats[cam.key] = {"dtype": "video", "shape": [cam.height, cam.width, 3],
                          "names": ["height", "width", "channels"], "info": None}
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
        feats[k] = scalar("float32" if k == "timestamp" else "int64")
    return feats


def _arrow_type(ft: dict[str, Any]) -> Any:
    import pyarrow as pa

    base = {"float32": pa.float32(), "float64": pa.float64(), "int64": pa.int64(), "bool": pa.bool_(),
            "string": pa.string()}[ft["dtype"]]
    return base if list(ft["shape"]) == [1] else pa.list_(base, int(ft["shape"][0]))  # fixed size, as datasets'


def _episode_columns(f: _Frames, cameras: Sequence[_Camera], *, ep_index: int, first_index: int, task_index: int,
                     fps: int) -> dict[str, np.ndarray | list[Any]]:
    recs, n = f.records, len(f.records)
    start = f.episode.start_ns if f.episode.start_ns is not None else int(recs[0]["stamp_ns"])

    def col(key: str, dtype: Any) -> np.ndarray:
        return np.array([r[key] for r in recs], dtype=dtype)

    cols: dict[str, np.ndarray | list[Any]] = {
        "observation.state": np.stack([np.asarray(r["s_t"], np.float32) for r in recs]),
        "action": np.stack([np.asarray(r["actions"], np.float32) for r in recs]),
        "commanded_action": np.stack([_same_size(r["commanded_actions"], r["actions"]) for r in recs]),
        "next.done": col("done", bool),
        "next.success": col("success", bool),
        "discrepancy": col("discrepancy", bool),
        "delta_norm": col("delta_norm", np.float32),
        "tau_delta": col("tau_delta", np.float32),
        "energy": col("energy", np.float32),
        "tau_e": col("tau_e", np.float32),
        "feasible": col("feasible", bool),
        "attempts": col("attempts", np.int64),
        "clamped": col("clamped", bool),
        "reflection_triggered": col("reflection_triggered", bool),
        "guidance_token": [str(r["guidance_token"]) for r in recs],
        "new_guidance_token": [str(r["new_guidance_token"]) for r in recs],
        "instruction": [str(r["instruction"]) for r in recs],
        "stage_index": col("stage_index", np.int64),
        "stage_advanced": col("stage_advanced", bool),
        "step_id": col("step_id", np.int64),
        "bag_time_s": (col("stamp_ns", np.int64) - start) / 1e9,
    }
    for cam in cameras:
        cols[cam.key.replace("observation.images.", "images.") + ".age_s"] = f.ages[cam.topic]
    frame_index = np.arange(n, dtype=np.int64)
    # frame_index / fps in float32, as LeRobot stores it: exact to far better than its 1e-4 s tolerance
    cols["timestamp"] = (frame_index / fps).astype(np.float32)
    cols["frame_index"] = frame_index
    cols["episode_index"] = np.full(n, ep_index, dtype=np.int64)
    cols["index"] = np.arange(first_index, first_index + n, dtype=np.int64)
    cols["task_index"] = np.full(n, task_index, dtype=np.int64)
    return cols


def _same_size(commanded: Any, applied: Any) -> np.ndarray:
    c = np.asarray(commanded, np.float32)
    return c if c.shape == np.asarray(applied).shape else np.asarray(applied, np.float32)  # old bags: none recorded


def _table(cols: dict[str, Any], schema: Any) -> Any:
    import pyarrow as pa

    arrays = []
    for fld in schema:
        v = cols[fld.name]
        if pa.types.is_fixed_size_list(fld.type):
            flat = pa.array(np.ascontiguousarray(v).reshape(-1), type=fld.type.value_type)
            arrays.append(pa.FixedSizeListArray.from_arrays(flat, fld.type.list_size))
        else:
            arrays.append(pa.array(v, type=fld.type))
    return pa.Table.from_arrays(arrays, schema=schema)


def _task_of(ep: _Episode, recs: list[dict[str, Any]]) -> str:
    # l as the episode was given it; the Transition's instruction carries l (+) g once guidance is in force
    if ep.instruction:
        return ep.instruction
    for r in recs:
        if not r["guidance_token"] and r["instruction"]:
            return str(r["instruction"])
    return ep.task or "unknown task"


def export_lerobot(paths: Sequence[str | Path], out: str | Path, config: LeRobotConfig | None = None,
                   progress: bool = False) -> ExportReport:
    """Write the episodes of the bags (folders, .mcap files or folders of bags) as a LeRobotDataset at `out`."""
    from physreflect_ros.bag.dataset import find_bags

    cfg = config or LeRobotConfig()
    root = Path(out)
    if root.exists() and (not root.is_dir() or any(root.iterdir())):
        msg = f"{root} exists already, not overwriting."
        raise LeRobotExportError(msg)
    try:
        bags = find_bags(paths)
    except Exception as exc:  # DatasetError: no such bag
        raise LeRobotExportError(str(exc)) from exc
    report = ExportReport(root)
    scans = []
    for bag in bags:
        with _Progress(progress, f"read {bag.name}") as bar:
            scans.append(_scan_bag(bag, bar.update))
    for s in scans:
        if s.damage:
            report.damage.append(s.damage)
        if s.undecodable:
            report.skipped["undecodable message"] += s.undecodable
    frames = _select(scans, report)
    if not frames:
        where = "; ".join(report.damage) or "no physreflect_msgs/msg/Transition in them"
        msg = f"no episodes to export from {', '.join(str(b) for b in bags)}: {where}"
        raise LeRobotExportError(msg)
    n = int(frames[0].records[0]["execute_steps"])
    if cfg.fps is None and CONTROL_HZ % n:
        msg = f"execute_steps {n} gives {CONTROL_HZ}/{n} frames per second, not an integer: pass --fps"
        raise LeRobotExportError(msg)
    fps = cfg.fps or CONTROL_HZ // n
    cameras = _cameras(scans, report)
    _pick_images(frames, scans)
    digest = str(frames[0].records[0]["layout_digest"])
    names = next((s.state_names[digest] for s in scans if digest in s.state_names), None) or _known_names(digest)
    dim = len(frames[0].records[0]["s_t"])
    feats = _features(dim, n, names if names and len(names) == dim else None, cameras)
    root.mkdir(parents=True, exist_ok=True)
    try:
        _write(root, frames, scans=scans, cameras=cameras, feats=feats, fps=fps, cfg=cfg, report=report,
               progress=progress)
    except BaseException:
        # half a dataset (an error, Ctrl-C) would load as a whole one: leave nothing behind
        shutil.rmtree(root, ignore_errors=True)
        raise
    report.fps = fps
    return report


def _known_names(digest: str) -> list[str] | None:
    from physreflect_ros.state_spec import STATE_SPEC

    return list(STATE_SPEC.field_names) if digest == STATE_SPEC.digest else None


def _cameras(scans: Sequence[_BagScan], report: ExportReport) -> list[_Camera]:
    """One camera per Image topic over all bags, with one size; its refused images counted."""
    merged: dict[str, _Camera] = {}
    for s in scans:
        for topic, cam in s.cameras.items():
            m = merged.setdefault(topic, _Camera(topic, cam.key, cam.height, cam.width))
            if not m.height:
                m.height, m.width = cam.height, cam.width
            if cam.height and (cam.height, cam.width) != (m.height, m.width):
                msg = (f"camera {topic}: images of {cam.width}x{cam.height} in {s.path}, of {m.width}x{m.height} in "
                       "an earlier bag; one video needs one size")
                raise LeRobotExportError(msg)
            for why, k in cam.refused.items():
                report.skipped[f"image on {topic}: {why}"] += k
    keys: Counter[str] = Counter()
    out = []
    for topic in sorted(merged):
        cam = merged[topic]
        if not cam.height:
            report.notes.append(f"camera {topic}: no usable image, not exported")
            continue
        keys[cam.key] += 1
        if keys[cam.key] > 1:  # two topics naming the same camera: keep both
            cam.key = f"{cam.key}_{keys[cam.key]}"
        out.append(cam)
    return out


def _write(root: Path, frames: list[_Frames], *, scans: Sequence[_BagScan], cameras: list[_Camera],
           feats: dict[str, dict[str, Any]], fps: int, cfg: LeRobotConfig, report: ExportReport,
           progress: bool) -> None:
    import pyarrow as pa

    data_schema = pa.schema([(k, _arrow_type(ft)) for k, ft in feats.items() if ft["dtype"] != "video"])
    data = _RollingParquet(root, DATA_PATH, data_schema, cfg.data_files_size_in_mb, cfg.chunks_size)
    videos = {c.topic: _VideoWriter(root, c, fps, cfg) for c in cameras}
    tasks: dict[str, int] = {}
    rows: list[dict[str, Any]] = []
    ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
    index = 0
    try:
        for ep_index, f in enumerate(frames):
            task = _task_of(f.episode, f.records)
            task_index = tasks.setdefault(task, len(tasks))
            cols = _episode_columns(f, cameras, ep_index=ep_index, first_index=index, task_index=task_index, fps=fps)
            chunk, file = data.write(_table(cols, data_schema))
            n = len(f.records)
            ep = f.episode
            rows.append({"episode_index": ep_index, "tasks": [task], "length": n,
                         "data/chunk_index": chunk, "data/file_index": file,
                         "dataset_from_index": index, "dataset_to_index": index + n,
                         "physreflect/bag": str(ep.bag), "physreflect/episode_id": ep.episode_id,
                         "physreflect/task": ep.task, "physreflect/variant": ep.variant,
                         "physreflect/source": ep.source, "physreflect/seed": ep.seed,
                         "physreflect/success": bool(ep.success or cols["next.success"][-1]),
                         "physreflect/termination_reason": ep.termination, "physreflect/cut_short": ep.cut_short})
            ep_stats.append({k: s for k, v in cols.items()
                             if feats[k]["dtype"] != "string" and (s := _stats(np.asarray(v))) is not None})
            index += n
        data.close()
        if cameras:
            _encode_videos(frames, scans=scans, cameras=cameras, videos=videos, rows=rows, ep_stats=ep_stats,
                           report=report, progress=progress)
    finally:
        data.close()
        for v in videos.values():
            v.close()
    for c in cameras:
        feats[c.key]["info"] = videos[c.topic].info()
    _write_meta(root, feats, fps=fps, cfg=cfg, tasks=tasks, rows=rows, ep_stats=ep_stats, videos=bool(cameras))
    report.episodes, report.frames, report.tasks = len(frames), index, len(tasks)


def _encode_videos(frames: list[_Frames], *, scans: Sequence[_BagScan], cameras: list[_Camera],
                   videos: dict[str, _VideoWriter], rows: list[dict[str, Any]],
                   ep_stats: list[dict[str, dict[str, np.ndarray]]], report: ExportReport, progress: bool) -> None:
    """Pass 2, per bag: stream its images once and feed each camera's frames in dataset order."""
    from physreflect_ros.bag.reader import ReadReport, iter_messages
    from physreflect_ros.bag.typestore import store_for
    from physreflect_ros.policies.errors import PolicyInputError
    from physreflect_ros.policies.remote.images import image_from_buffer

    topics = [c.topic for c in cameras]
    first_of_bag: dict[Path, int] = {}
    for i, f in enumerate(frames):
        first_of_bag.setdefault(f.episode.bag, i)
    for scan in scans:
        eps = [i for i, f in enumerate(frames) if f.episode.bag == scan.path]
        if not eps:
            continue
        feeds = {c.topic: _CameraFeed(c, videos[c.topic], [(i, frames[i].picks[c.topic]) for i in eps], rows, ep_stats)
                 for c in cameras}
        with _Progress(progress, f"encode {scan.path.name}") as bar:
            for k, m in enumerate(iter_messages(scan.path, topics=topics, report=ReadReport(scan.path),
                                                typenames=[IMAGE_TYPE])):
                if k % 64 == 0:
                    bar.update(k)
                feed = feeds[m.topic]
                ordinal = feed.seen
                feed.seen += 1
                if ordinal not in feed.needed:
                    continue
                try:
                    msg: Any = store_for(m).deserialize_cdr(m.data, m.typename)
                    rgb = image_from_buffer(msg.data, int(msg.height), int(msg.width), str(msg.encoding), int(msg.step))
                except (PolicyInputError, ValueError, TypeError):  # it passed pass 1's checks; counted if it fails
                    rgb = None
                feed.offer(ordinal, rgb)
        for feed in feeds.values():
            lost = feed.finish()
            if lost:
                report.skipped[f"image on {feed.cam.topic}: unreadable in the second pass (black frame)"] += lost
    for c in cameras:
        picks = np.concatenate([f.picks[c.topic] for f in frames])
        ages = np.concatenate([f.ages[c.topic] for f in frames])
        fresh = ages[np.isfinite(ages)]
        report.cameras[c.key] = {
            "topic": c.topic, "size": [c.width, c.height], "frames": len(picks),
            "distinct_images": len({(f.episode.bag, int(p)) for f in frames for p in f.picks[c.topic] if p >= 0}),
            "black_frames": int((picks < 0).sum()),
            "age_s_median": float(np.median(fresh)) if fresh.size else None,
            "taken_after_the_command": int((fresh < 0).sum()),
        }


class _CameraFeed:
    """Frames of one camera for one bag's episodes, emitted in order as their images arrive."""

    def __init__(self, cam: _Camera, video: _VideoWriter, episodes: list[tuple[int, np.ndarray]],
                 rows: list[dict[str, Any]], ep_stats: list[dict[str, dict[str, np.ndarray]]]) -> None:
        self.cam, self.video, self.rows, self.ep_stats = cam, video, rows, ep_stats
        self.queue = [(ep, int(t), int(p)) for ep, picks in episodes for t, p in enumerate(picks)]
        self.lengths = {ep: len(picks) for ep, picks in episodes}
        self.remaining = Counter(p for _, _, p in self.queue if p >= 0)  # uses left per image
        self.needed = set(self.remaining)
        self.cache: dict[int, np.ndarray | None] = {}
        self.pos = 0
        self.seen = 0
        self.samples: list[np.ndarray] = []
        self.lost = 0

    def offer(self, ordinal: int, rgb: np.ndarray | None) -> None:
        """An image the queue needs has been read (None: unreadable): emit every frame now ready."""
        self.cache[ordinal] = rgb
        self._drain(final=False)

    def finish(self) -> int:
        """Emit what is left (frames whose image never came are black); returns how many were lost."""
        self._drain(final=True)
        return self.lost

    def _drain(self, final: bool) -> None:
        black = np.zeros((self.cam.height, self.cam.width, 3), np.uint8)
        while self.pos < len(self.queue):
            ep, t, p = self.queue[self.pos]
            if p >= 0 and p not in self.cache and not final:
                return
            img = self.cache.get(p) if p >= 0 else black
            if img is None:
                img = black
                self.lost += p >= 0
            if t == 0:
                chunk, file, start = self.video.begin_episode()
                key = f"videos/{self.cam.key}/"
                self.rows[ep].update({key + "chunk_index": chunk, key + "file_index": file,
                                      key + "from_timestamp": start})
                self.samples = []
            self.video.add(img)
            n = self.lengths[ep]
            if t in _sample_steps(n):
                self.samples.append(img[:: max(1, img.shape[0] // 96), :: max(1, img.shape[1] // 96)])
            if t == n - 1:
                self.rows[ep][f"videos/{self.cam.key}/to_timestamp"] = self.video.end_episode()
                self.ep_stats[ep][self.cam.key] = _image_stats(np.stack(self.samples))
            if p >= 0:
                self.remaining[p] -= 1
                if not self.remaining[p]:
                    self.cache.pop(p, None)
            self.pos += 1


def _sample_steps(n: int) -> set[int]:
    return set(np.linspace(0, n - 1, min(n, IMAGE_STATS_FRAMES)).round().astype(int).tolist())


def _write_meta(root: Path, feats: dict[str, dict[str, Any]], *, fps: int, cfg: LeRobotConfig, tasks: dict[str, int],
                rows: list[dict[str, Any]], ep_stats: list[dict[str, dict[str, np.ndarray]]], videos: bool) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    meta = root / "meta"
    meta.mkdir(parents=True, exist_ok=True)
    # tasks: pandas reads the task column back as the index (LeRobot looks tasks up by index = task text)
    task_table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                           "task": pa.array(list(tasks), pa.string())})
    task_table = task_table.replace_schema_metadata({b"pandas": json.dumps(_pandas_meta()).encode()})
    pq.write_table(task_table, str(meta / "tasks.parquet"))
    # episodes: their rows, then per feature stats columns as LeRobot writes them ("stats/<feature>/<stat>")
    ep_rows = []
    for row, st in zip(rows, ep_stats, strict=True):
        r = dict(row)
        for key, s in st.items():
            for stat, v in s.items():
                r[f"stats/{key}/{stat}"] = np.asarray(v).tolist()
        r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = 0, 0
        ep_rows.append(r)
    schema = pa.Table.from_pylist(ep_rows).schema
    # a row's size does not depend on the indices it carries: place every row first, then write each file once
    limit, used, chunk, file = cfg.data_files_size_in_mb * MB, 0, 0, 0
    groups: dict[tuple[int, int], list[dict[str, Any]]] = {}
    for r in ep_rows:
        nbytes = int(pa.Table.from_pylist([r], schema=schema).nbytes)
        if used and used + nbytes > limit:
            (chunk, file), used = _next_file(chunk, file, cfg.chunks_size), 0
        r["meta/episodes/chunk_index"], r["meta/episodes/file_index"] = chunk, file
        groups.setdefault((chunk, file), []).append(r)
        used += nbytes
    for (chunk, file), group in groups.items():
        path = root / EPISODES_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_pylist(group, schema=schema), str(path), compression="snappy")
    stats_keys = {k for s in ep_stats for k in s}
    stats = {k: _jsonable(_aggregate([s[k] for s in ep_stats if k in s])) for k in feats if k in stats_keys}
    (meta / "stats.json").write_text(json.dumps(stats, indent=2))
    total = sum(int(r["length"]) for r in rows)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": cfg.robot_type,
        "total_episodes": len(rows),
        "total_frames": total,
        "total_tasks": len(tasks),
        "chunks_size": cfg.chunks_size,
        "data_files_size_in_mb": cfg.data_files_size_in_mb,
        "video_files_size_in_mb": cfg.video_files_size_in_mb,
        "fps": fps,
        "splits": {"train": f"0:{len(rows)}"},
        "data_path": DATA_PATH,
        "video_path": VIDEO_PATH if videos else None,
        "features": feats,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))


def _pandas_meta() -> dict[str, Any]:
    # what pandas' to_parquet writes for DataFrame({"task_index": ...}, index=Index(tasks, name="task"))
    return {"index_columns": ["task"], "column_indexes": [
                {"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
            "creator": {"library": "pyarrow", "version": _pyarrow_version()}, "pandas_version": "2.2.3"}


def _pyarrow_version() -> str:
    import pyarrow as pa

    return str(pa.__version__)


class _Progress:
    """A tqdm bar on stderr counting messages (shown on a terminal only), or nothing."""

    def __init__(self, enabled: bool, desc: str) -> None:
        self.bar: Any = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(desc=desc, unit=" msg", disable=None, leave=False, dynamic_ncols=True)
        self.done = 0

    def update(self, count: int) -> None:
        """Messages read so far."""
        if self.bar is not None and count > self.done:
            self.bar.update(count - self.done)
            self.done = count

    def __enter__(self) -> _Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.bar is not None:
            self.bar.close()


def summary_lines(rep: ExportReport) -> list[str]:
    """What the CLI prints: totals, cameras, what was left out and where a damaged bag stopped."""
    out = [f"wrote {rep.out}: LeRobotDataset {CODEBASE_VERSION}, {rep.episodes} episodes, {rep.frames} frames at "
           f"{rep.fps} fps, {rep.tasks} task{'' if rep.tasks == 1 else 's'}"]
    for key, c in rep.cameras.items():
        age = "" if c["age_s_median"] is None else f", median age {c['age_s_median']:.3f} s"
        out.append(f"  {key} from {c['topic']}: {c['size'][0]}x{c['size'][1]}, {c['distinct_images']} distinct images "
                   f"for {c['frames']} frames{age}, {c['black_frames']} black")
    if not rep.cameras:
        out.append("  no camera images in the bag (record them with the recorder's extra_topics, docs/usage.md)")
    for why, k in sorted(rep.skipped.items()):
        out.append(f"  left out: {k} x {why}")
    out.extend(f"  {n}" for n in rep.notes)
    out.extend(f"  bag damaged, exported up to the damage: {d}" for d in rep.damage)
    return out


__all__ = ["CODEBASE_VERSION", "ExportReport", "LeRobotConfig", "LeRobotExportError", "camera_key", "export_lerobot",
           "summary_lines"]
