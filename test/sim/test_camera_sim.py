"""The simulated RGB-D camera: tags on every face read back to the box's pose, camera mode leaves physics alone."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from physreflect_ros.perception.camera import CameraModel
from physreflect_ros.perception.estimator import TagDetector, check_frame
from physreflect_ros.perception.tags import GRID_LAYOUT, EntitySpec, TagMap, box_face_tags, box_texture

HALF = (0.015, 0.03, 0.045)  # every face a different aspect: a wrong face axis shows up as a wrong pose
# a camera in front of each face, 0.45 m out, a little off-axis so no face is seen exactly head-on
CAMS = {
    "+x": ((0.45, 0.05, 0.04), "0.1 1 0 0 0 1"), "-x": ((-0.45, -0.05, 0.04), "-0.1 -1 0 0 0 1"),
    "+y": ((-0.05, 0.45, 0.04), "-1 0.1 0 0 0 1"), "-y": ((0.05, -0.45, 0.04), "1 0.1 0 0 0 1"),
    "+z": ((0.05, 0.04, 0.45), "1 0 0 0 1 0.1"), "-z": ((-0.05, 0.04, -0.45), "1 0 0 0 -1 0.1"),
}


def _cube_scene() -> tuple[object, object]:
    import cv2
    import mujoco

    ok, png = cv2.imencode(".png", cv2.cvtColor(box_texture(HALF, 0, (0.2, 0.5, 0.8), 160), cv2.COLOR_RGB2BGR))
    assert ok
    cams = "".join(f'<camera name="c{n}" pos="{p[0]} {p[1]} {p[2]}" xyaxes="{a}" fovy="40"/>'
                   for n, (p, a) in CAMS.items())
    xml = f"""<mujoco><asset><texture name="t" type="cube" file="t.png" gridsize="3 4" gridlayout="{GRID_LAYOUT}"/>
      <material name="m" texture="t"/></asset><visual><headlight ambient="0.8 0.8 0.8" diffuse="0.2 0.2 0.2"/>
      <global offwidth="640" offheight="480"/></visual>
      <worldbody>{cams}<body name="box" euler="0.2 -0.1 0.3"><geom type="box" size="{HALF[0]} {HALF[1]} {HALF[2]}"
      material="m" rgba="1 1 1 1"/></body></worldbody></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml, {"t.png": png.tobytes()})
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d


def test_the_tag_on_each_of_six_faces_gives_the_box_pose() -> None:
    import mujoco

    m, d = _cube_scene()
    tm = TagMap((EntitySpec("box", 0),), box_face_tags("box", HALF, 0))
    det = TagDetector(tm)
    r = mujoco.Renderer(m, 480, 640)
    truth_p, truth_r = d.body("box").xpos.copy(), d.body("box").xmat.reshape(3, 3).copy()
    seen = set()
    for name in CAMS:
        cid = m.camera("c" + name).id
        cam = CameraModel.from_fovy(640, 480, 40.0, d.cam_xmat[cid].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0]),
                                    d.cam_xpos[cid].copy())
        r.update_scene(d, camera="c" + name)
        rgb = r.render().copy()
        r.enable_depth_rendering()
        r.update_scene(d, camera="c" + name)
        depth = r.render().copy()
        r.disable_depth_rendering()
        tags = det.detect(check_frame(rgb, depth, cam))
        assert tags, f"no tag seen from {name}"
        best = max(tags, key=lambda t: t.area_px)
        seen.add(best.tag_id)
        err_mm = 1e3 * np.linalg.norm(best.entity_pos - truth_p)
        ang = np.degrees(np.arccos(np.clip((np.trace(best.entity_rot.T @ truth_r) - 1) / 2, -1, 1)))
        assert err_mm < 3.0 and ang < 3.0, f"{name}: tag {best.tag_id} gives {err_mm:.1f} mm, {ang:.1f} deg"
        assert best.from_depth
    assert seen == set(range(6))
    r.close()


def test_camera_mode_changes_no_physics_and_tracks_the_objects_within_millimetres() -> None:
    from physreflect_ros.sim.env import make_env

    runs = {}
    for mode in ("privileged", "camera"):
        env = make_env("table_busy", 5, perception=mode)
        expert = env.expert(np.random.default_rng(1), noisy=True)
        qpos, objs, goals, fresh = [], [], [], []
        for _ in range(30):
            res = env.step(expert.act(env))
            o = env.history[-1]
            qpos.append(o.qpos)
            objs.append(o.objects.copy())
            goals.append(o.goals.copy())
            if mode == "camera":
                fresh.append(env.last_estimates[env.task.slot_entities()[0]].status == "fresh")
            if res.done:
                break
        runs[mode] = (np.array(qpos), np.array(objs), np.array(goals), np.array(fresh))
        env.close()
    (qp, op, gp, _), (qc, oc, gc, fc) = runs["privileged"], runs["camera"]
    assert np.array_equal(qp, qc)  # the tags are textures: the physics is the same to the bit
    assert fc.mean() > 0.5
    err = np.linalg.norm(oc[fc, 0] - op[fc, 0], axis=1)
    assert err.max() < 0.004, f"slot 0 off by up to {1e3 * err.max():.1f} mm while in view"
    assert np.allclose(gc, gp)  # slot 1 is the same clutter block, and its goal its resting pose


def test_bench_perception_prints_pose_errors_within_the_targets(tmp_path: Path) -> None:
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run([str(exe), "bench", "perception", "--tasks", "shelf_insert", "--episodes", "1",
                           "--size", "640x480", "--json"], capture_output=True, text=True, timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "shelf_insert: episode 1/1" in proc.stderr  # progress
    row = json.loads(proc.stdout)["tasks"][0]
    assert row["fresh"]["n"] > 20
    assert row["fresh"]["pos_mm_median"] <= 5.0 and row["fresh"]["pos_mm_p95"] <= 15.0
    assert 0 < row["perception_ms_median"] < 100


@pytest.mark.parametrize("size", ["10x10", "axb"])
def test_bench_perception_refuses_a_bad_size(size: str) -> None:
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run([str(exe), "bench", "perception", "--size", size], capture_output=True, text=True,
                          timeout=60, check=False)
    assert proc.returncode == 2 and "--size must be WIDTHxHEIGHT" in proc.stderr
