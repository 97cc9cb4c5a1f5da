"""Tag maps: the six face tags of a box, validation with named errors, the JSON and YAML forms, the textures."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.perception.tags import (
    FACE_ORDER,
    MARKER_FILL,
    EntitySpec,
    TagMap,
    TagMapError,
    TagSpec,
    box_face_tags,
    box_texture,
    tag_map_from_dict,
)

HALF = (0.015, 0.03, 0.045)


def test_box_face_tags_sit_on_their_faces_facing_out() -> None:
    tags = box_face_tags("block", HALF, 12)
    assert [t.tag_id for t in tags] == list(range(12, 18))
    for t in tags:
        assert np.allclose(t.rot.T @ t.rot, np.eye(3)) and np.linalg.det(t.rot) == pytest.approx(1.0)
        normal = t.rot[:, 2]
        axis = int(np.argmax(np.abs(normal)))
        # the centre is on the face the marker's z leaves, half the box away along that axis
        assert np.allclose(t.pos, normal * HALF[axis])
        others = [HALF[i] for i in range(3) if i != axis]
        assert t.size == pytest.approx(MARKER_FILL * 2 * min(others))
    assert len({tuple(np.round(t.rot[:, 2])) for t in tags}) == 6  # one per face


def test_tag_map_refuses_duplicates_unknown_entities_and_bad_sizes() -> None:
    tag = TagSpec(1, "a", 0.02, np.eye(3), np.zeros(3))
    with pytest.raises(TagMapError, match=r"tag ids \[1\] are used more than once"):
        TagMap((EntitySpec("a", 0),), (tag, tag))
    with pytest.raises(TagMapError, match="entity 'b', which the map does not list"):
        TagMap((EntitySpec("a", 0),), (TagSpec(1, "b", 0.02, np.eye(3), np.zeros(3)),))
    with pytest.raises(TagMapError, match=r"size -0\.02"):
        TagMap((EntitySpec("a", 0),), (TagSpec(1, "a", -0.02, np.eye(3), np.zeros(3)),))


def test_json_form_round_trips_and_malformed_is_named() -> None:
    tm = TagMap((EntitySpec("target", 0), EntitySpec("clutter0", 1, (0.5, 0.1, 0.02))),
                box_face_tags("target", HALF, 0) + box_face_tags("clutter0", HALF, 6))
    back = TagMap.from_dict(tm.to_dict())
    assert back.entities == tm.entities
    for a, b in zip(tm.tags, back.tags, strict=True):
        assert (a.tag_id, a.entity, a.size) == (b.tag_id, b.entity, b.size)
        assert np.allclose(a.rot, b.rot) and np.allclose(a.pos, b.pos)
    with pytest.raises(TagMapError, match="malformed: KeyError"):
        TagMap.from_dict({"entities": [{"name": "x"}], "tags": []})
    bad = tm.to_dict()
    bad["tags"][0]["rot"] = [1.0, 0, 0, 0, 2.0, 0, 0, 0, 1.0]
    with pytest.raises(TagMapError, match="not a rotation"):
        TagMap.from_dict(bad)


def test_yaml_form_of_a_robot_cell() -> None:
    tm = tag_map_from_dict({"entities": [
        {"name": "mug", "slot": 0, "tags": [{"id": 7, "size": 0.03, "xyz": [0, 0, 0.05], "rpy": [0, 0, 1.5708]}]},
        {"name": "box", "slot": 1, "box": {"half": [0.02, 0.02, 0.02], "first_id": 10}},
    ]})
    by = tm.by_id()
    assert set(by) == {7, *range(10, 16)}
    assert np.allclose(by[7].rot[:, 0], [0, 1, 0], atol=1e-4) and np.allclose(by[7].pos, [0, 0, 0.05])
    with pytest.raises(TagMapError, match="slot must be 0 or 1"):
        tag_map_from_dict({"entities": [{"name": "mug", "slot": 3}]})
    with pytest.raises(TagMapError, match="non-empty list 'entities'"):
        tag_map_from_dict({})


def test_every_face_of_a_cube_texture_decodes_to_its_id() -> None:
    import cv2

    px = 96
    img = box_texture((0.02, 0.02, 0.02), 30, (0.8, 0.2, 0.1), px)
    assert img.shape == (3 * px, 4 * px, 3) and img.dtype == np.uint8
    cells = {"U": (0, 1), "L": (1, 0), "F": (1, 1), "R": (1, 2), "B": (1, 3), "D": (2, 1)}
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                                  cv2.aruco.DetectorParameters())
    for i, letter in enumerate(FACE_ORDER):
        r, c = cells[letter]
        cell = cv2.cvtColor(img[r * px:(r + 1) * px, c * px:(c + 1) * px], cv2.COLOR_RGB2GRAY)
        big = cv2.copyMakeBorder(cell, 20, 20, 20, 20, cv2.BORDER_CONSTANT, value=255)
        _c, ids, _r = det.detectMarkers(cv2.resize(big, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST))
        assert ids is not None and ids.ravel().tolist() == [30 + i], letter
