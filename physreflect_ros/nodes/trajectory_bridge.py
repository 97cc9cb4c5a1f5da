"""trajectory_bridge: a robot behind a ros2_control-style driver, made to look like our arm_driver.

The topic contract is docs/robot_contract.md. The bridge
  subscribes  physreflect/action_segment (ActionSegment), joint_states (sensor_msgs/JointState),
              wrist_wrench (geometry_msgs/WrenchStamped), object_poses (geometry_msgs/PoseArray, optional)
  publishes   `trajectory_topic` (trajectory_msgs/JointTrajectory), or with command_mode cartesian
              `cartesian_topic` (geometry_msgs/PoseStamped, one tcp target per control period), and with
              gripper_mode topic `gripper_topic` (std_msgs/Float64MultiArray [finger position, m]).
Each accepted segment's Cartesian deltas are planned into one joint target per 0.1 s control period
(damped least-squares IK on the arm's kinematic chain, physreflect_ros/robot/), clamped the way the
simulator's controller clamps (step sizes, workspace box, joint velocity limits, joint ranges).

Who manages episodes (parameter episode_manager):
  bridge    a real robot on its own. The bridge takes physreflect/episode_command, publishes
            EpisodeStatus, and after each trajectory has been tracked (the tcp within the goal
            tolerance and at rest, or goal_timeout_s past its nominal end) the ArmObservation that
            perception_state needs and the StepReport the reflector joins, so an episode runs through
            the graph unchanged. Without a task monitor the robot cannot judge success or stages:
            episodes end at max_steps (reason "timeout") or on a stop; object slots come from
            object_poses when it is published, goals and articulation are zero.
  external  someone else manages episodes and reports steps: the simulated arm_driver with
            interface trajectory (or your task monitor). The bridge follows physreflect/episode_status
            and only turns segments into trajectories.

Safety: a segment with NaN/inf, the wrong size, actions outside the action bounds, or for an
unknown episode/step is rejected with a logged, counted reason, never sent. A segment is planned
from a joint state received after the previous trajectory was sent (it waits joint_state_timeout_s
for one). When no valid segment arrives for watchdog_timeout_s while an episode runs, the bridge
holds: a trajectory still running is stopped with one point at the measured posture (zero
velocity), and EpisodeStatus.driver_state says so. Stale joint_states end a bridge-managed episode,
and a stop (or a new start) while the arm moves sends the same hold point. If the graph dies, the
controller finishes the trajectory it has (one segment, <= horizon x 0.1 s) and holds its last point.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PoseArray, PoseStamped, WrenchStamped
from physreflect_msgs.msg import ActionSegment, ArmObservation, EpisodeCommand, EpisodeStatus, StepReport
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from physreflect_ros.msgconv import as_array
from physreflect_ros.nodes.arm_episode import HOLD_PARAMS, ArmEpisodeNode
from physreflect_ros.nodes.common import (
    COMMAND_QOS,
    LATCHED_QOS,
    RELIABLE_QOS,
    SENSOR_QOS,
    STEP_DATA_QOS,
    EarlyMessages,
    Param,
    ParameterError,
    Topics,
    advertise,
    run_node,
    stamp_now,
    subscribe,
)
from physreflect_ros.robot.contract import (
    ARM_JOINT_NAMES,
    CARTESIAN_TOPIC,
    FINGER_JOINT_NAMES,
    FINGER_TRAVEL_M,
    GRIPPER_TOPIC,
    TRAJECTORY_TOPIC,
    finger_position,
)
from physreflect_ros.sim.perception import TASK_NAMES

# default workspace box of the tcp (m, base frame): the simulator's
_WS = {"x": (0.20, 0.85), "y": (-0.50, 0.50), "z": (0.012, 0.60)}

PARAMS = (
    Param("command_mode", "joint_trajectory", "what the robot is sent: joint_trajectory (JointTrajectory on "
          "trajectory_topic) or cartesian (PoseStamped tcp targets on cartesian_topic)",
          choices=("joint_trajectory", "cartesian")),
    Param("episode_manager", "bridge", "bridge: the bridge runs episodes and publishes ArmObservation, StepReport "
          "and EpisodeStatus (a real robot); external: arm_driver (interface trajectory) or a task monitor does",
          choices=("bridge", "external")),
    Param("task", "drawer_cycle", "task of bridge-managed episodes (an EpisodeCommand may name another)",
          choices=TASK_NAMES),
    Param("variant", "", "the decision nodes' variant, reported in EpisodeStatus.variant (physreflect run/launch "
          "set it; '' = not known here)"),
    Param("instruction", "", "instruction of bridge-managed episodes; '' = the task's template for the seed"),
    Param("trajectory_topic", TRAJECTORY_TOPIC, "JointTrajectory command topic (ros2_control JTC topic interface)"),
    Param("cartesian_topic", CARTESIAN_TOPIC, "PoseStamped tcp target topic (command_mode cartesian)"),
    Param("gripper_mode", "trajectory", "gripper command: trajectory (the first finger joint in the "
          "JointTrajectory), topic (Float64MultiArray on gripper_topic) or none",
          choices=("trajectory", "topic", "none")),
    Param("gripper_topic", GRIPPER_TOPIC, "gripper command topic (Float64MultiArray), data[0] = finger position "
          "(m, 0 closed .. 0.04 open)"),
    Param("joint_names", list(ARM_JOINT_NAMES), "the robot's arm joint names, in the order of the MJCF's "
          "joint1..joint7 (base to wrist)"),
    Param("finger_joints", list(FINGER_JOINT_NAMES), "finger joint names in joint_states (the opening is "
          "their sum, m); the first one is commanded with gripper_mode trajectory"),
    Param("mjcf_path", "", "arm MJCF for kinematics (naming contract of sim/assets/panda_arm.xml); '' = ours"),
    Param("base_frame", "base", "frame of the arm base: tcp poses, Cartesian targets, object poses"),
    Param("control_period_s", 0.1, "time per action of a segment (s); the policies act at 10 Hz",
          low=0.02, high=1.0),
    Param("velocity_scale", 1.0, "fraction of the joint velocity limits a trajectory may use", low=0.05, high=1.0),
    Param("max_dpos_m", 0.05, "largest tcp displacement per action and axis (m)", low=0.001, high=0.2),
    Param("max_drot_rad", 0.3, "largest rotation per action and axis (rad)", low=0.001, high=1.0),
    *(Param(f"workspace_{ax}_{end}_m", float(_WS[ax][k]), f"tcp workspace box, {end} {ax} (m, base frame)",
            low=-2.0, high=2.0) for ax in ("x", "y", "z") for k, end in enumerate(("min", "max"))),
    Param("ik_damping", 0.05, "damping lambda of the least-squares IK (m, rad)", low=1e-4, high=1.0),
    Param("ik_max_iterations", 100, "IK iterations per trajectory point", low=1, high=1000),
    Param("watchdog_timeout_s", 1.0, "hold when no valid segment arrives for this long (s)", low=0.05, high=60.0),
    *HOLD_PARAMS,  # bridge-managed: the bridge ends a hold it cannot leave (external: the manager does)
    Param("joint_state_timeout_s", 0.5, "joint_states older than this are stale (s): a segment waits this long "
          "for a fresh one; a bridge-managed episode ends with an error", low=0.01, high=10.0),
    Param("goal_tolerance_m", 0.005, "bridge-managed: tcp position error at which a step is done (m)",
          low=1e-4, high=0.1),
    Param("goal_tolerance_rad", 0.05, "bridge-managed: tcp rotation error at which a step is done (rad)",
          low=1e-4, high=1.0),
    Param("settle_velocity", 0.05, "bridge-managed: joint speed below which the arm is at rest (rad/s)",
          low=1e-4, high=1.0),
    Param("goal_timeout_s", 1.0, "bridge-managed: how long past a trajectory's nominal end a step may take (s)",
          low=0.0, high=30.0),
    Param("hold_time_s", 0.2, "time_from_start of the single point that stops the arm (s)", low=0.01, high=5.0),
    Param("tare_wrench", True, "bridge-managed: subtract the wrench measured at the episode start"),
    Param("autostart", True, "configure and activate on start (no lifecycle manager needed)"),
)


@dataclass
class _JointSample:
    """The latest joint state, in the chain's order."""

    q: np.ndarray  # (7,) rad
    qvel: np.ndarray  # (7,) rad/s
    opening: float | None  # m, sum of the finger joints; None when they are not published
    received: float  # time.monotonic() at arrival
    seq: int  # arrival count


