"""perception_state: the frozen perception front-end P as a node, s_t = P(o_{1:t}, l).

Keeps the observation history of the current episode (from physreflect/observation) and
publishes physreflect/state (AbstractState) for every observation that ends a decision step,
computed by the very function the in-process runner calls (physreflect_ros.sim.perception.perceive).
Malformed observations (wrong array sizes, NaN) are rejected with a logged reason and counted.
No torch import.

`perception` selects where the objects in the state come from:
  privileged  the observation's own object positions (the simulator's, or a robot's object_poses)
  camera      an RGB-D camera with ArUco tags on the objects (perception/estimator.py): each
              observation waits for the colour image, depth image and CameraInfo stamped like it
              (at most `frame_wait_s`), and its object slots are replaced by the camera's estimate;
              the tag map comes from `tag_map_file` or, in simulation, from arm_driver's latched
              camera/overhead/tag_map, the camera's pose from `camera_pose` or its latched pose topic.
              An observation whose frame never comes, or a malformed frame, gives no state: the
              sampler then sends nothing and the driver holds, and the reason is logged and counted.
              With each frame it publishes perception/object_poses (geometry_msgs/PoseArray, base
              frame): one pose per entity of the tag map, in its order, orientation included; an
              entity without a pose (lost) has all zeros, quaternion included (w = 0).
"""

from __future__ import annotations

