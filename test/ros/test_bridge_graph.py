"""The real-robot path over real DDS on loopback, in separate processes.

1. ActionSegment -> trajectory_bridge -> JointTrajectory -> the simulated arm_driver's trajectory
   interface: a whole graph runs an episode, the bag holds its Transitions, one trajectory was sent
   per segment, and the arm moved the way the segments said.
2. trajectory_bridge managing episodes for a robot (a kinematic fake ros2_control robot in this
   process): observations from joint_states + wrench, StepReports, the episode end at max_steps,
   rejection of bad segments, the watchdog hold and the stale-joint_states stop.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import rclpy
from physreflect_msgs.msg import ActionSegment, ArmObservation, EpisodeCommand, EpisodeStatus, StepReport
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from physreflect_ros.bag.plain import from_rosbags
from physreflect_ros.bag.reader import is_finalized, iter_messages
from physreflect_ros.bag.typestore import typestore
from physreflect_ros.graph.launcher import Launcher
from physreflect_ros.graph.specs import graph_specs
from physreflect_ros.nodes.common import COMMAND_QOS, LATCHED_QOS, RELIABLE_QOS, SENSOR_QOS, Topics, stamp_now
from physreflect_ros.nodes.episode_client import EpisodeClient
from physreflect_ros.robot.contract import ARM_JOINT_NAMES, FINGER_JOINT_NAMES, TRAJECTORY_TOPIC
from physreflect_ros.robot.kinematics import ArmKinematics
from physreflect_ros.rosenv import pick_domain_id

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"  # the committed checkpoints: the test needs a policy, not a good one
STORE = typestore()


def _domain(k: int) -> int:
    return pick_domain_id(os.getpid() + 31 * k)


def _decode(bag: Path, topic: str) -> list[dict]:
    return [from_rosbags(STORE.deserialize_cdr(m.data, m.typename), STORE) for m in iter_messages(bag, topics=[topic])]


def _rejections(log: Path) -> list[str]:
    return [line for line in log.read_text().splitlines() if "rejected" in line]


@pytest.mark.skipif(not (MODELS / "full" / "checkpoint.pt").is_file(), reason="no models/full checkpoint")
def test_episode_through_the_bridge_to_the_simulated_arm(tmp_path: Path) -> None:
    steps = 12
    bag = tmp_path / "bag"
    # extra_topics: the nodes' log too (rosout keeps its history for late, transient-local subscribers),
    # and a graph topic named again, which is still recorded once
    extra = ["/rosout=rcl_interfaces/msg/Log@latched", "/physreflect/transition=physreflect_msgs/msg/Transition"]
    specs = graph_specs(task="drawer_cycle", variant="full", models_dir=MODELS, bag_path=bag, bridge="sim",
                        overrides={"recorder": {"extra_topics": extra}})
    names = [s.name for s in specs]
    assert "trajectory_bridge" in names and "arm_driver" in names
    assert next(s for s in specs if s.name == "arm_driver").parameters["interface"] == "trajectory"
    domain = _domain(1)
    launcher = Launcher(specs, log_dir=tmp_path / "logs", domain_id=domain, on_death="stop")
    launcher.start()
    rclpy.init(domain_id=domain)
    client = EpisodeClient("bridge_test_client")
    trajectories: list[JointTrajectory] = []
    client.create_subscription(JointTrajectory, TRAJECTORY_TOPIC, trajectories.append, COMMAND_QOS)
    try:
        client.wait_for_graph(launcher.poll)
        # the bridge publishes the trajectories and the driver takes them
        client.spin_until(lambda: client.count_publishers(TRAJECTORY_TOPIC) >= 1
                          and client.count_subscribers(TRAJECTORY_TOPIC) >= 2, 30, "the trajectory topic",
                          launcher.poll)
        out = client.run_episode(1, 7, max_steps=steps, timeout_s=120, alive=launcher.poll)
        client.spin_until(lambda: client.transitions.get(1, 0) >= out.steps and len(trajectories) >= out.steps,
                          10, "the last transition and trajectory", launcher.poll)
        end = time.monotonic() + 0.6  # the recorder flushes every 0.5 s
        client.spin_until(lambda: time.monotonic() > end, 5, "the recorder to write")
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        codes = launcher.stop()
    assert out.steps == steps and out.reason == "timeout", out.summary()
    assert all(c == 0 for c in codes.values()), codes
    for node in ("trajectory_bridge", "arm_driver"):
        assert not _rejections(tmp_path / "logs" / f"{node}.log"), _rejections(tmp_path / "logs" / f"{node}.log")
    assert is_finalized(bag)
    transitions = _decode(bag, "/physreflect/transition")
    assert [t["step_id"] for t in transitions] == list(range(steps))
    segments = _decode(bag, "/physreflect/action_segment")
    reports = _decode(bag, "/physreflect/step_report")
    assert len(reports) == steps
    # one trajectory per executed segment, one point per executed action, 0.1 s apart, arm joints + finger
    assert len(trajectories) == len(segments) == steps
    for traj, rep in zip(trajectories, reports, strict=True):
        assert list(traj.joint_names) == [*ARM_JOINT_NAMES, FINGER_JOINT_NAMES[0]]
        assert len(traj.points) == rep["execute_steps"]
        times = [p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec for p in traj.points]
        assert np.allclose(times, 0.1 * np.arange(1, len(times) + 1))
        assert all(np.all(np.isfinite(p.positions)) and len(p.positions) == 8 for p in traj.points)
    # the arm went where the segments said: tcp displacement over each step vs the commanded deltas
    obs = {o["decision_step"]: o for o in _decode(bag, "/physreflect/observation") if o["decision_step"] >= 0}
    moved_total, commanded_total = np.zeros(3), np.zeros(3)
    for rep in reports:
        t = rep["step_id"]
        cmd = np.asarray(rep["commanded_actions"]).reshape(-1, 7)[:, :3].sum(axis=0)
        moved = np.asarray(obs[t + 1]["tcp_pos"]) - np.asarray(obs[t]["tcp_pos"])
        moved_total += moved
        commanded_total += cmd
        if np.linalg.norm(cmd) > 0.005:
            cos = moved @ cmd / (np.linalg.norm(moved) * np.linalg.norm(cmd))
            assert cos > 0.85, f"step {t}: commanded {cmd}, moved {moved} (cos {cos:.2f})"
            # the position servos lag a moving target: about 2/3 of a step's delta within its 0.1 s
            assert 0.3 < np.linalg.norm(moved) / np.linalg.norm(cmd) < 1.2, (t, cmd, moved)
    cos = moved_total @ commanded_total / (np.linalg.norm(moved_total) * np.linalg.norm(commanded_total))
    assert np.linalg.norm(commanded_total) > 0.02 and cos > 0.95, (commanded_total, moved_total)
    # the bag holds what the robot was told, message for message
    recorded = _decode(bag, "/" + TRAJECTORY_TOPIC)
    assert len(recorded) == len(trajectories)
    for rec, traj in zip(recorded, trajectories, strict=True):
        assert rec["joint_names"] == list(traj.joint_names)
        assert np.allclose([p["positions"] for p in rec["points"]], [list(p.positions) for p in traj.points])
    # and the extra topic: the recorder's own start-up line among the nodes' logs
    logs = _decode(bag, "/rosout")
    assert any(m["name"] == "recorder" and m["msg"].startswith("recording ") for m in logs), len(logs)


class _FakeRobot:
    """A kinematic ros2_control robot: follows JointTrajectory points linearly in wall time and
    publishes joint_states (arm + fingers) and a constant sensor-frame wrench at 100 Hz."""

    def __init__(self, node: rclpy.node.Node, q0: np.ndarray) -> None:
        from geometry_msgs.msg import WrenchStamped

        self.node = node
        self.q = np.r_[q0, 0.04, 0.04]
        self.qvel = np.zeros(9)
        self.segments: list[tuple[float, np.ndarray]] = []  # (absolute time, target)
        self.received: list[JointTrajectory] = []
        self.publishing = True
        self.pub_js = node.create_publisher(JointState, Topics.JOINT_STATES, 10)
        self.pub_w = node.create_publisher(WrenchStamped, Topics.WRENCH, 10)
        self.wrench = WrenchStamped()
        self.wrench.header.frame_id = "ft_sensor"
        self.wrench.wrench.force.z = 7.0  # the hand's weight: the bridge tares it away
        node.create_subscription(JointTrajectory, TRAJECTORY_TOPIC, self._on_traj, 10)
        node.create_timer(0.01, self._tick)

    def _on_traj(self, msg: JointTrajectory) -> None:
        self.received.append(msg)
        now = time.monotonic()
        names = list(msg.joint_names)
        order = [*ARM_JOINT_NAMES, *FINGER_JOINT_NAMES]
        self.segments = []
        for p in msg.points:
            target = self.q.copy()
            for i, n in enumerate(names):
                target[order.index(n)] = p.positions[i]
                if n == FINGER_JOINT_NAMES[0]:
                    target[order.index(FINGER_JOINT_NAMES[1])] = p.positions[i]
            self.segments.append((now + p.time_from_start.sec + 1e-9 * p.time_from_start.nanosec, target))
        self._from = (now, self.q.copy())

    def _tick(self) -> None:
        now = time.monotonic()
        q_old = self.q.copy()
        while self.segments:
            t_end, target = self.segments[0]
            t_start, q_start = self._from
            if now >= t_end:
                self.q = target.copy()
                self._from = (t_end, target.copy())
                self.segments.pop(0)
                continue
            self.q = q_start + (target - q_start) * (now - t_start) / (t_end - t_start)
            break
        self.qvel = (self.q - q_old) / 0.01 if self.segments else np.zeros(9)
        if not self.publishing:
            return
        js = JointState()
        js.header.stamp = stamp_now(self.node)
        js.name = [*ARM_JOINT_NAMES, *FINGER_JOINT_NAMES]
        js.position, js.velocity = [float(x) for x in self.q], [float(x) for x in self.qvel]
        self.pub_js.publish(js)
        self.wrench.header.stamp = js.header.stamp
        self.pub_w.publish(self.wrench)


def _segment(episode: int, step: int, rows: np.ndarray) -> ActionSegment:
    seg = ActionSegment()
    seg.episode_id, seg.step_id = episode, step
    seg.horizon, seg.action_dim, seg.execute_steps = len(rows), 7, len(rows)
    seg.actions = [float(x) for x in np.asarray(rows, dtype=np.float32).ravel()]
    seg.energy, seg.candidate_index, seg.attempts, seg.feasible = float("nan"), -1, 1, True
    return seg


def test_bridge_runs_episodes_for_a_robot_driver(tmp_path: Path) -> None:
    specs = [s for s in graph_specs(task="drawer_cycle", record=False, bridge="robot") if s.name == "trajectory_bridge"]
    assert specs[0].parameters["episode_manager"] == "bridge"
    specs[0].parameters.update(watchdog_timeout_s=0.4, joint_state_timeout_s=0.3, resend_s=0.5, hold_timeout_s=2.0)
    domain = _domain(2)
    launcher = Launcher(specs, log_dir=tmp_path / "logs", domain_id=domain, on_death="stop")
    launcher.start()
    rclpy.init(domain_id=domain)
    node = rclpy.create_node("fake_robot_and_graph")
    kin = ArmKinematics()
    robot = _FakeRobot(node, kin.home())
    obs: list[ArmObservation] = []
    reports: list[StepReport] = []
    status: list[EpisodeStatus] = []
    node.create_subscription(ArmObservation, Topics.OBSERVATION, obs.append, RELIABLE_QOS)
    node.create_subscription(StepReport, Topics.STEP_REPORT, reports.append, RELIABLE_QOS)
    node.create_subscription(EpisodeStatus, Topics.EPISODE_STATUS, status.append, LATCHED_QOS)
    pub_cmd = node.create_publisher(EpisodeCommand, Topics.EPISODE_COMMAND, RELIABLE_QOS)
    pub_seg = node.create_publisher(ActionSegment, Topics.ACTION, COMMAND_QOS)

    def spin_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not pred():
            assert launcher.poll(), f"the bridge died waiting for {what}: {launcher.deaths}"
            assert time.monotonic() < deadline, (f"timed out waiting for {what}; status "
                                                 f"{[(s.episode_id, s.event, s.driver_state) for s in status[-3:]]}")
            rclpy.spin_once(node, timeout_sec=0.02)

    def ended(episode: int) -> EpisodeStatus | None:
        return next((s for s in status if s.episode_id == episode and s.event == EpisodeStatus.EVENT_END), None)

    def start_episode(episode: int, seed: int, max_steps: int) -> None:
        """START, repeated each second until the episode's first observation, as EpisodeClient does (DDS drops
        a sample that reaches the bridge's reader before it has matched our writer; the bridge ignores a repeat)."""
        cmd = EpisodeCommand(command=EpisodeCommand.COMMAND_START, episode_id=episode, seed=seed, max_steps=max_steps)
        deadline = time.monotonic() + 10
        while not any(o.episode_id == episode and o.decision_step == 0 for o in obs):
            assert time.monotonic() < deadline, f"episode {episode} did not start; status {status[-3:]}"
            pub_cmd.publish(cmd)
            t_next = time.monotonic() + 1.0
            spin_until(lambda e=episode, t=t_next: time.monotonic() > t or any(
                o.episode_id == e and o.decision_step == 0 for o in obs), 2, f"episode {episode}'s observation 0")

    try:
        # matched by our own writers, not only seen on the graph: a reader the graph cache lists may not
        # be matched by this process's writer yet, and a command published then is never delivered
        spin_until(lambda: pub_seg.get_subscription_count() >= 1 and node.count_publishers(TRAJECTORY_TOPIC) >= 1
                   and pub_cmd.get_subscription_count() >= 1, 60, "the bridge to come up")
        spin_until(lambda: bool(status), 10, "the bridge's idle status")
        # a START before the robot's first joint_states is refused (the bridge does not start blind), and
        # the client's repeat starts the episode once they come: the robot is silent for the first START
        robot.publishing = False
        t_quiet = time.monotonic() + 0.6  # past joint_state_timeout_s 0.3: the last joint_states are stale
        spin_until(lambda: time.monotonic() > t_quiet, 3, "the robot's joint_states to go stale")
        for _ in range(3):  # repeated, as the client does: one START can be lost to one-sided matching
            pub_cmd.publish(EpisodeCommand(command=EpisodeCommand.COMMAND_START, episode_id=1, seed=3, max_steps=4))
            t_quiet = time.monotonic() + 0.4
            spin_until(lambda t=t_quiet: time.monotonic() > t, 3, "the START without joint_states")
        assert not any(o.episode_id == 1 for o in obs), "the bridge started an episode without joint_states"
        robot.publishing = True
        start_episode(1, 3, 4)
        o0 = next(o for o in obs if o.decision_step == 0)
        start = np.asarray(o0.tcp_pos)
        assert np.allclose(o0.qpos, kin.home()) and np.allclose(o0.wrench, 0.0, atol=1e-9)  # tared
        assert o0.instruction and o0.task == "drawer_cycle" and o0.n_stages == 4
        # malformed or out-of-turn segments are rejected and never reach the robot
        bad = _segment(1, 0, np.array([[np.nan, 0, 0, 0, 0, 0, 0]]))
        pub_seg.publish(bad)
        pub_seg.publish(_segment(1, 5, np.zeros((1, 7))))
        pub_seg.publish(_segment(1, 0, np.array([[0.5, 0, 0, 0, 0, 0, 0]])))
        t_end = time.monotonic() + 0.3
        spin_until(lambda: time.monotonic() > t_end, 1, "rejections")
        assert robot.received == []
        # two segments of two +x/-z actions each: max_steps 4 control steps ends the episode
        rows = np.array([[0.01, 0.0, -0.005, 0.0, 0.0, 0.0, 0.0], [0.01, 0.0, -0.005, 0.0, 0.0, 0.0, 1.0]])
        for step in range(2):
            pub_seg.publish(_segment(1, step, rows))
            spin_until(lambda s=step: any(r.step_id == s for r in reports), 10, f"the StepReport of step {step}")
        spin_until(lambda: ended(1) is not None and any(o.decision_step == 2 for o in obs), 5,
                   "the end of episode 1")
        end = ended(1)
        assert end is not None and end.termination_reason == "timeout" and end.step_id == 2
        decided = [o.decision_step for o in obs if o.episode_id == 1]
        assert decided == [0, -1, 1, -1, 2], decided
        assert next(o for o in obs if o.decision_step == 2).episode_done
        assert len(robot.received) == 2 and all(len(t.points) == 2 for t in robot.received)
        moved = np.asarray(obs[-1].tcp_pos) - start
        assert np.allclose(moved, rows[:, :3].sum(axis=0) * 2, atol=0.002), moved
        assert obs[-1].gripper_command == 1.0 and obs[-1].gripper_opening < 0.001
        for r in reports:
            assert np.allclose(np.reshape(r.commanded_actions, (-1, 7)), rows.astype(np.float32))
            assert np.allclose(np.reshape(r.applied_actions, (-1, 7)), rows, atol=2e-4) and not r.clamped
            assert not r.success and r.diagnostic_names == [] and len(r.sim_state_before) == 0
        # a stop while a 0.8 s trajectory runs: the arm is stopped where it is (one point, zero velocity)
        start_episode(2, 4, 50)
        pub_seg.publish(_segment(2, 0, np.tile(rows[:1], (8, 1))))
        spin_until(lambda: len(robot.received) == 3, 5, "the 8-point trajectory")
        pub_cmd.publish(EpisodeCommand(command=EpisodeCommand.COMMAND_STOP, episode_id=2))
        spin_until(lambda: len(robot.received) == 4, 5, "the hold trajectory")
        hold = robot.received[-1]
        assert len(hold.points) == 1 and list(hold.points[0].velocities) == [0.0] * 8
        spin_until(lambda: ended(2) is not None, 5, "the end of episode 2")
        assert ended(2).termination_reason == "aborted"
        # the watchdog: one segment, then silence -> holding, said in EpisodeStatus
        start_episode(3, 5, 50)
        pub_seg.publish(_segment(3, 0, rows[:1]))
        spin_until(lambda: any(s.episode_id == 3 and s.driver_state.startswith("holding") for s in status), 5,
                   "the watchdog to hold")
        # a hold is bounded: step 1's observation is re-sent (a late or restarted node gets it), then
        # after hold_timeout_s the episode ends with the cause named
        t_hold = time.monotonic()
        spin_until(lambda: ended(3) is not None, 8, "the hold timeout")
        waited = time.monotonic() - t_hold
        assert "hold_timeout_s 2" in ended(3).termination_reason and waited < 6.0, (ended(3).termination_reason, waited)
        step1 = [o for o in obs if o.episode_id == 3 and o.decision_step == 1]
        assert len(step1) >= 3, f"step 1's observation sent {len(step1)} times during a 2 s hold (resend_s 0.5)"
        # the robot's driver goes quiet: the episode ends with an error instead of running blind
        start_episode(4, 6, 50)
        robot.publishing = False
        spin_until(lambda: ended(4) is not None, 5, "the stale joint_states stop")
        assert ended(4).termination_reason.startswith("error: joint_states stale"), ended(4).termination_reason
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        codes = launcher.stop()
    assert codes == {"trajectory_bridge": 0}, codes
    rejected = _rejections(tmp_path / "logs" / "trajectory_bridge.log")
    # the START sent while the robot was silent (and any repeat that beat its first joint_states)
    early = [r for r in rejected if "cannot start episode 1: no joint_states" in r]
    assert early, rejected
    rejected = [r for r in rejected if r not in early]
    reasons = " ".join(rejected)
    assert len(rejected) == 3 and "NaN" in reasons and "step id 5" in reasons and "out of range" in reasons, rejected


