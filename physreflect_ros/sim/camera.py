"""The simulated RGB-D camera: tags on the task's free boxes, rendering, intrinsics and extrinsics.

Every free box of a task (sim/tasks/base.py `Task.free_box`) carries one ArUco tag on each face,
drawn into a cube texture (perception/tags.py); the texture is visual only, so the physics is the
one without it. A MuJoCo camera looks along its -z axis with y up; the optical frame of
CameraModel (REP 103) is that frame turned by 180 degrees about x. Depth is MuJoCo's linearized
depth buffer: z in the optical frame, metres, as a RealSense publishes it.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import mujoco
import numpy as np

from physreflect_ros.perception.camera import CameraModel
from physreflect_ros.perception.tags import (
    GRID_LAYOUT,
    TAGS_PER_BOX,
    EntitySpec,
    TagMap,
    TagSpec,
    box_face_tags,
    box_texture,
)
from physreflect_ros.sim.errors import ConfigError

if TYPE_CHECKING:
    from physreflect_ros.sim.physics import Physics
    from physreflect_ros.sim.tasks.base import Task

_OPTICAL = np.diag([1.0, -1.0, -1.0])  # MuJoCo camera frame -> optical frame
TEXTURE_PX = 128  # pixels per face of a box's cube texture
MAX_TAGGED_BOXES = 50 // TAGS_PER_BOX  # DICT_4X4_50 holds 50 ids


def tag_map(task: Task) -> TagMap:
    """The tags on a built task's free boxes: box i carries ids 6i .. 6i + 5; the first box fills slot 0."""
    boxes = task.__dict__.get("tagged_boxes", {})
    if len(boxes) > MAX_TAGGED_BOXES:
        msg = f"{len(boxes)} tagged boxes, at most {MAX_TAGGED_BOXES} fit the tag dictionary"
        raise ConfigError(msg)
    ents: list[EntitySpec] = []
    tags: list[TagSpec] = []
    for i, (name, (half, _color)) in enumerate(boxes.items()):
        anchor = task.entity_anchor(name)
        ents.append(EntitySpec(name, 0 if i == 0 else 1, None if anchor is None else tuple(float(v) for v in anchor)))
        tags.extend(box_face_tags(name, half, TAGS_PER_BOX * i))
    return TagMap(tuple(ents), tuple(tags))


def texture_assets(task: Task) -> tuple[str, dict[str, bytes]]:
    """MJCF <texture>/<material> elements for the task's tagged boxes and the PNG files they name."""
    import cv2

    xml, files = [], {}
    for i, (name, (half, color)) in enumerate(task.__dict__.get("tagged_boxes", {}).items()):
        img = box_texture(half, TAGS_PER_BOX * i, color, TEXTURE_PX)
        ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if not ok:  # pragma: no cover - OpenCV fails only without its PNG codec
            msg = "OpenCV could not encode a tag texture as PNG"
            raise ConfigError(msg)
        files[f"{name}_tags.png"] = png.tobytes()
        xml.append(f'<texture name="{name}_tags" type="cube" file="{name}_tags.png" gridsize="3 4" '
                   f'gridlayout="{GRID_LAYOUT}"/><material name="{name}_tags" texture="{name}_tags"/>')
    return "\n".join(xml), files


def camera_model(physics: Physics, camera: str, width: int, height: int) -> CameraModel:
    """Intrinsics and the optical frame's pose in the base frame of a named MuJoCo camera."""
    m, d = physics.model, physics.data
    try:
        cid = m.camera(camera).id
    except KeyError as exc:
        msg = f"unknown camera {camera!r}"
        raise ConfigError(msg) from exc
    rot = d.cam_xmat[cid].reshape(3, 3) @ _OPTICAL
    return CameraModel.from_fovy(width, height, float(m.cam_fovy[cid]), rot, d.cam_xpos[cid].copy(),
                                 frame_id=f"{camera}_optical")


class RgbdRenderer:
    """RGB and depth of one camera at one size, with the GL context kept between frames."""

    def __init__(self, physics: Physics, width: int, height: int, *, shadows: bool = False) -> None:
        self.physics = physics
        self.width, self.height = width, height
        self._r = mujoco.Renderer(physics.model, height, width)
        # shadows and reflections are more than half of a frame's cost on a CPU (36 against 79 ms
        # at 960x720 here) and the tags do not need them; `shadows=True` draws them
        self._r.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = shadows
        self._r.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = shadows

    def render(self, camera: str) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres) of the current state, from one GL pass."""
        r, d = self._r, self.physics.data
        r.update_scene(d, camera=camera)
        rgb = r.render().copy()
        # the depth buffer of the same pass (Renderer's own depth mode draws the scene a second time,
        # which doubled the frame's cost here); mujoco is pinned, so its private handles are stable
        raw = np.empty((self.height, self.width), dtype=np.float32)
        ctx = getattr(r, "_gl_context", None)
        if ctx is not None:
            ctx.make_current()
        mujoco.mjr_readPixels(None, raw, r._rect, r._mjr_context)
        return rgb, self._metric(np.flipud(raw) if ctx is not None else raw)

    def _metric(self, buf: np.ndarray) -> np.ndarray:
        """OpenGL reversed-Z depth buffer -> z in metres (MuJoCo's own Renderer conversion)."""
        m = self.physics.model
        zfar = np.float32(m.vis.map.zfar * m.stat.extent)
        znear = np.float32(m.vis.map.znear * m.stat.extent)
        c = -(zfar + znear) / (zfar - znear)
        dd = -(np.float32(2) * zfar * znear) / (zfar - znear)
        c, dd = np.float32(-0.5) * c - np.float32(0.5), np.float32(-0.5) * dd
        return (dd / (buf.astype(np.float64) + c)).astype(np.float32)

    def close(self) -> None:
        """Free the GL context."""
        self._r.close()
