"""arm_driver: the MuJoCo-backed 7-DoF arm, driven like a real arm, and the episode manager.

Publishes (documented rates):
  joint_states (sensor_msgs/JointState) and wrist_wrench (geometry_msgs/WrenchStamped) and
  object_poses (geometry_msgs/PoseArray)  at `sensor_rate_hz` (default 20 Hz) and after every step
  camera/overhead/image_raw (sensor_msgs/Image, rgb8) at `camera_rate_hz` (default 0 = off; rendering
  costs 3-15 ms a frame on the CPU)
  with `rgbd` on (camera perception), with every observation and stamped like it: the RGB-D camera's
  camera/overhead/color/image_raw (rgb8), camera/overhead/aligned_depth_to_color/image_raw (32FC1,
  metres), camera/overhead/color/camera_info; latched per episode camera/overhead/pose (PoseStamped,
  the optical frame in the base frame) and camera/overhead/tag_map (the tags on this scene's objects)
  physreflect/observation (ArmObservation) after every executed control step and after a reset
  physreflect/step_report (StepReport) after every executed ActionSegment
  physreflect/episode_status (EpisodeStatus, latched) at start, stage changes, holds and the end
Accepts physreflect/action_segment (ActionSegment) and physreflect/episode_command (EpisodeCommand).

Two command interfaces (parameter `interface`):
  native      the ActionSegment's Cartesian deltas go to the simulator's own differential-IK controller.
  trajectory  the arm behaves like a ros2_control robot behind our trajectory_bridge (docs/robot_contract.md):
              joint_states carries the finger joints too, wrist_wrench is the raw sensor-frame reading,
              and the arm moves only along trajectory_msgs/JointTrajectory on `trajectory_topic` (one
              point per 0.1 s control period, tracked by the joint position servos) and the gripper
              along the finger joint in it or std_msgs/Float64MultiArray on `gripper_topic`. Episode
              management stays here: reset, seeds, success, ArmObservation, StepReport, EpisodeStatus.
              The ActionSegment only tells which decision step a trajectory executes (and what was
              commanded, for the StepReport); the world stays paused until both have arrived.

Safety like a real driver: a command with NaN/inf, the wrong size, actions outside the action
bounds, or for an unknown episode/step is rejected with a logged reason and counted, never
executed; limits are enforced by the controller (clamps reported in StepReport); when no valid
command arrives for `watchdog_timeout_s` (default 1.0 s) while an episode waits for one, the
driver holds position (in simulation the world is paused with the servos at the current pose) and
says so in EpisodeStatus.driver_state.
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np
from geometry_msgs.msg import Pose, PoseArray, PoseStamped, WrenchStamped
from physreflect_msgs.msg import ActionSegment, ArmObservation, EpisodeCommand, EpisodeStatus, StepReport
from sensor_msgs.msg import CameraInfo, Image, JointState
from std_msgs.msg import Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from physreflect_ros.graph.records import diagnostics_arrays
from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.arm_episode import HOLD_PARAMS, ArmEpisodeNode
from physreflect_ros.nodes.common import (
    COMMAND_QOS,
    LATCHED_QOS,
    RELIABLE_QOS,
    RGBD_QOS,
    SENSOR_QOS,
    STEP_DATA_QOS,
    Param,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.robot.contract import (
    ARM_JOINT_NAMES,
    CONTROL_PERIOD_S,
    FINGER_JOINT_NAMES,
    GRIPPER_TOPIC,
    TRAJECTORY_TOPIC,
    gripper_command,
)
from physreflect_ros.robot.segments import ACTION_LIMIT
from physreflect_ros.sim.disturbances import LEVEL_NAMES
from physreflect_ros.sim.physics import FINGER_JOINTS

# ACTION_LIMIT (robot/segments.py): the bounds a command must respect to run at all (m, rad); the
# controller clamps tighter limits itself. Re-exported here, where the remote policy checks it.
__all__ = ["ACTION_LIMIT", "JOINT_NAMES", "ArmDriver", "main"]
JOINT_NAMES = list(ARM_JOINT_NAMES)
MAX_BUFFERED_TRAJECTORIES = 4  # trajectories waiting for their ActionSegment (normally at most one)
_TIME_TOL_S = 2e-3  # how far a point's time_from_start may be off the 0.1 s control grid

PARAMS = (
    Param("task", "drawer_cycle", "task of the episodes (an EpisodeCommand may name another)",
          choices=("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")),
    Param("variant", "", "the decision nodes' variant, reported in EpisodeStatus.variant (physreflect run/launch "
          "set it; '' = not known here)"),
    Param("disturbances", "none", f"disturbance level: {', '.join(LEVEL_NAMES)}", choices=LEVEL_NAMES),
    Param("mjcf_path", "", "another arm MJCF (same naming contract as sim/assets/panda_arm.xml); '' = ours"),
    Param("watchdog_timeout_s", 1.0, "hold position when no valid command arrives for this long (s)",
          low=0.05, high=60.0),
    *HOLD_PARAMS,
    Param("sensor_rate_hz", 20.0, "rate of joint_states, wrist_wrench, object_poses (Hz)", low=0.0, high=500.0),
    Param("camera_rate_hz", 0.0, "rate of the overhead camera image (Hz, 0 = off)", low=0.0, high=30.0),
    Param("camera_size", 128, "camera image width and height (px)", low=16, high=1024),
    Param("rgbd", False, "render the RGB-D camera with every observation (for perception: camera)"),
    Param("rgbd_width", 960, "RGB-D image width (px)", low=16, high=1280),
    Param("rgbd_height", 720, "RGB-D image height (px)", low=16, high=960),
    Param("record_sim_state", True, "put the simulator state before each step into StepReport (replay)"),
    Param("interface", "native", "command interface: native (ActionSegment to the simulator's controller) or "
          "trajectory (JointTrajectory in, joint_states + wrench out, as a real robot behind trajectory_bridge)",
          choices=("native", "trajectory")),
    Param("trajectory_topic", TRAJECTORY_TOPIC, "interface trajectory: JointTrajectory command topic"),
    Param("gripper_topic", GRIPPER_TOPIC, "interface trajectory: gripper command topic "
          "(std_msgs/Float64MultiArray, data[0] = finger position in m, 0 closed .. 0.04 open)"),
    Param("bridge_wait_s", 30.0, "interface trajectory: how long an episode start waits for a trajectory "
          "publisher before it is rejected (s)", low=0.0, high=600.0),
    Param("autostart", True, "configure and activate on start (no lifecycle manager needed)"),
)


class ArmDriver(ArmEpisodeNode):
    """Lifecycle node owning the simulated arm (allocated in on_configure, freed in on_cleanup)."""

    def __init__(self, node_name: str = "arm_driver") -> None:
        super().__init__(node_name, PARAMS)
        self.env: Any = None
        self.executed = 0
        self.stage_events: list[str] = []
        self._camera_ok = True
        self.success = False
        self.trajectory_mode = self.params["interface"] == "trajectory"
        # interface trajectory: the validated segment waiting for its trajectory, and the reverse
        self.pending_segment: tuple[ActionSegment, np.ndarray] | None = None
        self.trajectories: list[tuple[np.ndarray, np.ndarray | None]] = []
        self.holds_acknowledged = 0
        self._gripper = 0.0
        self._pending_start: tuple[EpisodeCommand, float] | None = None

    # lifecycle ------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Create publishers, subscriptions and timers (the MuJoCo model is built per episode)."""
        from physreflect_ros.graph.readiness import camera_problem

        if self.params["camera_rate_hz"] > 0 or self.params["rgbd"]:
            # a policy server or camera perception needs the frames: refuse now, by name, rather than hold every episode
            why = camera_problem(self.task, int(self.params["camera_size"]), self.params["mjcf_path"] or None)
            if why:
                raise RuntimeError(why)
        import physreflect_ros.sim.env  # noqa: F401  (fail here, not at the first episode)

        self.pub_obs = advertise(self, ArmObservation, Topics.OBSERVATION, RELIABLE_QOS)
        self.pub_report = advertise(self, StepReport, Topics.STEP_REPORT, STEP_DATA_QOS)
        self.pub_status = advertise(self, EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
        self.pub_joints = advertise(self, JointState, Topics.JOINT_STATES, SENSOR_QOS)
        self.pub_wrench = advertise(self, WrenchStamped, Topics.WRENCH, SENSOR_QOS)
        self.pub_poses = advertise(self, PoseArray, Topics.OBJECT_POSES, SENSOR_QOS)
        self.pub_image = advertise(self, Image, Topics.IMAGE_OVERHEAD, SENSOR_QOS)
        self._rgbd: Any = None
        if self.params["rgbd"]:
            # reliable: in simulation every observation's frame must arrive, or the state would differ
            # from the in-process runner's; perception_state's camera_qos 'sensor' still matches
            self.pub_rgb = advertise(self, Image, Topics.CAMERA_COLOR, RGBD_QOS)
            self.pub_depth = advertise(self, Image, Topics.CAMERA_DEPTH, RGBD_QOS)
            self.pub_info = advertise(self, CameraInfo, Topics.CAMERA_INFO, RGBD_QOS)
            self.pub_cam_pose = advertise(self, PoseStamped, Topics.CAMERA_POSE, LATCHED_QOS)
            self.pub_tag_map = advertise(self, String, Topics.TAG_MAP, LATCHED_QOS)
        subscribe(self, ActionSegment, Topics.ACTION, self._on_action, COMMAND_QOS)
        subscribe(self, EpisodeCommand, Topics.EPISODE_COMMAND, self._on_command, COMMAND_QOS)
        if self.trajectory_mode:
            subscribe(self, JointTrajectory, self.params["trajectory_topic"], self._on_trajectory, COMMAND_QOS)
            subscribe(self, Float64MultiArray, self.params["gripper_topic"], self._on_gripper, COMMAND_QOS)
        self.create_timer(0.05, self._watchdog)
        if self.params["sensor_rate_hz"] > 0:
            self.create_timer(1.0 / self.params["sensor_rate_hz"], self._publish_sensors)
        if self.params["camera_rate_hz"] > 0:
            self.create_timer(1.0 / self.params["camera_rate_hz"], self._publish_image)
        self._publish_status(EpisodeStatus.EVENT_END, reason="")

    def teardown(self) -> None:
        """Free the simulator."""
        self.env = None
        self.active = False

    # episodes -------------------------------------------------------------------------------------
    def _on_command(self, msg: EpisodeCommand) -> None:
        if (msg.command == EpisodeCommand.COMMAND_STOP and self._pending_start is not None
                and self._pending_start[0].episode_id == msg.episode_id
                and self._pending_start[0].run_token == msg.run_token):
            self._pending_start = None  # a start still waiting for the bridge, withdrawn by its own run
            return
        v = self.judge(msg)
        if v.action == "stop":
            self.active = False
            self._publish_status(EpisodeStatus.EVENT_END, reason=v.reason)
            return
        if v.action not in ("start", "preempt"):
            return
        if v.action == "preempt":
            # the running episode ends first, under its own run's token, so its client stops waiting at once
            self.active = False
            self._publish_status(EpisodeStatus.EVENT_END, reason=v.reason)
        if self.trajectory_mode and self.count_publishers(self.params["trajectory_topic"]) == 0:
            # behind a bridge, an episode whose first segment nobody turns into a trajectory would only
            # time out: start it once the bridge is up (checked by the watchdog timer)
            self._pending_start = (msg, time.monotonic())
            return
        self._start_episode(msg)

    def _start_episode(self, msg: EpisodeCommand) -> None:
        from physreflect_ros.sim.env import make_env

        task = msg.task or self.task
        disturbances = msg.disturbances or self.params["disturbances"]
        try:
            self.env = make_env(task, int(msg.seed), disturbances, self.params["mjcf_path"] or None)
            self.env.reset()
        except Exception as exc:  # a bad task/seed/disturbance spec must not kill the driver
            self._reject("episode_command", f"cannot start episode {msg.episode_id}: {exc}")
            return
        self.task = task
        self.episode_id = int(msg.episode_id)
        self.run_token = str(msg.run_token)
        self.last_started = (self.episode_id, self.run_token, time.monotonic())
        self.seed = int(msg.seed)
        self.max_steps = int(msg.max_steps) or int(self.env.max_steps)
        self.expected_step = 0
        self.active = True
        self.holding = ""
        self.stage_events = []
        self.success = False
        self.reset_counts()
        self.pending_segment = None
        self.trajectories = []
        self._gripper = float(self.env.gripper_cmd)
        self.last_command = time.monotonic()
        if self.trajectory_mode:
            self._publish_sensors()  # first, so the bridge plans step 0 from this episode's posture
        if self.params["rgbd"]:
            self._start_rgbd()
        self._publish_status(EpisodeStatus.EVENT_START)
        self._publish_observation(0)

    # commands -------------------------------------------------------------------------------------
    def _reject(self, kind: str, reason: str) -> None:
        self.rejects(kind, reason)

    def _on_action(self, msg: ActionSegment) -> None:
        acts, why = self.check_command(msg, self.active and self.env is not None)
        if acts is None:
            self._reject("action_segment", why)
            return
        self.accept_command(msg, "commands")
        if msg.hold:
            acts = np.zeros((1, 7))
            acts[0, 6] = self.env.gripper_cmd
        if self.trajectory_mode:
            self.pending_segment = (msg, acts)
            self._try_pair()
            return
        rows = acts.astype(np.float32)
        self._execute(msg, acts, len(rows), lambda i: self.env.step(rows[i].astype(np.float64)))

    def _execute(self, msg: ActionSegment, acts: np.ndarray, n: int, step: Any) -> None:
        """Run n control steps (step(i) -> StepResult), publish observations, the StepReport, the status."""
        env = self.env
        sim_state = env.get_sim_state() if self.params["record_sim_state"] else np.zeros(0)
        stage_before = env.completed
        applied: list[np.ndarray] = []
        events: list[dict[str, Any]] = []
        clamp_reasons: list[str] = []
        out = None
        for i in range(n):
            out = step(i)
            if self.trajectory_mode:
                self._publish_sensors()  # the bridge plans the next segment from this joint state
            applied.append(np.asarray(out.info["action_applied"], dtype=np.float32))
            clamp_reasons.extend(r for r in out.clamp_reasons if r not in clamp_reasons)
            events.extend(out.info["events"])
            limit_hit = env.step_count >= self.max_steps
            last = out.done or limit_hit or i == n - 1
            self._publish_observation(self.expected_step + 1 if last else -1, done=bool(out.done or limit_hit))
            if out.done or limit_hit:
                break
        if out is None:
            return
        self.executed += 1
        names, values = diagnostics_arrays(out.info["diagnostics"])
        rep = StepReport()
        rep.header.stamp = stamp_now(self)
        rep.header.frame_id = "base"
        rep.episode_id, rep.step_id = self.episode_id, msg.step_id
        rep.execute_steps, rep.action_dim = len(applied), 7
        rep.commanded_actions = as_array(acts[: len(applied)], "float32")
        rep.applied_actions = as_array(np.stack(applied), "float32")
        rep.clamped, rep.clamp_reasons = bool(clamp_reasons), list(clamp_reasons)
        rep.held = bool(msg.hold)
        rep.stage_index, rep.stage_name = int(out.stage), out.stage_name
        rep.stage_advanced = env.completed > stage_before
        rep.stages_done = [bool(x) for x in out.info["stage_success"]]
        done = bool(out.done) or env.step_count >= self.max_steps
        rep.success, rep.done, rep.failed = bool(out.success), done, bool(out.info.get("failed", False))
        rep.events = [_event_text(e) for e in events]
        rep.diagnostic_names, rep.diagnostics = names, as_array(values, "float32")
        rep.sim_state_before = as_array(sim_state, "float64")
        self.pub_report.publish(rep)
        self.expected_step += 1
        # anything buffered now predates the observation just published, so it belongs to no later step
        self.pending_segment = None
        self.trajectories = []
        self.success = rep.success
        self.stage_events.extend(rep.events)
        if rep.stage_advanced:
            self._publish_status(EpisodeStatus.EVENT_STAGE)
        if done:
            self.active = False
            reason = "success" if out.success else ("failed" if rep.failed else "timeout")
            self._publish_status(EpisodeStatus.EVENT_END, reason=reason)

    def _watchdog(self) -> None:
        if self._pending_start is not None:
            cmd, since = self._pending_start
            if self.count_publishers(self.params["trajectory_topic"]) > 0:
                self._pending_start = None
                self._start_episode(cmd)
            elif time.monotonic() - since > self.params["bridge_wait_s"]:
                self._pending_start = None
                self._reject("episode_command", f"cannot start episode {cmd.episode_id}: nothing publishes "
                             f"{self.params['trajectory_topic']} after {self.params['bridge_wait_s']} s "
                             "(interface trajectory needs trajectory_bridge or another trajectory source)")
        if not self.active:
            return
        idle = time.monotonic() - self.last_command
        if self.holding:
            self._while_holding(idle)
            return
        if idle > self.params["watchdog_timeout_s"]:
            limit = self.params["watchdog_timeout_s"]
            self.holding = f"holding: no valid command for {idle:.2f} s (watchdog {limit} s)"
            self.get_logger().warning(self.holding)
            self._publish_status(EpisodeStatus.EVENT_STAGE)

    def _while_holding(self, idle: float) -> None:
        """A hold is bounded (ArmEpisodeNode.hold_step): re-send the step now and then, end it after hold_timeout_s."""
        reason = self.hold_step(idle, self._resend)
        if reason:
            self.active = False
            self._publish_status(EpisodeStatus.EVENT_END, reason=reason)

    def _resend(self) -> None:
        if self.env is not None:
            self._publish_observation(self.expected_step)

    # trajectory interface -------------------------------------------------------------------------
    def _on_gripper(self, msg: Float64MultiArray) -> None:
        data = list(msg.data)
        if len(data) < 1 or not np.isfinite(data[0]):
            self._reject("gripper_command", f"expected data[0] = a finite finger position (m), got {data}")
            return
        self._gripper = gripper_command(data[0])

    def _parse_trajectory(self, msg: JointTrajectory) -> tuple[np.ndarray, np.ndarray | None, bool] | str:
        """(positions (n, 7) rad in joint1..7 order, finger positions (n,) m or None, is a hold) or why not."""
        names = list(msg.joint_names)
        known = (*ARM_JOINT_NAMES, *FINGER_JOINT_NAMES)
        if len(set(names)) != len(names) or any(n not in known for n in names):
            return f"joint_names must be distinct names out of {list(known)}, got {names}"
        if any(n not in names for n in ARM_JOINT_NAMES):
            return f"joint_names must include every arm joint {list(ARM_JOINT_NAMES)}, got {names}"
        if not msg.points:
            return "a trajectory without points (to hold, send one point at the current posture)"
        pos = np.full((len(msg.points), len(names)), np.nan)
        times = np.empty(len(msg.points))
        for k, pt in enumerate(msg.points):
            if len(pt.positions) != len(names):
                return f"point {k} has {len(pt.positions)} positions for {len(names)} joint names"
            pos[k] = pt.positions
            times[k] = pt.time_from_start.sec + 1e-9 * pt.time_from_start.nanosec
        if not np.all(np.isfinite(pos)):
            return "positions contain NaN or inf"
        if times[0] <= 0 or np.any(np.diff(times) <= 0):
            return f"time_from_start must be positive and strictly increasing, got {times.tolist()}"
        vel = list(msg.points[0].velocities)
        hold = len(msg.points) == 1 and len(vel) == len(names) and all(v == 0.0 for v in vel)
        grid = CONTROL_PERIOD_S * np.arange(1, len(times) + 1)
        if not hold and np.any(np.abs(times - grid) > _TIME_TOL_S):
            return (f"points must come every {CONTROL_PERIOD_S} s (the simulated controller runs one per "
                    f"control period), got time_from_start {times.tolist()}")
        arm = pos[:, [names.index(n) for n in ARM_JOINT_NAMES]]
        finger = next((pos[:, names.index(n)] for n in FINGER_JOINT_NAMES if n in names), None)
        return arm, finger, hold

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        parsed = self._parse_trajectory(msg)
        if isinstance(parsed, str):
            self._reject("joint_trajectory", parsed)
            return
        arm, finger, hold = parsed
        if hold:
            # a stop (one point, zero velocity: the bridge's watchdog or an abort). Between decision
            # steps the world is paused with the servos at the current pose, so the arm already
            # holds: acknowledged, never executed and never paired with a segment, whose own
            # trajectories carry no velocities
            self.holds_acknowledged += 1
            return
        if not self.active or self.env is None:
            self._reject("joint_trajectory", "no episode is running")
            return
        if len(self.trajectories) >= MAX_BUFFERED_TRAJECTORIES:
            self.trajectories.pop(0)
            self._reject("joint_trajectory", "dropped the oldest buffered trajectory: no ActionSegment came for it")
        self.trajectories.append((arm, finger))
        self._try_pair()

    def _try_pair(self) -> None:
        if self.pending_segment is None or not self.trajectories:
            return
        msg, acts = self.pending_segment
        arm, finger = self.trajectories.pop(0)
        self.pending_segment = None
        n = min(len(arm), len(acts))
        if len(arm) > len(acts):
            self._reject("joint_trajectory", f"{len(arm)} points for {len(acts)} commanded actions: "
                         f"the last {len(arm) - len(acts)} not executed")

        def step(i: int) -> Any:
            if finger is not None:
                self._gripper = gripper_command(finger[i])
            return self.env.step_joint_targets(arm[i], self._gripper)

        self._execute(msg, acts, n, step)

    # publishing -----------------------------------------------------------------------------------
    def _start_rgbd(self) -> None:
        """This episode's renderer, and the latched camera pose and tag map (the scene is new)."""
        from physreflect_ros.perception.camera import mat_to_quat
        from physreflect_ros.sim.camera import RgbdRenderer, camera_model, tag_map

        if self._rgbd is not None:
            self._rgbd.close()
        w, h = int(self.params["rgbd_width"]), int(self.params["rgbd_height"])
        self._rgbd = RgbdRenderer(self.env.physics, w, h)
        self._cam = camera_model(self.env.physics, "overhead", w, h)
        pose = PoseStamped()
        pose.header.stamp, pose.header.frame_id = stamp_now(self), "base"
        pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = (float(v) for v in self._cam.pos_base_cam)
        q = mat_to_quat(self._cam.rot_base_cam)
        pose.pose.orientation.w, pose.pose.orientation.x, pose.pose.orientation.y, pose.pose.orientation.z = (
            float(v) for v in q)
        self.pub_cam_pose.publish(pose)
        self.pub_tag_map.publish(String(data=json.dumps({"episode_id": self.episode_id,
                                                         **tag_map(self.env.task).to_dict()})))

    def _publish_rgbd(self, stamp: Any) -> None:
        """The RGB-D frame of the current state, stamped like the observation it belongs to."""
        rgb, depth = self._rgbd.render("overhead")
        cam = self._cam
        frame_id = cam.frame_id
        img = Image()
        img.header.stamp, img.header.frame_id = stamp, frame_id
        img.height, img.width, img.encoding, img.step = rgb.shape[0], rgb.shape[1], "rgb8", rgb.shape[1] * 3
        img.data = rgb.tobytes()
        dep = Image()
        dep.header.stamp, dep.header.frame_id = stamp, frame_id
        dep.height, dep.width, dep.encoding, dep.step = depth.shape[0], depth.shape[1], "32FC1", depth.shape[1] * 4
        dep.data = depth.astype("<f4").tobytes()
        info = CameraInfo()
        info.header.stamp, info.header.frame_id = stamp, frame_id
        info.width, info.height = cam.width, cam.height
        info.distortion_model = "plumb_bob"
        info.d = [0.0] * 5
        info.k = [float(v) for v in cam.k.ravel()]
        info.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
        info.p = [float(cam.k[0, 0]), 0.0, float(cam.k[0, 2]), 0.0, 0.0, float(cam.k[1, 1]), float(cam.k[1, 2]), 0.0,
                  0.0, 0.0, 1.0, 0.0]
        self.pub_rgb.publish(img)
        self.pub_depth.publish(dep)
        self.pub_info.publish(info)

    def _publish_observation(self, decision_step: int, done: bool = False) -> None:
        env = self.env
        o = env.history[-1]
        m = ArmObservation()
        m.header.stamp = stamp_now(self)
        if self._rgbd is not None:
            self._publish_rgbd(m.header.stamp)
        m.header.frame_id = "base"
        m.episode_id, m.step_id, m.decision_step = self.episode_id or 0, int(o.step), int(decision_step)
        m.episode_done = done
        m.task, m.instruction, m.sim_time = self.task, env.instruction, float(o.time)
        m.qpos, m.qvel, m.tcp_pos = _f64(o.qpos), _f64(o.qvel), _f64(o.tcp_pos)
        m.tcp_mat = _f64(o.tcp_mat)
        m.gripper_opening, m.gripper_command = float(o.gripper_opening), float(o.gripper_command)
        m.wrench, m.objects, m.goals, m.present = _f64(o.wrench), _f64(o.objects), _f64(o.goals), _f64(o.present)
        m.articulation, m.articulation_present = float(o.articulation), bool(o.articulation_present)
        m.stage, m.n_stages = int(o.stage), int(o.n_stages)
        self.pub_obs.publish(m)

    def _publish_status(self, event: int, reason: str = "") -> None:
        s = self.new_status(event, reason)
        if self.env is not None:
            s.instruction = self.env.instruction
            s.stage_names = list(self.env.stages)
            s.stages_done = [i < self.env.completed for i in range(len(self.env.stages))]
            s.stage_index = int(self.env.completed)
            s.success = self.success
        s.disturbances_fired = [e for e in self.stage_events if not e.startswith("stage")]
        self.pub_status.publish(s)

    def _publish_sensors(self) -> None:
        if self.env is None:
            return
        o = self.env.history[-1]
        now = stamp_now(self)
        js = JointState()
        js.header.stamp = now
        js.name = JOINT_NAMES
        js.position, js.velocity = [float(x) for x in o.qpos], [float(x) for x in o.qvel]
        wrench = o.wrench
        if self.trajectory_mode:
            # as a robot publishes them: the finger joints too, and the raw (untared) F/T reading in
            # the sensor frame; taring and rotating into the base frame is the bridge's job
            p = self.env.physics
            js.name = JOINT_NAMES + list(FINGER_JOINT_NAMES)
            js.position = [*js.position, *(float(x) for x in p.data.qpos[p.finger_qadr])]
            dofs = [p.model.joint(n).dofadr[0] for n in FINGER_JOINTS]
            js.velocity = [*js.velocity, *(float(x) for x in p.data.qvel[dofs])]
            wrench = p.ft_wrench()
        self.pub_joints.publish(js)
        w = WrenchStamped()
        w.header.stamp, w.header.frame_id = now, "ft_sensor"
        w.wrench.force.x, w.wrench.force.y, w.wrench.force.z = (float(x) for x in wrench[:3])
        w.wrench.torque.x, w.wrench.torque.y, w.wrench.torque.z = (float(x) for x in wrench[3:])
        self.pub_wrench.publish(w)
        pa = PoseArray()
        pa.header.stamp, pa.header.frame_id = now, "base"
        for k in range(len(o.present)):
            p = Pose()
            p.position.x, p.position.y, p.position.z = (float(x) for x in o.objects[k])
            p.orientation.w = 1.0 if o.present[k] > 0 else 0.0
            pa.poses.append(p)
        self.pub_poses.publish(pa)

    def _publish_image(self) -> None:
        if self.env is None or not self._camera_ok:
            return
        size = int(self.params["camera_size"])
        try:
            rgb = self.env.render("overhead", size, size)
        except Exception as exc:  # no GL on this machine: say so once, keep driving
            self.get_logger().error(f"camera disabled: {exc}")
            self._camera_ok = False
            return
        img = Image()
        img.header.stamp, img.header.frame_id = stamp_now(self), "overhead_camera"
        img.height, img.width, img.encoding, img.step = rgb.shape[0], rgb.shape[1], "rgb8", rgb.shape[1] * 3
        img.data = rgb.tobytes()
        self.pub_image.publish(img)


def _f64(x: Any) -> Any:
    return as_array(x, "float64")


def _event_text(e: dict[str, Any]) -> str:
    detail = e.get("stage") or e.get("body") or ""
    return f"{e.get('kind', 'event')}:{detail}@{e.get('step', -1)}"


def main(args: list[str] | None = None) -> int:
    """Run the arm driver node."""
    return run_node(ArmDriver, args)


if __name__ == "__main__":
    raise SystemExit(main())