@dataclass
class _Execution:
    """A bridge-managed step in flight."""

    msg: ActionSegment
    commanded: np.ndarray  # (n, 7)
    plan: Any  # TrajectoryPlan
    t0: float  # time.monotonic() when sent
    observed: int = 0  # intermediate observations published
    events: list[str] = field(default_factory=list)


def task_instruction(task: str, seed: int) -> str:
    """The instruction the simulator gives a task for an episode seed (same templates and draw)."""
    from physreflect_ros.sim.tasks import TASKS

    episode_seed = int(np.random.SeedSequence([seed, 0]).generate_state(1)[0] & 0x7FFFFFFF)
    return str(TASKS[task](np.random.default_rng([episode_seed, 1])).instruction)


def _duration(seconds: float) -> Duration:
    ns = round(seconds * 1e9)
    return Duration(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)



class TrajectoryBridge(ArmEpisodeNode):
    """ActionSegment -> JointTrajectory (or PoseStamped targets), joint_states + wrench -> ArmObservation."""

    def __init__(self, node_name: str = "trajectory_bridge") -> None:
        super().__init__(node_name, PARAMS)
        self.managed = self.params["episode_manager"] == "bridge"
        self.early = EarlyMessages()  # segments of an episode whose START (external manager) is late
        self.cartesian = self.params["command_mode"] == "cartesian"
        self.joint_names = tuple(self.params["joint_names"])
        self.finger_names = tuple(n for n in self.params["finger_joints"] if n)
        if len(self.joint_names) != 7 or len(set(self.joint_names)) != 7 or "" in self.joint_names:
            msg = f"{node_name}: parameter 'joint_names' must name 7 distinct joints, got {list(self.joint_names)}"
            raise ParameterError(msg)
        if self.params["gripper_mode"] == "trajectory" and not self.finger_names and not self.cartesian:
            msg = f"{node_name}: parameter 'finger_joints' must name a finger joint for gripper_mode trajectory"
            raise ParameterError(msg)
        self.limits, self.ik = self._limits(node_name)
        self.js: _JointSample | None = None
        self._js_seq = 0
        self.wrench: tuple[np.ndarray, np.ndarray, str] | None = None
        self.objects: tuple[np.ndarray, np.ndarray] | None = None
        # episode bookkeeping (ours when managed, mirrored from EpisodeStatus when external), the
        # rest in ArmEpisodeNode
        self.instruction = ""
        self.max_steps = 0
        self.control_steps = 0
        self.t_start = time.monotonic()
        self.tare = np.zeros(6)
        self.gripper = 0.0
        # commands
        self.pending: tuple[ActionSegment, np.ndarray, float] | None = None
        self.execution: _Execution | None = None
        self._seq_at_send = -1
        self._last_send = 0.0
        self._last_duration = 0.0
        self._stream: tuple[Any, float, int] | None = None  # cartesian: plan, t0, next target
        self.sent = 0
        self.holds_sent = 0

    def _limits(self, node_name: str) -> tuple[Any, Any]:
        """SegmentLimits and IKConfig from the parameters (at start-up, so a bad box exits naming it)."""
        from physreflect_ros.robot.errors import RobotError
        from physreflect_ros.robot.kinematics import IKConfig
        from physreflect_ros.robot.segments import SegmentLimits

        p = self.params
        try:
            limits = SegmentLimits(
                control_period_s=p["control_period_s"], max_dpos_m=p["max_dpos_m"], max_drot_rad=p["max_drot_rad"],
                workspace_lo=tuple(p[f"workspace_{a}_min_m"] for a in "xyz"),
                workspace_hi=tuple(p[f"workspace_{a}_max_m"] for a in "xyz"),
                velocity_scale=p["velocity_scale"],
            )
            ik = IKConfig(damping=p["ik_damping"], max_iterations=int(p["ik_max_iterations"]))
        except RobotError as exc:
            msg = f"{node_name}: parameters workspace_*/limits: {exc}"
            raise ParameterError(msg) from exc
        return limits, ik

    # lifecycle ------------------------------------------------------------------------------------
    def setup(self) -> None:
        """Build the kinematics, publishers, subscriptions and the 50 Hz supervision timer."""
        from physreflect_ros.robot.kinematics import ArmKinematics

        p = self.params
        self.kin = ArmKinematics(p["mjcf_path"] or None)
        self.q_rest = self.kin.home()
        if self.cartesian:
            self.pub_pose = advertise(self, PoseStamped, p["cartesian_topic"], COMMAND_QOS)
        else:
            self.pub_traj = advertise(self, JointTrajectory, p["trajectory_topic"], COMMAND_QOS)
        if p["gripper_mode"] == "topic" or (self.cartesian and p["gripper_mode"] == "trajectory"):
            # a Cartesian target has no finger joint: the gripper then goes to its own topic
            self.pub_gripper = advertise(self, Float64MultiArray, p["gripper_topic"], COMMAND_QOS)
        if self.managed:
            self.pub_obs = advertise(self, ArmObservation, Topics.OBSERVATION, RELIABLE_QOS)
            self.pub_report = advertise(self, StepReport, Topics.STEP_REPORT, STEP_DATA_QOS)
            self.pub_status = advertise(self, EpisodeStatus, Topics.EPISODE_STATUS, LATCHED_QOS)
            subscribe(self, EpisodeCommand, Topics.EPISODE_COMMAND, self._on_command, COMMAND_QOS)
        else:
            subscribe(self, EpisodeStatus, Topics.EPISODE_STATUS, self._on_status, LATCHED_QOS)
        subscribe(self, JointState, Topics.JOINT_STATES, self._on_joint_states, SENSOR_QOS)
        subscribe(self, WrenchStamped, Topics.WRENCH, self._on_wrench, SENSOR_QOS)
        subscribe(self, PoseArray, Topics.OBJECT_POSES, self._on_objects, SENSOR_QOS)
        subscribe(self, ActionSegment, Topics.ACTION, self._on_action, COMMAND_QOS)
        self.create_timer(0.02, self._tick)
        if self.managed:
            self._publish_status(EpisodeStatus.EVENT_END)

    def teardown(self) -> None:
        """Stop what is moving and forget the episode."""
        self.close()

    def close(self) -> None:
        """Best effort on the way out: stop a trajectory that may still run (run_node calls this)."""
        moving = self.execution is not None or time.monotonic() < self._last_send + self._last_duration
        if moving and self.js is not None:
            # after Ctrl-C the context may already be shut down; the controller then finishes the
            # trajectory it has (at most one segment) and holds its last point
            with contextlib.suppress(Exception):
                self._send_hold()
        self.active = False
        self.execution = None

    # robot state ----------------------------------------------------------------------------------
    def _on_joint_states(self, msg: JointState) -> None:
        from physreflect_ros.robot.segments import map_joints

        names = list(msg.name)
        fingers = map_joints(names, msg.position, self.finger_names) if self.finger_names else None
        opening = float(np.sum(fingers)) if fingers is not None and np.all(np.isfinite(fingers)) else None
        if self.js is not None and opening is not None and not any(n in names for n in self.joint_names):
            # the gripper's own joint_states publisher (some robots have one beside the arm's)
            self.js.opening = opening
            return
        q = map_joints(names, msg.position, self.joint_names)
        if q is None or not np.all(np.isfinite(q)):
            self.rejects("joint_states", f"expected finite positions for {list(self.joint_names)}, got names {names}")
            return
        qvel = map_joints(names, msg.velocity, self.joint_names) if len(msg.velocity) else None
        if qvel is None or not np.all(np.isfinite(qvel)):
            qvel = np.zeros(7)  # velocities are optional in JointState; the settle check then uses position only
        if opening is None and self.js is not None:
            opening = self.js.opening
        self._js_seq += 1
        self.js = _JointSample(q, qvel, opening, time.monotonic(), self._js_seq)
        self._try_convert()
        if self.execution is not None:
            self._progress()

    def _on_wrench(self, msg: WrenchStamped) -> None:
        f, t = msg.wrench.force, msg.wrench.torque
        force, torque = np.array([f.x, f.y, f.z]), np.array([t.x, t.y, t.z])
        if not (np.all(np.isfinite(force)) and np.all(np.isfinite(torque))):
            self.rejects("wrench", "force or torque contains NaN or inf")
            return
        self.wrench = (force, torque, msg.header.frame_id)

    def _on_objects(self, msg: PoseArray) -> None:
        if msg.header.frame_id not in ("", self.params["base_frame"]):
            self.rejects("object_poses", f"poses must be in {self.params['base_frame']!r}, got "
                         f"{msg.header.frame_id!r} (the bridge does no TF lookups)")
            return
        objs, present = np.zeros((2, 3)), np.zeros(2)
        for k, pose in enumerate(list(msg.poses)[:2]):
            o, p = pose.orientation, pose.position
            xyz = np.array([p.x, p.y, p.z])
            # an all-zero quaternion marks an untracked slot (as the simulator publishes it)
            if np.all(np.isfinite(xyz)) and o.w * o.w + o.x * o.x + o.y * o.y + o.z * o.z > 0.25:
                objs[k], present[k] = xyz, 1.0
        self.objects = (objs, present)

    def _wrench_vector(self) -> np.ndarray:
        """(6,) force in the base frame (N), torque in the sensor frame (N m), before taring."""
        from physreflect_ros.robot.segments import wrench_in_base

        if self.wrench is None or self.js is None:
            return np.zeros(6)
        force, torque, frame = self.wrench
        rot = None if frame in ("", self.params["base_frame"]) else self.kin.site_pose(self.js.q, self.kin.ft_id)[1]
        return wrench_in_base(force, torque, rot)

    # episodes -------------------------------------------------------------------------------------
    def _on_status(self, msg: EpisodeStatus) -> None:
        """external: follow the episode manager's episodes."""
        if msg.event == EpisodeStatus.EVENT_START and not (msg.episode_id == self.episode_id and self.active):
            self._begin(int(msg.episode_id))
        elif msg.event == EpisodeStatus.EVENT_END and msg.episode_id == self.episode_id:
            self.active = False
            self.pending = None

    def _begin(self, episode_id: int) -> None:
        self.episode_id = episode_id
        self.active = True
        self.expected_step = 0
        self.control_steps = 0
        self.holding = ""
        self.pending = None
        self.execution = None
        self._stream = None
        self.gripper = 0.0
        self.last_command = time.monotonic()
        mine, others = self.early.release(episode_id)
        for m in others:
            self.rejects("action_segment", f"unknown episode id {m.episode_id} (held, never started)")
        for m in mine:
            self._on_action(m)

    def _on_command(self, msg: EpisodeCommand) -> None:
        """bridge-managed: start or stop an episode (graph.protocol decides who may)."""
        v = self.judge(msg)
        if v.action == "stop":
            self._abort(v.reason)
            return
        if v.action not in ("start", "preempt"):
            return
        from physreflect_ros.sim.tasks import TASKS

        limit = self.params["joint_state_timeout_s"]
        if self.js is None or time.monotonic() - self.js.received > limit:
            self.rejects("episode_command", f"cannot start episode {msg.episode_id}: no joint_states from the "
                         f"robot in the last {limit} s")
            return
        task = msg.task or str(self.params["task"])
        if task not in TASKS:
            self.rejects("episode_command", f"cannot start episode {msg.episode_id}: unknown task {task!r}")
            return
        if self.active:  # a preemption (judge refused any other start while one runs)
            self._abort(v.reason)
        self.run_token = str(msg.run_token)
        self.last_started = (int(msg.episode_id), self.run_token, time.monotonic())
        self.task, self.seed = task, int(msg.seed)
        self.instruction = self.params["instruction"] or task_instruction(task, self.seed)
        self.max_steps = int(msg.max_steps) or int(TASKS[task].max_steps)
        self._begin(int(msg.episode_id))
        self.reset_counts()
        self.t_start = time.monotonic()
        self.tare = self._wrench_vector() if self.params["tare_wrench"] else np.zeros(6)
        self.gripper = 0.0
        if self.js.opening is not None:
            self.gripper = float(np.clip(1.0 - self.js.opening / (2 * FINGER_TRAVEL_M), 0.0, 1.0))
        self._publish_status(EpisodeStatus.EVENT_START)
        self._publish_observation(0)

    def _abort(self, reason: str) -> None:
        moving = self.execution is not None or time.monotonic() < self._last_send + self._last_duration
        self.active = False
        self.execution = None
        self.pending = None
        self._stream = None
        if moving:
            self._send_hold()
        if self.managed:
            self._publish_status(EpisodeStatus.EVENT_END, reason=reason)

    # segments -------------------------------------------------------------------------------------
    def _validate(self, msg: ActionSegment) -> tuple[np.ndarray | None, str]:
        # external: a segment of an episode whose START has not arrived is held by _on_action, never
        # guessed into an episode here
        acts, why = self.check_command(msg, self.active)
        if acts is not None and (self.execution is not None or self.pending is not None):
            return None, f"step {msg.step_id} arrived while step {self.expected_step} is still in flight"
        return acts, why

    def _on_action(self, msg: ActionSegment) -> None:
        acts, why = self._validate(msg)
        if acts is None:
            # a new episode's segment can arrive before the episode manager's START status
            if (not self.managed and msg.episode_id != (self.episode_id if self.active else None)
                    and why.startswith(("no episode", "unknown episode")) and self.early.hold(msg)):
                self.get_logger().info(f"segment of episode {msg.episode_id} held until its START ({why})")
                return
            self.rejects("action_segment", why)
            return
        if msg.hold:
            acts = np.zeros((1, 7))
            acts[0, 6] = self.gripper
        self.pending = (msg, acts, time.monotonic())
        self._try_convert()

    def _try_convert(self) -> None:
        """Plan and send the pending segment once a joint state newer than the last trajectory is in."""
        if self.pending is None or self.js is None or self.js.seq <= self._seq_at_send:
            return
        from physreflect_ros.robot.segments import hold_plan, plan_segment

        msg, acts, _ = self.pending
        self.pending = None
        if self.managed and self.max_steps:
            acts = acts[: max(1, self.max_steps - self.control_steps)]
        q0 = self.js.q
        if msg.hold:
            plan = hold_plan(self.kin, q0, self.gripper, self.limits.control_period_s)
        else:
            plan = plan_segment(self.kin, q0, acts, limits=self.limits, ik=self.ik, q_rest=self.q_rest)
        if not np.all(np.isfinite(plan.positions)):  # cannot happen with finite input; never send it
            self.rejects("action_segment", f"step {msg.step_id}: planning produced non-finite joint targets")
            return
        self.expected_step += 1
        self.accept_command(msg, "segments")
        self._send(plan)
        self.gripper = float(plan.gripper[-1])
        if self.managed:
            self.execution = _Execution(msg, acts[: len(plan.positions)], plan, self._last_send)

    # sending --------------------------------------------------------------------------------------
    def _send(self, plan: Any) -> None:
        now = time.monotonic()
        self._seq_at_send = self._js_seq
        self._last_send, self._last_duration = now, plan.duration_s
        self.sent += 1
        if self.cartesian:
            self._stream = (plan, now, 0)
            self._stream_due()
        else:
            jt = JointTrajectory()
            jt.joint_names = list(self.joint_names)
            with_finger = self.params["gripper_mode"] == "trajectory"
            if with_finger:
                jt.joint_names.append(self.finger_names[0])
            for q, g, t in zip(plan.positions, plan.gripper, plan.times_s, strict=True):
                pt = JointTrajectoryPoint()
                pt.positions = [float(x) for x in q] + ([finger_position(g)] if with_finger else [])
                pt.time_from_start = _duration(float(t))
                jt.points.append(pt)
            self.pub_traj.publish(jt)
        if hasattr(self, "pub_gripper"):
            self.pub_gripper.publish(Float64MultiArray(data=[finger_position(float(plan.gripper[-1]))]))

    def _stream_due(self) -> None:
        """cartesian: publish each tcp target when its control period begins."""
        if self._stream is None:
            return
        plan, t0, k = self._stream
        elapsed = time.monotonic() - t0
        period = self.limits.control_period_s
        while k < len(plan.times_s) and elapsed >= plan.times_s[k] - period:
            self._publish_pose(plan.tcp_pos[k], plan.tcp_mat[k])
            k += 1
        self._stream = (plan, t0, k) if k < len(plan.times_s) else None

    def _publish_pose(self, pos: np.ndarray, mat: np.ndarray) -> None:
        from physreflect_ros.robot.segments import quat_wxyz

        ps = PoseStamped()
        ps.header.stamp, ps.header.frame_id = stamp_now(self), self.params["base_frame"]
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(x) for x in pos)
        w, x, y, z = quat_wxyz(mat)
        ps.pose.orientation.w, ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z = w, x, y, z
        self.pub_pose.publish(ps)

    def _send_hold(self) -> None:
        """Stop the arm where it is: one point at the measured posture with zero velocity."""
        if self.js is None:
            return
        self.holds_sent += 1
        self._stream = None
        self._last_duration = 0.0
        if self.cartesian:
            pos, mat = self.kin.fk(self.js.q)
            self._publish_pose(pos, mat)
            return
        jt = JointTrajectory()
        jt.joint_names = list(self.joint_names)
        positions = [float(x) for x in self.js.q]
        if self.params["gripper_mode"] == "trajectory":
            jt.joint_names.append(self.finger_names[0])
            positions.append(finger_position(self.gripper))
        pt = JointTrajectoryPoint()
        pt.positions = positions
        pt.velocities = [0.0] * len(positions)
        pt.time_from_start = _duration(self.params["hold_time_s"])
        jt.points.append(pt)
        self.pub_traj.publish(jt)

    # supervision ----------------------------------------------------------------------------------
    def _tick(self) -> None:
        now = time.monotonic()
        self._stream_due()
        if self.pending is not None and now - self.pending[2] > self.params["joint_state_timeout_s"]:
            msg = self.pending[0]
            self.pending = None
            self.rejects("action_segment", f"step {msg.step_id}: no joint_states since the last trajectory within "
                         f"{self.params['joint_state_timeout_s']} s")
        if self.execution is not None:
            self._progress()
        if not self.active:
            return
        stale = self.js is None or now - self.js.received > self.params["joint_state_timeout_s"]
        if stale:
            age = "never" if self.js is None else f"{now - self.js.received:.2f} s ago"
            if self.managed:
                self.get_logger().error(f"joint_states stale (last {age}): ending episode {self.episode_id}")
                self._abort(f"error: joint_states stale (last {age})")
                return
            self.get_logger().warning(f"joint_states stale (last {age})", throttle_duration_sec=5.0)
        idle = now - self.last_command
        limit = self.params["watchdog_timeout_s"]
        if self.holding and self.managed:
            reason = self.hold_step(idle, lambda: self._publish_observation(self.expected_step))
            if reason:
                self._abort(reason)
            return
        if self.holding or self.execution is not None or self.pending is not None or idle <= limit:
            return
        self.holding = f"holding: no valid command for {idle:.2f} s (watchdog {limit} s)"
        self.get_logger().warning(self.holding)
        if now < self._last_send + self._last_duration or self._stream is not None:
            self._send_hold()
        if self.managed:
            self._publish_status(EpisodeStatus.EVENT_STAGE)

    def _progress(self) -> None:
        """bridge-managed: intermediate observations on the control grid, the step's end when tracked."""
        ex, js = self.execution, self.js
        if ex is None or js is None:
            return
        plan = ex.plan
        n = len(plan.times_s)
        elapsed = time.monotonic() - ex.t0
        while ex.observed < n - 1 and elapsed >= plan.times_s[ex.observed]:
            ex.observed += 1
            self.control_steps += 1
            self._publish_observation(-1)
        if elapsed < plan.duration_s or js.received < ex.t0 + plan.duration_s:
            return
        from physreflect_ros.sim.physics import rotvec_from_mat

        pos, mat = self.kin.fk(js.q)
        perr = float(np.linalg.norm(pos - plan.tcp_pos[-1]))
        rerr = float(np.linalg.norm(rotvec_from_mat(plan.tcp_mat[-1] @ mat.T)))
        at_rest = float(np.max(np.abs(js.qvel))) <= self.params["settle_velocity"]
        reached = perr <= self.params["goal_tolerance_m"] and rerr <= self.params["goal_tolerance_rad"] and at_rest
        if not reached and elapsed < plan.duration_s + self.params["goal_timeout_s"]:
            return
        if not reached:
            ex.events.append(f"goal_timeout:{perr:.4f}m {rerr:.3f}rad@{self.control_steps + 1}")
        self._finish(ex)

    def _finish(self, ex: _Execution) -> None:
        plan = ex.plan
        while ex.observed < len(plan.times_s) - 1:
            ex.observed += 1
            self.control_steps += 1
            self._publish_observation(-1)
        self.control_steps += 1
        self.execution = None
        done = self.control_steps >= self.max_steps
        self._publish_observation(int(ex.msg.step_id) + 1, done=done)
        rep = StepReport()
        rep.header.stamp, rep.header.frame_id = stamp_now(self), self.params["base_frame"]
        rep.episode_id, rep.step_id = ex.msg.episode_id, ex.msg.step_id
        rep.execute_steps, rep.action_dim = len(plan.positions), 7
        rep.commanded_actions = as_array(ex.commanded, "float32")
        rep.applied_actions = as_array(plan.applied, "float32")
        rep.clamped, rep.clamp_reasons = plan.clamped, list(plan.reasons)
        rep.held = bool(ex.msg.hold)
        rep.stage_index, rep.stage_name = 0, self._stages()[0] if self._stages() else ""
        rep.stages_done = [False] * len(self._stages())
        rep.success, rep.done, rep.failed = False, done, False
        rep.events = list(ex.events)
        self.pub_report.publish(rep)
        # the watchdog counts from when the graph was asked for the next segment
        self.last_command = time.monotonic()
        if done:
            self.active = False
            self._publish_status(EpisodeStatus.EVENT_END, reason="timeout")

    # publishing (bridge-managed) ------------------------------------------------------------------
    def _stages(self) -> tuple[str, ...]:
        from physreflect_ros.sim.tasks import TASKS

        return tuple(TASKS[self.task].stages) if self.task in TASKS else ()

    def _publish_observation(self, decision_step: int, done: bool = False) -> None:
        js = self.js
        if js is None:
            return
        pos, mat = self.kin.fk(js.q)
        m = ArmObservation()
        m.header.stamp, m.header.frame_id = stamp_now(self), self.params["base_frame"]
        m.episode_id, m.step_id, m.decision_step = self.episode_id or 0, self.control_steps, int(decision_step)
        m.episode_done = done
        m.task, m.instruction, m.sim_time = self.task, self.instruction, time.monotonic() - self.t_start
        m.qpos, m.qvel = as_array(js.q, "float64"), as_array(js.qvel, "float64")
        m.tcp_pos, m.tcp_mat = as_array(pos, "float64"), as_array(mat, "float64")
        opening = js.opening if js.opening is not None else 2 * finger_position(self.gripper)
        m.gripper_opening, m.gripper_command = float(opening), float(self.gripper)
        m.wrench = as_array(self._wrench_vector() - self.tare, "float64")
        objs, present = self.objects if self.objects is not None else (np.zeros((2, 3)), np.zeros(2))
        m.objects, m.goals, m.present = as_array(objs, "float64"), as_array(np.zeros((2, 3)), "float64"), \
            as_array(present, "float64")
        m.articulation, m.articulation_present = 0.0, False
        m.stage, m.n_stages = 0, len(self._stages())
        self.pub_obs.publish(m)

    def _publish_status(self, event: int, reason: str = "") -> None:
        s = self.new_status(event, reason)
        s.instruction = self.instruction
        s.stage_names = list(self._stages())
        s.stages_done = [False] * len(s.stage_names)
        s.stage_index, s.success = 0, False
        self.pub_status.publish(s)


def main(args: list[str] | None = None) -> int:
    """Run the trajectory bridge node."""
    return run_node(TrajectoryBridge, args)


if __name__ == "__main__":
    raise SystemExit(main())
