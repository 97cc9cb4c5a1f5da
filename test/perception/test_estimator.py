"""The camera estimator without a renderer: image decoding, frame checks, the camera model, the track, the slots."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.perception.camera import CameraError, CameraModel, decode_image, mat_to_quat, quat_to_mat
from physreflect_ros.perception.estimator import (
    ObjectTracker,
    TagPose,
    apply_estimates,
    check_frame,
    gripper_holds,
)
from physreflect_ros.perception.tags import EntitySpec, TagMap, box_face_tags

CAM = CameraModel.from_fovy(64, 48, 50.0, np.diag([1.0, -1.0, -1.0]), np.array([0.5, 0.0, 1.0]))


def test_decode_image_every_encoding_and_padding() -> None:
    rgb = np.arange(4 * 3 * 3, dtype=np.uint8).reshape(4, 3, 3)
    padded = np.zeros((4, 12), np.uint8)
    padded[:, :9] = rgb.reshape(4, 9)
    assert np.array_equal(decode_image("rgb8", 4, 3, 12, padded.tobytes()), rgb)
    assert np.array_equal(decode_image("bgr8", 4, 3, 9, rgb[:, :, ::-1].tobytes()), rgb)
    depth = np.linspace(0.3, 1.2, 12, dtype=np.float32).reshape(4, 3)
    assert np.array_equal(decode_image("32FC1", 4, 3, 12, depth.tobytes()), depth)
    mm = (depth * 1000).astype(np.uint16)
    assert np.array_equal(decode_image("16UC1", 4, 3, 6, mm.tobytes()), mm)


@pytest.mark.parametrize(("args", "needle"), [
    (("mono16", 4, 3, 6, bytes(24)), "not supported"),
    (("rgb8", 4, 3, 9, bytes(35)), "needs 36 bytes, got 35"),
    (("rgb8", 4, 3, 8, bytes(32)), "needs step >= 9"),
    (("32FC1", 0, 3, 12, b""), "needs step"),
])
def test_decode_image_names_what_is_wrong(args: tuple, needle: str) -> None:
    with pytest.raises(CameraError, match=needle):
        decode_image(*args)
    with pytest.raises(CameraError, match="big-endian"):
        decode_image("32FC1", 1, 1, 4, bytes(4), is_bigendian=True)


def test_check_frame_refuses_wrong_sizes_dtypes_and_nan_depth_and_reads_millimetres() -> None:
    rgb = np.zeros((48, 64, 3), np.uint8)
    with pytest.raises(CameraError, match="rgb image is 32x48 but CameraInfo says 64x48"):
        check_frame(np.zeros((48, 32, 3), np.uint8), None, CAM)
    with pytest.raises(CameraError, match=r"\(H, W, 3\) uint8"):
        check_frame(rgb.astype(np.float32), None, CAM)
    with pytest.raises(CameraError, match="100% NaN"):
        check_frame(rgb, np.full((48, 64), np.nan, np.float32), CAM)
    with pytest.raises(CameraError, match="but CameraInfo says"):
        check_frame(rgb, np.ones((24, 64), np.float32), CAM)
    mm = np.full((48, 64), 750, np.uint16)
    mm[0, :10] = 0  # no measurement: NaN, and a few of them are allowed
    f = check_frame(rgb, mm, CAM)
    assert f.depth is not None and f.depth.dtype == np.float32
    assert f.depth[1, 1] == pytest.approx(0.75) and np.isnan(f.depth[0, 0])


def test_camera_model_checks_and_round_trips() -> None:
    with pytest.raises(CameraError, match="fx, fy > 0"):
        CameraModel(64, 48, np.diag([0.0, 1.0, 1.0]), np.eye(3), np.zeros(3))
    with pytest.raises(CameraError, match="proper rotation"):
        CameraModel(64, 48, np.diag([50.0, 50.0, 1.0]), np.diag([1.0, 1.0, -1.0]), np.zeros(3))
    with pytest.raises(CameraError, match="9 values"):
        CameraModel.from_camera_info(64, 48, np.ones(4), np.eye(3), np.zeros(3))
    pts = np.array([[0.5, 0.0, 0.0], [0.55, 0.05, 0.1]])
    uv, z = CAM.project(pts)
    assert np.allclose(uv[0], [32, 24]) and np.allclose(z, 1.0 - pts[:, 2])
    assert np.allclose(CAM.to_base(CAM.backproject(uv, z)), pts)
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q) * np.sign(q[0])
        assert np.allclose(mat_to_quat(quat_to_mat(q)), q)


def _seen(name: str, pos: np.ndarray, area: float = 100.0) -> TagPose:
    return TagPose(0, name, area, np.eye(3), pos, np.eye(3), np.asarray(pos, dtype=np.float64), True)


TM = TagMap((EntitySpec("target", 0), EntitySpec("clutter0", 1, (0.6, 0.2, 0.02)),
             EntitySpec("clutter1", 1, (0.4, -0.2, 0.02))),
            box_face_tags("target", (0.02,) * 3, 0) + box_face_tags("clutter0", (0.02,) * 3, 6)
            + box_face_tags("clutter1", (0.02,) * 3, 12))


def test_track_fresh_occluded_lost_and_never_a_stale_pose() -> None:
    tr = ObjectTracker(TM, occluded_max_s=0.5, held_max_s=5.0)
    tcp, rot = np.array([0.3, 0.0, 0.3]), np.eye(3)
    est = tr.update(0.0, [_seen("target", np.array([0.5, 0.0, 0.02]))], tcp, rot, False)
    assert est["target"].status == "fresh" and est["clutter0"].status == "lost" and est["clutter0"].pos is None
    est = tr.update(0.3, [], tcp, rot, False)
    assert est["target"].status == "occluded" and est["target"].age_s == pytest.approx(0.3)
    est = tr.update(0.6, [], tcp, rot, True)  # the gripper closes far from it: still not held
    assert est["target"].status == "lost" and est["target"].pos is None


def test_track_a_held_object_moves_with_the_tcp() -> None:
    tr = ObjectTracker(TM, occluded_max_s=0.5, held_max_s=2.0)
    tcp = np.array([0.5, 0.0, 0.05])
    tr.update(0.0, [_seen("target", np.array([0.5, 0.0, 0.02]))], tcp, np.eye(3), True)
    rz = quat_to_mat(np.array([np.cos(0.3), 0, 0, np.sin(0.3)]))
    moved = tcp + np.array([0.0, 0.1, 0.2])
    est = tr.update(1.0, [], moved, rz, True)
    assert est["target"].status == "held"
    assert np.allclose(est["target"].pos, moved + rz @ [0.0, 0.0, -0.03])
    assert tr.update(3.5, [], tcp, np.eye(3), True)["target"].status == "lost"  # held_max_s
    assert gripper_holds(1.0, 0.03) and not gripper_holds(1.0, 0.001) and not gripper_holds(0.0, 0.03)


def test_largest_tag_of_an_entity_wins() -> None:
    tr = ObjectTracker(TM)
    est = tr.update(0.0, [_seen("target", np.array([0.5, 0, 0]), 50.0), _seen("target", np.array([0.6, 0, 0]), 80.0)],
                    np.zeros(3), np.eye(3), False)
    assert np.allclose(est["target"].pos, [0.6, 0, 0])


def test_apply_estimates_fills_slots_and_competes_for_slot_one() -> None:
    tr = ObjectTracker(TM)
    seen = [_seen("target", np.array([0.58, 0.15, 0.02])), _seen("clutter0", np.array([0.61, 0.21, 0.02])),
            _seen("clutter1", np.array([0.41, -0.2, 0.02]))]
    est = tr.update(0.0, seen, np.zeros(3), np.eye(3), False)
    objs, pres, goals = apply_estimates(np.zeros((2, 3)), np.zeros(2), np.ones((2, 3)), est, TM)
    assert np.allclose(objs[0], [0.58, 0.15, 0.02]) and np.allclose(objs[1], [0.61, 0.21, 0.02])
    assert pres.tolist() == [1.0, 1.0] and np.allclose(goals[1], [0.6, 0.2, 0.02]) and np.allclose(goals[0], 1.0)
    est["target"].pos = None  # lost: the slot is absent, never the last pose
    objs, pres, _ = apply_estimates(np.full((2, 3), 9.0), np.ones(2), np.ones((2, 3)), est, TM)
    assert pres[0] == 0.0 and np.allclose(objs[0], 0.0)
    # a slot no entity fills keeps the observation's value (a fixture point)
    one = TagMap((EntitySpec("peg", 0),), box_face_tags("peg", (0.02,) * 3, 0))
    e1 = ObjectTracker(one).update(0.0, [_seen("peg", np.array([0.5, 0.1, 0.03]))], np.zeros(3), np.eye(3), False)
    objs, pres, goals = apply_estimates(np.full((2, 3), 7.0), np.ones(2), np.full((2, 3), 3.0), e1, one)
    assert np.allclose(objs[1], 7.0) and np.allclose(goals, 3.0)


def test_a_released_object_stays_where_it_was_let_go_and_a_later_grasp_does_not_pick_it_up() -> None:
    tr = ObjectTracker(TM, occluded_max_s=2.0, held_max_s=10.0)
    tcp = np.array([0.5, 0.0, 0.05])
    tr.update(0.0, [_seen("target", np.array([0.5, 0.0, 0.02]))], tcp, np.eye(3), True)  # grasped, in view
    carried = tcp + np.array([0.1, 0.0, 0.0])
    put_down = carried + np.array([0.0, 0.0, -0.03])
    assert tr.update(0.5, [], carried, np.eye(3), True)["target"].status == "held"
    # the gripper opens (the tcp has moved on since the last held frame): it was put down at `carried`
    est = tr.update(0.6, [], carried + np.array([0.0, 0.05, 0.1]), np.eye(3), False)
    assert est["target"].status == "occluded" and np.allclose(est["target"].pos, put_down)
    # the gripper closes again near where the object was last seen: nothing says it holds the object
    est = tr.update(1.0, [], tcp, np.eye(3), True)
    assert est["target"].status == "occluded" and np.allclose(est["target"].pos, put_down)
    assert tr.update(2.7, [], tcp, np.eye(3), True)["target"].status == "lost"  # 2 s after it was put down