import json
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped
from physreflect_msgs.msg import AbstractState, ArmObservation
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import String

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.common import (
    LATCHED_QOS,
    RELIABLE_QOS,
    SENSOR_QOS,
    STEP_DATA_QOS,
    Param,
    RejectLog,
    Topics,
    advertise,
    declare_parameters,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.sim.perception import HISTORY_LEN, STATE_SPEC, Obs, perceive

PARAMS = (
    Param("history", HISTORY_LEN, "observations kept for P (velocity needs two)", low=2, high=64),
    Param("perception", "privileged", "where the objects come from: privileged (the observation's) or camera "
          "(RGB-D + ArUco tags)", choices=("privileged", "camera")),
    Param("rgb_topic", Topics.CAMERA_COLOR, "camera: colour image topic (rgb8 or bgr8, rectified)"),
    Param("depth_topic", Topics.CAMERA_DEPTH, "camera: depth image topic aligned to colour (32FC1 m or 16UC1 mm)"),
    Param("camera_info_topic", Topics.CAMERA_INFO, "camera: CameraInfo of the colour image"),
    Param("camera_pose_topic", Topics.CAMERA_POSE, "camera: latched PoseStamped of the optical frame in the base "
          "frame, read when camera_pose is [0.0]"),
    Param("camera_pose", [0.0], "camera: optical frame in the base frame, [x, y, z, qw, qx, qy, qz] (m); "
          "[0.0] = from camera_pose_topic"),
    Param("tag_map_topic", Topics.TAG_MAP, "camera: latched tag map (JSON, arm_driver's in simulation)"),
    Param("tag_map_file", "", "camera: YAML tag map of a robot cell (docs/camera.md); '' = from tag_map_topic"),
    Param("camera_qos", "sensor", "camera: subscription QoS, sensor (best effort, matches any camera driver) "
          "or reliable (every frame, as the simulated graph publishes them)", choices=("sensor", "reliable")),
    Param("frame_wait_s", 2.0, "camera: how long an observation waits for its frame before it is refused (s)",
          low=0.05, high=60.0),
    Param("occluded_max_s", 30.0, "camera: an object nobody carries, unseen for longer, is lost (s)",
          low=0.0, high=60.0),
    Param("held_max_s", 10.0, "camera: a held object unseen for longer is lost (s)", low=0.0, high=600.0),
)
_SIZES = {"qpos": 7, "qvel": 7, "tcp_pos": 3, "tcp_mat": 9, "wrench": 6}
_MAX_PENDING = 16  # observations waiting for their frame; frames kept, by stamp


def _key(stamp: Any) -> tuple[int, int]:
    return int(stamp.sec), int(stamp.nanosec)


class PerceptionState(Node):
    """Observation history -> abstract state."""

    def __init__(self, node_name: str = "perception_state") -> None:
        super().__init__(node_name)
        self.params = declare_parameters(self, PARAMS)
        self.history: list[Obs] = []
        self.episode_id: int | None = None
        self.rejects = RejectLog(self)
        self._last_key: tuple[int, int, int] | None = None
        self._last_state: AbstractState | None = None
        self.pub = advertise(self, AbstractState, Topics.STATE, STEP_DATA_QOS)
        subscribe(self, ArmObservation, Topics.OBSERVATION, self._on_obs, RELIABLE_QOS)
        spec = STATE_SPEC
        self._names = list(spec.field_names)
        self._blocks = list(spec.blocks)
        self._starts = [a for a, _ in spec.blocks.values()]
        self._stops = [b for _, b in spec.blocks.values()]
        self.camera = self.params["perception"] == "camera"
        if self.camera:
            self._setup_camera()

    # camera ---------------------------------------------------------------------------------------
    def _setup_camera(self) -> None:
        from physreflect_ros.perception.tags import TagMap, tag_map_from_dict

        p = self.params
        self.frames: dict[tuple[int, int], dict[str, Any]] = {}
        self.pending: deque[tuple[ArmObservation, dict[str, np.ndarray], float]] = deque()
        self.tag_map: TagMap | None = None
        self.cam_pose: tuple[np.ndarray, np.ndarray] | None = None
        self.perceiver: Any = None
        if p["tag_map_file"]:
            import yaml

            path = Path(p["tag_map_file"])
            try:
                self.tag_map = tag_map_from_dict(yaml.safe_load(path.read_text()))
            except (OSError, ValueError, TypeError, AttributeError) as exc:
                msg = f"tag_map_file {str(path)!r}: {exc}"
                raise RuntimeError(msg) from exc
        else:
            subscribe(self, String, p["tag_map_topic"], self._on_tag_map, LATCHED_QOS)
        pose = [float(v) for v in p["camera_pose"]]
        if len(pose) == 7:
            self._set_camera_pose(np.asarray(pose[:3]), np.asarray(pose[3:]))
        elif pose != [0.0]:
            msg = f"camera_pose must be [x, y, z, qw, qx, qy, qz] or [0.0], got {pose}"
            raise RuntimeError(msg)
        else:
            subscribe(self, PoseStamped, p["camera_pose_topic"], self._on_camera_pose, LATCHED_QOS)
        self.pub_estimates = advertise(self, PoseArray, Topics.ESTIMATED_POSES, SENSOR_QOS)
        qos = SENSOR_QOS if p["camera_qos"] == "sensor" else RELIABLE_QOS
        subscribe(self, Image, p["rgb_topic"], lambda m: self._on_frame_part("rgb", m), qos)
        subscribe(self, Image, p["depth_topic"], lambda m: self._on_frame_part("depth", m), qos)
        subscribe(self, CameraInfo, p["camera_info_topic"], lambda m: self._on_frame_part("info", m), qos)
        self.create_timer(0.05, self._expire)

    def _set_camera_pose(self, pos: np.ndarray, quat: np.ndarray) -> None:
        from physreflect_ros.perception.camera import quat_to_mat

        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat)) and np.linalg.norm(quat) > 0.5):
            self.rejects("camera_pose", f"camera pose must be finite with a unit quaternion, got {pos}, {quat}")
            return
        self.cam_pose = (quat_to_mat(quat), pos)

    def _on_camera_pose(self, m: PoseStamped) -> None:
        p, q = m.pose.position, m.pose.orientation
        self._set_camera_pose(np.array([p.x, p.y, p.z]), np.array([q.w, q.x, q.y, q.z]))

    def _on_tag_map(self, m: String) -> None:
        from physreflect_ros.perception.tags import TagMap, TagMapError

        try:
            d = json.loads(m.data)
            self.tag_map = TagMap.from_dict(d)
        except (ValueError, TagMapError, TypeError) as exc:
            self.rejects("tag_map", f"tag map refused: {exc}")
            return
        self.perceiver = None  # a new scene: a new detector and track
        self._drain()

    def _on_frame_part(self, part: str, m: Image | CameraInfo) -> None:
        """Check one part of a frame as it arrives (a malformed one is refused here, by name) and keep it."""
        from physreflect_ros.perception.camera import CameraError, CameraModel, decode_image
        from physreflect_ros.perception.estimator import check_depth

        try:
            if isinstance(m, CameraInfo):
                if any(abs(float(d)) > 1e-9 for d in m.d):
                    msg = "CameraInfo has distortion: subscribe to the rectified image (image_rect), with D = 0"
                    raise CameraError(msg)
                # the camera model's own checks of K and the size; the pose is applied when the frame is used
                CameraModel.from_camera_info(m.width, m.height, np.asarray(m.k), np.eye(3), np.zeros(3))
                value: Any = m
            else:
                value = decode_image(m.encoding, m.height, m.width, m.step, m.data, is_bigendian=bool(m.is_bigendian))
                if part == "rgb" and value.ndim != 3:
                    msg = f"{self.params['rgb_topic']} must carry colour (rgb8, bgr8), got {m.encoding}"
                    raise CameraError(msg)
                if part == "depth" and value.ndim != 2:
                    msg = f"{self.params['depth_topic']} must carry depth (32FC1, 16UC1), got {m.encoding}"
                    raise CameraError(msg)
                if part == "depth":
                    value = check_depth(value)
        except CameraError as exc:
            self.rejects("image", str(exc))
            return
        key = _key(m.header.stamp)
        self.frames.setdefault(key, {})[part] = value
        while len(self.frames) > _MAX_PENDING:
            self.frames.pop(next(iter(self.frames)))
        self._drain()

    def _expire(self) -> None:
        now = time.monotonic()
        while self.pending and now - self.pending[0][2] > float(self.params["frame_wait_s"]):
            m, _, _ = self.pending.popleft()
            parts = sorted(self.frames.get(_key(m.header.stamp), {}))
            why = ("no tag map yet" if self.tag_map is None else "no camera pose yet" if self.cam_pose is None
                   else f"no complete camera frame (got {parts or 'nothing'} of rgb, depth, info)")
            self.rejects("observation", f"step {m.step_id} of episode {m.episode_id}: {why} within "
                         f"{self.params['frame_wait_s']} s; no state published (the driver holds)")
        self._drain()

    def _drain(self) -> None:
        """Process waiting observations in order while the head one has its frame."""
        while self.pending:
            m, arrays, _ = self.pending[0]
            parts = self.frames.get(_key(m.header.stamp), {})
            if self.tag_map is None or self.cam_pose is None or len(parts) < 3:
                return
            self.pending.popleft()
            self.frames.pop(_key(m.header.stamp), None)
            objects = self._camera_objects(m, arrays, parts)
            if objects is not None:
                self._process(m, arrays, *objects)

    def _camera_objects(self, m: ArmObservation, arrays: dict[str, np.ndarray],
                        parts: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        from physreflect_ros.perception.camera import CameraError, CameraModel
        from physreflect_ros.perception.estimator import (
            CameraPerception,
            apply_estimates,
            check_frame,
            gripper_holds,
        )

        assert self.tag_map is not None and self.cam_pose is not None
        info = parts["info"]
        try:
            cam = CameraModel.from_camera_info(info.width, info.height, np.asarray(info.k), self.cam_pose[0],
                                               self.cam_pose[1], frame_id=info.header.frame_id)
            frame = check_frame(parts["rgb"], parts["depth"], cam)
        except CameraError as exc:
            self.rejects("image", f"step {m.step_id}: {exc}")
            return None
        if self.perceiver is None or m.step_id == 0 or m.episode_id != self.episode_id:
            self.perceiver = CameraPerception(self.tag_map, float(self.params["occluded_max_s"]),
                                              float(self.params["held_max_s"]))
        est = self.perceiver.update(frame, float(m.sim_time), arrays["tcp_pos"], arrays["tcp_mat"],
                                    gripper_holds(float(m.gripper_command), float(m.gripper_opening)))
        self._publish_estimates(m, est)
        slots = arrays["present"].size
        return apply_estimates(arrays["objects"].reshape(slots, 3), arrays["present"],
                               arrays["goals"].reshape(slots, 3), est, self.tag_map)

    def _publish_estimates(self, m: ArmObservation, est: dict[str, Any]) -> None:
        """The camera's object poses of this frame, one per tag-map entity (zeros where lost)."""
        from physreflect_ros.perception.camera import mat_to_quat

        assert self.tag_map is not None
        pa = PoseArray()
        pa.header.stamp, pa.header.frame_id = m.header.stamp, "base"
        for ent in self.tag_map.entities:
            pose = Pose()
            e = est.get(ent.name)
            if e is not None and e.pos is not None and e.rot is not None:
                pose.position.x, pose.position.y, pose.position.z = (float(v) for v in e.pos)
                q = mat_to_quat(e.rot)
                pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z = (float(v) for v in q)
            else:
                pose.orientation.w = 0.0
            pa.poses.append(pose)
        self.pub_estimates.publish(pa)

    # observations ---------------------------------------------------------------------------------
    def _reject(self, why: str) -> None:
        self.rejects("observation", why)

    def _on_obs(self, m: ArmObservation) -> None:
        key = (int(m.episode_id), int(m.step_id), int(m.decision_step))
        if m.decision_step >= 0 and key == self._last_key and self._last_state is not None:
            # the driver re-sends a step's observation while it holds (a node restarted or joined late):
            # the same state again, freshly stamped; the history already holds this observation
            self._last_state.header.stamp = stamp_now(self)
            self.pub.publish(self._last_state)
            return
        arrays = {k: np.asarray(getattr(m, k), dtype=np.float64) for k in (*_SIZES, "objects", "goals", "present")}
        for k, n in _SIZES.items():
            if arrays[k].size != n:
                self._reject(f"{k} must have {n} values, got {arrays[k].size}")
                return
        slots = arrays["present"].size
        if arrays["objects"].size != 3 * slots or arrays["goals"].size != 3 * slots:
            self._reject(f"objects/goals must be {slots}x3 for {slots} present flags, got "
                         f"{arrays['objects'].size} and {arrays['goals'].size} values")
            return
        if not all(np.all(np.isfinite(a)) for a in arrays.values()):
            self._reject("observation contains NaN or inf")
            return
        if self.camera:
            if any(p[0].episode_id == m.episode_id and p[0].step_id == m.step_id for p in self.pending):
                return  # a re-send of an observation still waiting for its frame
            self.pending.append((m, arrays, time.monotonic()))
            while len(self.pending) > _MAX_PENDING:
                old, _, _ = self.pending.popleft()
                self._reject(f"step {old.step_id}: more than {_MAX_PENDING} observations wait for camera frames")
            self._drain()
            return
        self._process(m, arrays, arrays["objects"].reshape(slots, 3), arrays["present"],
                      arrays["goals"].reshape(slots, 3))

    def _process(self, m: ArmObservation, a: dict[str, np.ndarray], objects: np.ndarray, present: np.ndarray,
                 goals: np.ndarray) -> None:
        """Append the observation (its checked arrays, these object slots) to the history; publish s_t at a decision."""
        obs = Obs(
            step=int(m.step_id), time=float(m.sim_time), task=m.task, qpos=a["qpos"], qvel=a["qvel"],
            tcp_pos=a["tcp_pos"], tcp_mat=a["tcp_mat"].reshape(3, 3),
            gripper_opening=float(m.gripper_opening), gripper_command=float(m.gripper_command),
            wrench=a["wrench"], objects=objects, goals=goals, present=present, articulation=float(m.articulation),
            articulation_present=bool(m.articulation_present), stage=int(m.stage), n_stages=int(m.n_stages),
        )
        if m.episode_id != self.episode_id or m.step_id == 0:
            self.history = []
            self.episode_id = m.episode_id
        self.history = ([*self.history, obs])[-int(self.params["history"]):]
        if m.decision_step < 0:
            return  # inside a multi-action segment: history only, no decision here
        s = perceive(self.history, m.instruction)
        out = AbstractState()
        out.header.stamp = stamp_now(self)
        out.header.frame_id = "base"
        out.episode_id, out.step_id = m.episode_id, int(m.decision_step)
        out.task, out.instruction = m.task, m.instruction
        out.stage_index, out.stage_name = int(m.stage), ""
        out.episode_done = bool(m.episode_done)
        out.state = as_array(s, "float32")
        if out.step_id == 0:  # the layout once per episode; the digest in every message
            out.field_names, out.block_names = self._names, self._blocks
            out.block_starts, out.block_stops = self._starts, self._stops
        out.layout_digest = STATE_SPEC.digest
        self._last_key, self._last_state = (int(m.episode_id), int(m.step_id), int(m.decision_step)), out
        self.pub.publish(out)


def main(args: list[str] | None = None) -> int:
    """Run the perception node."""
    return run_node(PerceptionState, args)


if __name__ == "__main__":
    raise SystemExit(main())
