"""Fiducial tags: which tag (ArUco id) sits where on which object, and the faces that carry them.

An *entity* is one rigid object the camera tracks, with the state slot it fills (0: the manipulated
object, 1: the second entity, see sim/perception.py). Each tag is a square ArUco marker of known
side (the black square, metres) at a known pose on its entity. The marker frame is OpenCV's: x along
the marker's top edge (corner 0 -> 1), y up the marker, z out of the printed face.

The simulated objects are boxes with one tag on each of their six faces (`box_face_tags`), drawn
into a MuJoCo cube texture by `box_texture`; a robot cell lists its tags in a YAML file
(`tag_map_from_dict`, docs/camera.md).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

DICTIONARY = "DICT_4X4_50"  # the smallest ArUco grid: the largest modules on a 3 cm face
TAGS_PER_BOX = 6
MARKER_FILL = 0.66  # black square side / the face's shorter side; a white quiet zone of one module around it

# MuJoCo cube-texture faces (gridlayout letters) -> (normal, u, v) as body axes: u is the texture's
# column direction, v its row direction (measured by rendering, test/perception/test_camera_sim.py)
_FACES: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    # letter: ((axis, sign) of the normal, of u, of v)
    "R": ((0, 1), (2, -1), (1, -1)),
    "L": ((0, -1), (2, 1), (1, -1)),
    "U": ((1, 1), (0, 1), (2, 1)),
    "D": ((1, -1), (0, 1), (2, -1)),
    "F": ((2, 1), (0, 1), (1, -1)),
    "B": ((2, -1), (0, -1), (1, -1)),
}
FACE_ORDER = "RLUDFB"
_GRID_CELLS = {"U": (0, 1), "L": (1, 0), "F": (1, 1), "R": (1, 2), "B": (1, 3), "D": (2, 1)}
GRID_LAYOUT = ".U..LFRB.D.."


class TagMapError(ValueError):
    """A tag map names a tag twice, gives a non-positive size or an unusable pose."""


@dataclass(frozen=True)
class TagSpec:
    """One tag: its id, the entity it is on, its side (m) and its pose in the entity's frame."""

    tag_id: int
    entity: str
    size: float
    rot: np.ndarray  # (3, 3) marker axes in the entity frame (columns)
    pos: np.ndarray  # (3,) marker centre in the entity frame (m)


@dataclass(frozen=True)
class EntitySpec:
    """A tracked rigid object and the state slot it fills; several may compete for slot 1.

    `anchor` (base frame, m), where given, is the entity's reference position: among competing
    entities the one whose anchor is nearest to slot 0's object fills the slot, and its anchor is
    that slot's goal (table_busy: the clutter block nearest the target, to be left where it stood).
    """

    name: str
    slot: int
    anchor: tuple[float, ...] | None = None


@dataclass(frozen=True)
class TagMap:
    """Every tag and entity of a scene."""

    entities: tuple[EntitySpec, ...]
    tags: tuple[TagSpec, ...]

    def __post_init__(self) -> None:
        ids = [t.tag_id for t in self.tags]
        if len(set(ids)) != len(ids):
            dup = sorted({i for i in ids if ids.count(i) > 1})
            msg = f"tag ids {dup} are used more than once"
            raise TagMapError(msg)
        names = {e.name for e in self.entities}
        for t in self.tags:
            if t.entity not in names:
                msg = f"tag {t.tag_id} is on entity {t.entity!r}, which the map does not list"
                raise TagMapError(msg)
            if not t.size > 0:
                msg = f"tag {t.tag_id} has size {t.size}; it must be positive (metres)"
                raise TagMapError(msg)

    def by_id(self) -> dict[int, TagSpec]:
        """Tag specs by tag id."""
        return {t.tag_id: t for t in self.tags}

    def to_dict(self) -> dict[str, object]:
        """A JSON-able form (what arm_driver publishes on camera/tag_map each episode)."""
        return {
            "entities": [{"name": e.name, "slot": e.slot, "anchor": None if e.anchor is None else list(e.anchor)}
                         for e in self.entities],
            "tags": [{"id": t.tag_id, "entity": t.entity, "size": t.size, "rot": np.asarray(t.rot).ravel().tolist(),
                      "pos": np.asarray(t.pos).tolist()} for t in self.tags],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TagMap:
        """The inverse of to_dict; TagMapError names what is missing or wrong."""
        try:
            ents = tuple(EntitySpec(str(e["name"]), int(e["slot"]),
                                    None if e.get("anchor") is None else tuple(float(v) for v in e["anchor"]))
                         for e in d["entities"])
            tags = tuple(TagSpec(int(t["id"]), str(t["entity"]), float(t["size"]),
                                 np.asarray(t["rot"], dtype=np.float64).reshape(3, 3),
                                 np.asarray(t["pos"], dtype=np.float64).reshape(3))
                         for t in d["tags"])
        except (KeyError, TypeError, ValueError) as exc:
            msg = f"tag map is malformed: {type(exc).__name__}: {exc}"
            raise TagMapError(msg) from exc
        for t in tags:
            if not (np.all(np.isfinite(t.rot)) and np.allclose(t.rot @ t.rot.T, np.eye(3), atol=1e-4)):
                msg = f"tag {t.tag_id}: rot is not a rotation matrix"
                raise TagMapError(msg)
        return cls(ents, tags)


def _axis(spec: tuple[int, int]) -> np.ndarray:
    v = np.zeros(3)
    v[spec[0]] = spec[1]
    return v


def box_face_tags(entity: str, half: Sequence[float], first_id: int) -> tuple[TagSpec, ...]:
    """The six tags of a box entity (half extents `half`, m), ids first_id .. first_id + 5 in FACE_ORDER."""
    h = np.asarray(half, dtype=np.float64)
    out = []
    for i, letter in enumerate(FACE_ORDER):
        n, u, v = _FACES[letter]
        side = MARKER_FILL * 2.0 * min(h[u[0]], h[v[0]])
        rot = np.column_stack([_axis(u), -_axis(v), _axis(n)])
        out.append(TagSpec(first_id + i, entity, float(side), rot, _axis(n) * h[n[0]]))
    return tuple(out)


def marker_image(tag_id: int, modules_px: int = 8) -> np.ndarray:
    """The black-bordered marker (uint8, 0 black, 255 white), 6 modules of modules_px pixels a side."""
    import cv2

    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, DICTIONARY))
    return cv2.aruco.generateImageMarker(d, int(tag_id), 6 * modules_px)


