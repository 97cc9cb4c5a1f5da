# Parameters of the trajectory_bridge node (defaults as declared in physreflect_ros/nodes/trajectory_bridge.py).
trajectory_bridge:
  ros__parameters:
    # what the robot is sent: joint_trajectory (JointTrajectory on trajectory_topic) or cartesian (PoseStamped tcp targets on cartesian_topic) (one of: joint_trajectory, cartesian)
    command_mode: "joint_trajectory"
    # bridge: the bridge runs episodes and publishes ArmObservation, StepReport and EpisodeStatus (a real robot); external: arm_driver (interface trajectory) or a task monitor does (one of: bridge, external)
    episode_manager: "bridge"
    # task of bridge-managed episodes (an EpisodeCommand may name another) (one of: table_busy, drawer_cycle, lid_open, shelf_insert, part_assembly)
    task: "drawer_cycle"
    # the decision nodes' variant, reported in EpisodeStatus.variant (physreflect run/launch set it; '' = not known here)
    variant: ""
    # instruction of bridge-managed episodes; '' = the task's template for the seed
    instruction: ""
    # JointTrajectory command topic (ros2_control JTC topic interface)
    trajectory_topic: "arm_controller/joint_trajectory"
    # PoseStamped tcp target topic (command_mode cartesian)
    cartesian_topic: "cartesian_controller/target_frame"
    # gripper command: trajectory (the first finger joint in the JointTrajectory), topic (Float64MultiArray on gripper_topic) or none (one of: trajectory, topic, none)
    gripper_mode: "trajectory"
    # gripper command topic (Float64MultiArray), data[0] = finger position (m, 0 closed .. 0.04 open)
    gripper_topic: "gripper_controller/commands"
    # the robot's arm joint names, in the order of the MJCF's joint1..joint7 (base to wrist)
    joint_names: ["panda_joint1", "panda_joint2", "panda_joint3", "panda_joint4", "panda_joint5", "panda_joint6", "panda_joint7"]
    # finger joint names in joint_states (the opening is their sum, m); the first one is commanded with gripper_mode trajectory
    finger_joints: ["panda_finger_joint1", "panda_finger_joint2"]
    # arm MJCF for kinematics (naming contract of sim/assets/panda_arm.xml); '' = ours
    mjcf_path: ""
    # frame of the arm base: tcp poses, Cartesian targets, object poses
    base_frame: "base"
    # time per action of a segment (s); the policies act at 10 Hz [0.02, 1.0]
    control_period_s: 0.1
    # fraction of the joint velocity limits a trajectory may use [0.05, 1.0]
    velocity_scale: 1.0
    # largest tcp displacement per action and axis (m) [0.001, 0.2]
    max_dpos_m: 0.05
    # largest rotation per action and axis (rad) [0.001, 1.0]
    max_drot_rad: 0.3
    # tcp workspace box, min x (m, base frame) [-2.0, 2.0]
    workspace_x_min_m: 0.2
    # tcp workspace box, max x (m, base frame) [-2.0, 2.0]
    workspace_x_max_m: 0.85
    # tcp workspace box, min y (m, base frame) [-2.0, 2.0]
    workspace_y_min_m: -0.5
    # tcp workspace box, max y (m, base frame) [-2.0, 2.0]
    workspace_y_max_m: 0.5
    # tcp workspace box, min z (m, base frame) [-2.0, 2.0]
    workspace_z_min_m: 0.012
    # tcp workspace box, max z (m, base frame) [-2.0, 2.0]
    workspace_z_max_m: 0.6
    # damping lambda of the least-squares IK (m, rad) [0.0001, 1.0]
    ik_damping: 0.05
    # IK iterations per trajectory point [1, 1000]
    ik_max_iterations: 100
    # hold when no valid segment arrives for this long (s) [0.05, 60.0]
    watchdog_timeout_s: 1.0
    # while holding, re-send the step's observation this often, so a node that restarted or joined late gets the step it missed (s, 0 = never) [0.0, 60.0]
    resend_s: 2.0
    # end the episode with a named error after holding this long (s, 0 = never) [0.0, 3600.0]
    hold_timeout_s: 60.0
    # joint_states older than this are stale (s): a segment waits this long for a fresh one; a bridge-managed episode ends with an error [0.01, 10.0]
    joint_state_timeout_s: 0.5
    # bridge-managed: tcp position error at which a step is done (m) [0.0001, 0.1]
    goal_tolerance_m: 0.005
    # bridge-managed: tcp rotation error at which a step is done (rad) [0.0001, 1.0]
    goal_tolerance_rad: 0.05
    # bridge-managed: joint speed below which the arm is at rest (rad/s) [0.0001, 1.0]
    settle_velocity: 0.05
    # bridge-managed: how long past a trajectory's nominal end a step may take (s) [0.0, 30.0]
    goal_timeout_s: 1.0
    # time_from_start of the single point that stops the arm (s) [0.01, 5.0]
    hold_time_s: 0.2
    # bridge-managed: subtract the wrench measured at the episode start
    tare_wrench: true
    # configure and activate on start (no lifecycle manager needed)
    autostart: true