def test_simulated_arm_trajectory_interface_pairs_segments_and_trajectories(tmp_path: Path) -> None:
    """arm_driver (interface trajectory) + trajectory_bridge (external) with this process as the decision
    side: multi-action and hold segments, a stray hold, and a malformed trajectory."""
    from trajectory_msgs.msg import JointTrajectoryPoint

    specs = [s for s in graph_specs(task="drawer_cycle", record=False, bridge="sim")
             if s.name in ("arm_driver", "trajectory_bridge")]
    domain = _domain(3)
    launcher = Launcher(specs, log_dir=tmp_path / "logs", domain_id=domain, on_death="stop")
    launcher.start()
    rclpy.init(domain_id=domain)
    client = EpisodeClient("trajectory_interface_test")
    obs: list[ArmObservation] = []
    reports: list[StepReport] = []
    trajectories: list[JointTrajectory] = []
    joints: list[JointState] = []
    client.create_subscription(ArmObservation, Topics.OBSERVATION, obs.append, RELIABLE_QOS)
    client.create_subscription(StepReport, Topics.STEP_REPORT, reports.append, RELIABLE_QOS)
    client.create_subscription(JointTrajectory, TRAJECTORY_TOPIC, trajectories.append, COMMAND_QOS)
    client.create_subscription(JointState, Topics.JOINT_STATES, joints.append, SENSOR_QOS)
    pub_seg = client.create_publisher(ActionSegment, Topics.ACTION, COMMAND_QOS)
    pub_traj = client.create_publisher(JointTrajectory, TRAJECTORY_TOPIC, COMMAND_QOS)
    alive = launcher.poll
    try:
        # matched on our writers' side too: graph discovery can see a reader before our reliable writer
        # has matched it, and a segment published then is lost (the driver's watchdog holds; seen on CI)
        client.spin_until(lambda: client.count_publishers(TRAJECTORY_TOPIC) >= 2
                          and client.count_subscribers(Topics.ACTION) >= 2
                          and client.count_publishers(Topics.EPISODE_STATUS) >= 1
                          and pub_seg.get_subscription_count() >= 2 and pub_traj.get_subscription_count() >= 1,
                          60, "driver and bridge", alive)
        client.pub.publish(client.command(EpisodeCommand.COMMAND_START, 1, seed=3, max_steps=20))
        client.spin_until(lambda: any(o.decision_step == 0 for o in obs), 20, "observation 0", alive)
        start = np.asarray(obs[-1].tcp_pos)
        rows = np.array([[0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0]] * 3)
        pub_seg.publish(_segment(1, 0, rows))
        client.spin_until(lambda: len(reports) == 1 and obs[-1].decision_step == 1, 10, "step 0", alive)
        assert [o.decision_step for o in obs] == [0, -1, -1, 1]
        assert reports[0].execute_steps == 3 and len(trajectories[-1].points) == 3
        assert np.allclose(np.reshape(reports[0].commanded_actions, (-1, 7)), rows.astype(np.float32))
        moved = np.asarray(obs[-1].tcp_pos) - start
        assert 0.015 < moved[1] < 0.035 and abs(moved[0]) < 0.005 and abs(moved[2]) < 0.005, moved
        # joint_states carries the fingers, as a robot's do
        assert list(joints[-1].name) == [*ARM_JOINT_NAMES, *FINGER_JOINT_NAMES]
        # a stop from a watchdog (one point here, zero velocity) between steps: acknowledged, not a step
        q_now = list(joints[-1].position)[:7]
        hold = JointTrajectory(joint_names=list(ARM_JOINT_NAMES))
        hold.points.append(JointTrajectoryPoint(positions=q_now, velocities=[0.0] * 7))
        hold.points[0].time_from_start.nanosec = 200_000_000
        pub_traj.publish(hold)
        # a malformed trajectory: rejected, counted
        bad = JointTrajectory(joint_names=list(ARM_JOINT_NAMES))
        bad.points.append(JointTrajectoryPoint(positions=[float("nan")] * 7))
        bad.points[0].time_from_start.nanosec = 100_000_000
        pub_traj.publish(bad)
        # had the stray hold been queued (it may arrive before or after the segment), step 1 would
        # run its one point instead of the bridge's two
        pub_seg.publish(_segment(1, 1, rows[:2]))
        client.spin_until(lambda: len(reports) == 2, 10, "step 1", alive)
        assert reports[1].execute_steps == 2 and not reports[1].held
        seg = _segment(1, 2, np.zeros((1, 7)))
        seg.hold = True
        pub_seg.publish(seg)
        client.spin_until(lambda: len(reports) == 3, 10, "step 2 (hold)", alive)
        assert reports[2].held and reports[2].execute_steps == 1
        pub_seg.publish(_segment(1, 3, np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] * 4)))
        client.spin_until(lambda: len(reports) == 4 and obs[-1].decision_step == 4, 10, "step 3 (gripper)", alive)
        assert obs[-1].gripper_command == 1.0 and obs[-1].decision_step == 4
        assert [r.step_id for r in reports] == [0, 1, 2, 3]
    finally:
        client.destroy_node()
        rclpy.try_shutdown()
        codes = launcher.stop()
    assert all(c == 0 for c in codes.values()), codes
    assert not _rejections(tmp_path / "logs" / "trajectory_bridge.log")
    rejected = _rejections(tmp_path / "logs" / "arm_driver.log")
    assert len(rejected) == 1 and "NaN" in rejected[0], rejected
