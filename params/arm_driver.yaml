# Parameters of the arm_driver node (defaults as declared in physreflect_ros/nodes/arm_driver.py).
arm_driver:
  ros__parameters:
    # task of the episodes (an EpisodeCommand may name another) (one of: table_busy, drawer_cycle, lid_open, shelf_insert, part_assembly)
    task: "drawer_cycle"
    # the decision nodes' variant, reported in EpisodeStatus.variant (physreflect run/launch set it; '' = not known here)
    variant: ""
    # disturbance level: none, mild, strong, mild_noise, strong_noise, push (one of: none, mild, strong, mild_noise, strong_noise, push)
    disturbances: "none"
    # another arm MJCF (same naming contract as sim/assets/panda_arm.xml); '' = ours
    mjcf_path: ""
    # hold position when no valid command arrives for this long (s) [0.05, 60.0]
    watchdog_timeout_s: 1.0
    # while holding, re-send the step's observation this often, so a node that restarted or joined late gets the step it missed (s, 0 = never) [0.0, 60.0]
    resend_s: 2.0
    # end the episode with a named error after holding this long (s, 0 = never) [0.0, 3600.0]
    hold_timeout_s: 60.0
    # rate of joint_states, wrist_wrench, object_poses (Hz) [0.0, 500.0]
    sensor_rate_hz: 20.0
    # rate of the overhead camera image (Hz, 0 = off) [0.0, 30.0]
    camera_rate_hz: 0.0
    # camera image width and height (px) [16, 1024]
    camera_size: 128
    # render the RGB-D camera with every observation (for perception: camera)
    rgbd: false
    # RGB-D image width (px) [16, 1280]
    rgbd_width: 960
    # RGB-D image height (px) [16, 960]
    rgbd_height: 720
    # put the simulator state before each step into StepReport (replay)
    record_sim_state: true
    # command interface: native (ActionSegment to the simulator's controller) or trajectory (JointTrajectory in, joint_states + wrench out, as a real robot behind trajectory_bridge) (one of: native, trajectory)
    interface: "native"
    # interface trajectory: JointTrajectory command topic
    trajectory_topic: "arm_controller/joint_trajectory"
    # interface trajectory: gripper command topic (std_msgs/Float64MultiArray, data[0] = finger position in m, 0 closed .. 0.04 open)
    gripper_topic: "gripper_controller/commands"
    # interface trajectory: how long an episode start waits for a trajectory publisher before it is rejected (s) [0.0, 600.0]
    bridge_wait_s: 30.0
    # configure and activate on start (no lifecycle manager needed)
    autostart: true
