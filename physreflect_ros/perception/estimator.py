"""Object poses from an RGB-D frame: ArUco detection, tag poses from depth and PnP, a short track per object.

Per tag: OpenCV's ArUco detector finds the corners; `solvePnP` (IPPE_SQUARE) gives the pose from
the corners alone; where the depth image covers the marker, the marker's centre (the intersection
of its diagonals) is back-projected at its measured depth and the face normal is fitted to depth
samples inside the marker, which fixes the two weak directions of a small tag's PnP (its distance
and its tilt); the in-plane rotation stays PnP's. Per object the most frontal of its visible tags
(the largest in pixels) gives the pose.

The track (`ObjectTracker`) says of each object, at each frame, whether its pose is `fresh` (seen
now), `held` (not seen, but it was at the tcp when last seen and the gripper is closed: it moves with
the tcp), `occluded` (not seen for less than `occluded_max_s`: the last pose, marked as such) or
`lost` (no pose). A lost object is reported absent, never as a stale pose.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from physreflect_ros.perception.camera import CameraError, CameraModel
from physreflect_ros.perception.tags import DICTIONARY, EntitySpec, TagMap

STATUSES = ("fresh", "held", "occluded", "lost")
MAX_INVALID_DEPTH = 0.5  # a depth image with more invalid pixels than this is refused (REP 118: NaN = none)
MAX_PLANE_RESIDUAL = 0.004  # m; depth samples further off their plane are not all on the marker
_INSET = 0.55  # depth samples at this fraction of the way from the centre to each corner


# an object nobody carries keeps its last pose this long unseen (s): chosen on development seed 556,
# where 1 s lost the object in the closing drawer and drawer_cycle fell from 62.5% to 37.5% (base)
OCCLUDED_MAX_S = 30.0
MIN_HELD_OPENING = 0.004  # m: fingers closed on nothing meet; something held keeps them apart


def gripper_holds(command: float, opening: float) -> bool:
    """Whether the gripper may be carrying something: commanded closed, and its pads kept apart."""
    return command > 0.5 and opening > MIN_HELD_OPENING


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame: rgb (H, W, 3) uint8, depth (H, W) metres (float) or None, and its camera."""

    rgb: np.ndarray
    depth: np.ndarray | None
    camera: CameraModel


def check_frame(rgb: np.ndarray, depth: np.ndarray | None, camera: CameraModel) -> Frame:
    """A validated Frame; CameraError names what is wrong (shape, dtype, size against CameraInfo, NaN depth)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        msg = f"rgb image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
        raise CameraError(msg)
    if rgb.shape[:2] != (camera.height, camera.width):
        msg = f"rgb image is {rgb.shape[1]}x{rgb.shape[0]} but CameraInfo says {camera.width}x{camera.height}"
        raise CameraError(msg)
    if depth is not None:
        depth = check_depth(depth)
        if depth.shape != (camera.height, camera.width):
            msg = f"depth image is {depth.shape[1]}x{depth.shape[0]} but CameraInfo says {camera.width}x{camera.height}"
            raise CameraError(msg)
    return Frame(rgb, depth, camera)


def check_depth(depth: np.ndarray) -> np.ndarray:
    """Depth in metres (float32, NaN where there is no measurement); CameraError when mostly invalid."""
    depth = np.asarray(depth)
    if depth.ndim != 2:
        msg = f"depth image must be (H, W), got shape {depth.shape}"
        raise CameraError(msg)
    if depth.dtype == np.uint16:  # RealSense-style 16UC1, millimetres, 0 = no measurement
        depth = np.where(depth > 0, depth.astype(np.float32) / 1000.0, np.float32(np.nan))
    elif depth.dtype.kind != "f":
        msg = f"depth image must be float metres (32FC1) or uint16 millimetres (16UC1), got {depth.dtype}"
        raise CameraError(msg)
    invalid = ~np.isfinite(depth) | (depth <= 0)
    share = float(invalid.mean())
    if share > MAX_INVALID_DEPTH:
        msg = f"depth image is {100 * share:.0f}% NaN, inf or <= 0 (at most {100 * MAX_INVALID_DEPTH:.0f}% allowed)"
        raise CameraError(msg)
    return depth.astype(np.float32, copy=False)


@dataclass(frozen=True)
class TagPose:
    """One detected tag's pose in the base frame, and of its entity."""

    tag_id: int
    entity: str
    area_px: float
    rot: np.ndarray  # tag axes in base
    pos: np.ndarray  # tag centre in base
    entity_rot: np.ndarray
    entity_pos: np.ndarray
    from_depth: bool


