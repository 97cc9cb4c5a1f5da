"""The topic contract between our graph and a robot driver (ros2_control style); docs/robot_contract.md
explains it. Names are relative, so a namespace moves them with the rest of the graph."""

from __future__ import annotations

from physreflect_ros.sim.physics import CONTROL_HZ, FINGER_OPEN

# robot -> graph
JOINT_STATES_TOPIC = "joint_states"  # sensor_msgs/JointState: positions rad, velocities rad/s, fingers m
WRENCH_TOPIC = "wrist_wrench"  # geometry_msgs/WrenchStamped: N, N m, in header.frame_id
OBJECT_POSES_TOPIC = "object_poses"  # geometry_msgs/PoseArray (optional): slot k = object k, base frame
# graph -> robot
TRAJECTORY_TOPIC = "arm_controller/joint_trajectory"  # trajectory_msgs/JointTrajectory (JTC topic interface)
CARTESIAN_TOPIC = "cartesian_controller/target_frame"  # geometry_msgs/PoseStamped, tcp target, base frame
GRIPPER_TOPIC = "gripper_controller/commands"  # std_msgs/Float64MultiArray [finger position, m]

# joint names of the Panda's ROS description (franka_description); the simulator publishes the same
ARM_JOINT_NAMES = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINT_NAMES = ("panda_finger_joint1", "panda_finger_joint2")
CONTROL_PERIOD_S = 1.0 / CONTROL_HZ  # one action of a segment per 0.1 s, as the policy was trained
FINGER_TRAVEL_M = FINGER_OPEN  # each finger: 0 closed .. 0.04 m open


def finger_position(gripper: float) -> float:
    """Finger joint position (m, each finger) of a gripper command (0 open .. 1 closed)."""
    return FINGER_TRAVEL_M * (1.0 - min(1.0, max(0.0, float(gripper))))


def gripper_command(finger: float) -> float:
    """Gripper command (0 open .. 1 closed) of a finger joint position (m, each finger)."""
    return min(1.0, max(0.0, 1.0 - float(finger) / FINGER_TRAVEL_M))
