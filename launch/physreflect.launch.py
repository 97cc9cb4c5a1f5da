"""Standard ROS 2 launch file, for users with a full ROS 2 Jazzy install.

Run: ros2 launch physreflect_ros physreflect.launch.py task:=drawer_cycle variant:=full

Starts the same nodes with the same parameter files as `physreflect launch`. Arguments:
task, variant, bag_path. The DDS environment (ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_DOMAIN_ID) is
taken from the shell, as with any ROS launch; without a Fast DDS profile of the user's (or static
peers), ours is set, as `physreflect launch` does (physreflect_ros/rosenv.py).
"""

from __future__ import annotations

import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from physreflect_ros.rosenv import LOOPBACK_PROFILE, PEERS_VAR, PROFILE_VAR

NODES = ("arm_driver", "perception_state", "policy_sampler", "feasibility_scorer", "reflector", "recorder")


def generate_launch_description() -> LaunchDescription:
    """The graph: one process per node, parameters from share/physreflect_ros/params."""
    share = get_package_share_directory("physreflect_ros")
    args = [
        DeclareLaunchArgument("task", default_value="drawer_cycle", description="simulated task"),
        DeclareLaunchArgument("variant", default_value="full",
                              description="base, no_reflection, no_feasibility, no_cycle_training, full"),
        DeclareLaunchArgument("bag_path", default_value="", description="bag folder ('' = bags/run_<time>)"),
    ]
    common = {"task": LaunchConfiguration("task"), "variant": LaunchConfiguration("variant")}
    nodes = []
    for name in NODES:
        overrides = dict(common)
        if name == "recorder":
            overrides = {"bag_path": LaunchConfiguration("bag_path")}
        nodes.append(Node(
            package="physreflect_ros", executable=name, name=name, output="screen",
            parameters=[os.path.join(share, "params", f"{name}.yaml"), overrides],
        ))
    # keep DDS on loopback unless the user deliberately set a wider range
    env = SetEnvironmentVariable(
        "ROS_AUTOMATIC_DISCOVERY_RANGE", os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    )
    dds = [env]
    # user data over UDP on 127.0.0.1, not Fast DDS shared memory (physreflect_ros/fastdds_loopback.xml)
    if not os.environ.get(PROFILE_VAR) and not os.environ.get(PEERS_VAR, "").strip():
        dds.append(SetEnvironmentVariable(PROFILE_VAR, LOOPBACK_PROFILE))
    return LaunchDescription([*dds, *args, *nodes])