def box_texture(half: Sequence[float], first_id: int, color: Sequence[float], px: int = 192) -> np.ndarray:
    """RGB uint8 image of a MuJoCo cube texture (gridsize 3 4, GRID_LAYOUT) with a tag on each face.

    MuJoCo stretches each square cell over its face, so each marker is drawn pre-squeezed by the
    face's aspect ratio and comes out square on the box; around it a white quiet zone of one module,
    the object's colour outside that.
    """
    import cv2

    h = np.asarray(half, dtype=np.float64)
    bg = (np.clip(np.asarray(color[:3], dtype=np.float64), 0, 1) * 255).astype(np.uint8)
    grid = np.empty((3 * px, 4 * px, 3), np.uint8)
    grid[:] = bg
    for i, letter in enumerate(FACE_ORDER):
        _n, u, v = _FACES[letter]
        eu, ev = 2 * h[u[0]], 2 * h[v[0]]
        side = MARKER_FILL * min(eu, ev)
        cell = np.empty((px, px, 3), np.uint8)
        cell[:] = bg
        qw, qh = round(px * side * 8 / 6 / eu), round(px * side * 8 / 6 / ev)  # white zone, pixels along u, v
        mw, mh = round(px * side / eu), round(px * side / ev)
        cv, cu = px // 2, px // 2
        cell[cv - qh // 2: cv - qh // 2 + qh, cu - qw // 2: cu - qw // 2 + qw] = 255
        mk = cv2.resize(marker_image(first_id + i), (mw, mh), interpolation=cv2.INTER_NEAREST)
        cell[cv - mh // 2: cv - mh // 2 + mh, cu - mw // 2: cu - mw // 2 + mw] = mk[:, :, None]
        r, c = _GRID_CELLS[letter]
        grid[r * px:(r + 1) * px, c * px:(c + 1) * px] = cell
    return grid


def _rpy(r: float, p: float, y: float) -> np.ndarray:
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def tag_map_from_dict(d: Mapping[str, Any]) -> TagMap:
    """A tag map from its YAML form (docs/camera.md): entities with a slot and tags (id, size, xyz, rpy)."""
    ents: list[EntitySpec] = []
    tags: list[TagSpec] = []
    raw = d.get("entities")
    if not isinstance(raw, list) or not raw:
        msg = "tag map needs a non-empty list 'entities'"
        raise TagMapError(msg)
    for e in raw:
        if not isinstance(e, Mapping) or "name" not in e or "slot" not in e:
            msg = f"each entity needs 'name' and 'slot', got {e!r}"
            raise TagMapError(msg)
        if int(e["slot"]) not in (0, 1):
            msg = f"entity {e['name']!r}: slot must be 0 or 1, got {e['slot']!r}"
            raise TagMapError(msg)
        ents.append(EntitySpec(str(e["name"]), int(e["slot"])))
        box = e.get("box")
        if box is not None:
            tags.extend(box_face_tags(str(e["name"]), box["half"], int(box["first_id"])))
        for t in e.get("tags", []) or []:
            xyz = np.asarray(t.get("xyz", (0, 0, 0)), dtype=np.float64)
            rpy = np.asarray(t.get("rpy", (0, 0, 0)), dtype=np.float64)
            if xyz.shape != (3,) or rpy.shape != (3,) or not np.all(np.isfinite([*xyz, *rpy])):
                msg = f"tag {t.get('id')!r}: xyz and rpy must be three finite numbers each"
                raise TagMapError(msg)
            tags.append(TagSpec(int(t["id"]), str(e["name"]), float(t["size"]), _rpy(*rpy), xyz))
    return TagMap(tuple(ents), tuple(tags))