def _kabsch_normal(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(axis=0)
    return np.linalg.svd(centred)[2][2]


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    s = float(np.linalg.norm(v))
    if s < 1e-9:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * ((1 - c) / s**2)


def _diagonal_centre(c: np.ndarray) -> np.ndarray:
    """Intersection of the marker's diagonals (0-2 and 1-3): the projected centre under perspective."""
    p, r = c[0], c[2] - c[0]
    q, s = c[1], c[3] - c[1]
    den = r[0] * s[1] - r[1] * s[0]
    if abs(den) < 1e-9:
        return c.mean(axis=0)
    t = ((q - p)[0] * s[1] - (q - p)[1] * s[0]) / den
    return p + t * r


class TagDetector:
    """ArUco detection and per-tag poses for one tag map."""

    def __init__(self, tag_map: TagMap, threads: int = 1) -> None:
        import cv2

        # one thread by default: the graph's nodes share the cores, and the figures of
        # `bench perception` are per core
        cv2.setNumThreads(int(threads))
        self._cv2 = cv2
        self.tag_map = tag_map
        self.specs = tag_map.by_id()
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        self.detector = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY)),
                                                params)

    def detect(self, frame: Frame) -> list[TagPose]:
        """Poses of the map's tags visible in the frame (unknown ids are ignored)."""
        cv2 = self._cv2
        gray = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self.detector.detectMarkers(gray)
        if ids is None:
            return []
        cam = frame.camera
        out = []
        for cs, tid in zip(corners, ids.ravel(), strict=True):
            spec = self.specs.get(int(tid))
            if spec is None:
                continue
            c = cs.reshape(4, 2).astype(np.float64)
            half = spec.size / 2.0
            model = np.array([[-half, half, 0], [half, half, 0], [half, -half, 0], [-half, -half, 0]])
            ok, rvec, tvec = cv2.solvePnP(model, c, cam.k, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                continue
            r_cam = cv2.Rodrigues(rvec)[0]
            t_cam = tvec.reshape(3)
            from_depth = False
            if frame.depth is not None:
                refined = self._depth_refine(frame, c, r_cam)
                if refined is not None:
                    r_cam, t_cam = refined
                    from_depth = True
            rot = cam.rot_base_cam @ r_cam
            pos = cam.to_base(t_cam[None])[0]
            e_rot = rot @ spec.rot.T
            e_pos = pos - e_rot @ spec.pos
            d1, d2 = c[2] - c[0], c[3] - c[1]
            area = 0.5 * abs(float(d1[0] * d2[1] - d1[1] * d2[0]))  # the quad's area from its diagonals
            out.append(TagPose(int(tid), spec.entity, area, rot, pos, e_rot, e_pos, from_depth))
        return out

    @staticmethod
    def _depth_refine(frame: Frame, c: np.ndarray, r_pnp: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Centre from depth at the diagonals' crossing, normal from depth samples; None without depth there."""
        assert frame.depth is not None
        cam = frame.camera
        centre = _diagonal_centre(c)
        pix = np.vstack([centre, centre + _INSET * (c - centre)])
        ij = np.rint(pix).astype(int)
        h, w = frame.depth.shape
        if np.any(ij < 0) or np.any(ij[:, 0] >= w) or np.any(ij[:, 1] >= h):
            return None
        z = frame.depth[ij[:, 1], ij[:, 0]].astype(np.float64)
        valid = np.isfinite(z) & (z > 0)
        if not valid[0] or valid.sum() < 4:
            return None
        pts = cam.backproject(pix[valid], z[valid])
        n = _kabsch_normal(pts)
        if np.dot(n, pts[0]) > 0:  # the face looks at the camera: its normal points back along the ray
            n = -n
        # a sample off the marker (an occluding finger, the table behind an edge) bends the fit:
        # then the corners alone (PnP), since the centre's depth may be the occluder's too
        resid = np.abs((pts - pts.mean(axis=0)) @ n)
        if float(resid.max()) > MAX_PLANE_RESIDUAL:
            return None
        # the normal from depth also settles IPPE's two-fold ambiguity (a small tag seen nearly
        # head-on: PnP's other solution is tilted the other way, and picked about as often)
        return _rotation_between(r_pnp[:, 2], n) @ r_pnp, pts[0]


@dataclass
class EntityEstimate:
    """What the track says of one entity at one frame."""

    name: str
    slot: int
    status: str
    pos: np.ndarray | None
    rot: np.ndarray | None
    age_s: float  # time since it was last seen (0 when fresh; inf when never seen)
    tag_id: int = -1


@dataclass
class _Track:
    pos: np.ndarray | None = None  # the last known pose (seen, or carried by the gripper)
    rot: np.ndarray | None = None
    known_at: float = -np.inf  # when that pose was last known
    seen_at: float = -np.inf  # when the object was last seen
    tcp_rel_pos: np.ndarray | None = None  # the pose in the tcp frame at the last sighting
    tcp_rel_rot: np.ndarray | None = None
    near_tcp: bool = False  # at the tcp when last seen (or last released: False)
    attached: bool = False  # in the gripper now
    tag_id: int = -1


class ObjectTracker:
    """A short track per entity: fresh, held (carried by the gripper), occluded, lost.

    Object permanence, within bounds: an object seen at the tcp and then unseen while the gripper
    holds something is carried with the tcp (held, up to held_max_s since it was last seen); when
    the gripper opens it stays where it was let go; an object nobody carries keeps its last known
    pose for occluded_max_s, then it is lost (no pose) until it is seen again.
    """

    def __init__(self, tag_map: TagMap, occluded_max_s: float = OCCLUDED_MAX_S, held_max_s: float = 10.0,
                 hold_radius: float = 0.06) -> None:
        self.tag_map = tag_map
        self.occluded_max_s = occluded_max_s
        self.held_max_s = held_max_s
        self.hold_radius = hold_radius
        self.reset()

    def reset(self) -> None:
        """Forget every track (a new episode)."""
        self.tracks = {e.name: _Track() for e in self.tag_map.entities}

    def update(self, t: float, tags: Sequence[TagPose], tcp_pos: np.ndarray, tcp_rot: np.ndarray,
               gripper_closed: bool) -> dict[str, EntityEstimate]:
        """Advance every track to time t with this frame's tag poses."""
        best: dict[str, TagPose] = {}
        for tp in tags:
            if tp.entity not in best or tp.area_px > best[tp.entity].area_px:
                best[tp.entity] = tp
        tcp = (np.asarray(tcp_pos, dtype=np.float64), np.asarray(tcp_rot, dtype=np.float64).reshape(3, 3))
        return {e.name: self._step(e, best.get(e.name), t, tcp, gripper_closed) for e in self.tag_map.entities}

    def _step(self, ent: EntitySpec, seen: TagPose | None, t: float, tcp: tuple[np.ndarray, np.ndarray],
              gripper_closed: bool) -> EntityEstimate:
        name, slot = ent.name, ent.slot
        tcp_pos, tcp_rot = tcp
        tr = self.tracks[name]
        if seen is not None:
            tr.pos, tr.rot, tr.known_at, tr.seen_at, tr.tag_id = seen.entity_pos, seen.entity_rot, t, t, seen.tag_id
            tr.tcp_rel_pos = tcp_rot.T @ (seen.entity_pos - tcp_pos)
            tr.tcp_rel_rot = tcp_rot.T @ seen.entity_rot
            tr.near_tcp = float(np.linalg.norm(seen.entity_pos - tcp_pos)) < self.hold_radius
            tr.attached = tr.near_tcp and gripper_closed
            return EntityEstimate(name, slot, "fresh", tr.pos, tr.rot, 0.0, seen.tag_id)
        if tr.pos is None:
            return EntityEstimate(name, slot, "lost", None, None, t - tr.seen_at)
        unseen = t - tr.seen_at
        if gripper_closed and (tr.attached or tr.near_tcp) and unseen <= self.held_max_s:
            assert tr.tcp_rel_pos is not None and tr.tcp_rel_rot is not None
            tr.attached = True
            tr.pos, tr.rot, tr.known_at = tcp_pos + tcp_rot @ tr.tcp_rel_pos, tcp_rot @ tr.tcp_rel_rot, t
            return EntityEstimate(name, slot, "held", tr.pos, tr.rot, unseen, tr.tag_id)
        if tr.attached and not gripper_closed:  # let go here: it stays where it was put down
            tr.attached, tr.near_tcp, tr.known_at = False, False, t
        tr.attached = False
        if t - tr.known_at <= self.occluded_max_s:
            return EntityEstimate(name, slot, "occluded", tr.pos, tr.rot, unseen, tr.tag_id)
        tr.pos = tr.rot = None
        tr.near_tcp = False
        return EntityEstimate(name, slot, "lost", None, None, unseen)


@dataclass
class CameraPerception:
    """Detector + tracker, and what they change in an observation's object slots."""

    tag_map: TagMap
    occluded_max_s: float = OCCLUDED_MAX_S
    held_max_s: float = 10.0
    detector: TagDetector = field(init=False)
    tracker: ObjectTracker = field(init=False)
    last_latency_s: float = 0.0

    def __post_init__(self) -> None:
        self.detector = TagDetector(self.tag_map)
        self.tracker = ObjectTracker(self.tag_map, self.occluded_max_s, self.held_max_s)

    def update(self, frame: Frame, t: float, tcp_pos: np.ndarray, tcp_rot: np.ndarray,
               gripper_closed: bool) -> dict[str, EntityEstimate]:
        """Detect, estimate and track; the per-frame cost is kept in last_latency_s."""
        t0 = time.perf_counter()
        tags = self.detector.detect(frame)
        est = self.tracker.update(t, tags, tcp_pos, tcp_rot, gripper_closed)
        self.last_latency_s = time.perf_counter() - t0
        return est


def apply_estimates(objects: np.ndarray, present: np.ndarray, goals: np.ndarray,
                    estimates: dict[str, EntityEstimate],
                    tag_map: TagMap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Object slots (objects, present, goals) with the camera's positions where a tracked entity fills them.

    Slot 0 takes its entity's position (absent while it is lost). Slot 1, where entities compete
    for it, takes the one whose anchor is nearest to slot 0's object (or the only one), and that
    anchor as its goal. A slot no entity fills (a drawer handle, a socket: fixture points) keeps
    the observation's value.
    """
    objs = np.array(objects, dtype=np.float64, copy=True)
    pres = np.array(present, dtype=np.float64, copy=True)
    gls = np.array(goals, dtype=np.float64, copy=True)
    ref = None
    for k in range(min(2, len(pres))):
        cands = [e for e in tag_map.entities if e.slot == k and e.name in estimates]
        if not cands:
            continue
        ent = cands[0]
        if len(cands) > 1 and ref is not None:
            ent = min(cands, key=lambda e: float(np.linalg.norm(
                (np.asarray(e.anchor) if e.anchor is not None else _pos_or_far(estimates[e.name])) - ref)))
        est = estimates[ent.name]
        if est.pos is None:
            objs[k], pres[k] = 0.0, 0.0
        else:
            objs[k], pres[k] = est.pos, 1.0
        if ent.anchor is not None:
            gls[k] = ent.anchor
        if k == 0:
            ref = est.pos if est.pos is not None else None
    return objs, pres, gls


def _pos_or_far(e: EntityEstimate) -> np.ndarray:
    return e.pos if e.pos is not None else np.full(3, 1e6)
