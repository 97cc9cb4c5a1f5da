# Parameters of the perception_state node (defaults as declared in physreflect_ros/nodes/perception_state.py).
perception_state:
  ros__parameters:
    # observations kept for P (velocity needs two) [2, 64]
    history: 4
    # where the objects come from: privileged (the observation's) or camera (RGB-D + ArUco tags) (one of: privileged, camera)
    perception: "privileged"
    # camera: colour image topic (rgb8 or bgr8, rectified)
    rgb_topic: "camera/overhead/color/image_raw"
    # camera: depth image topic aligned to colour (32FC1 m or 16UC1 mm)
    depth_topic: "camera/overhead/aligned_depth_to_color/image_raw"
    # camera: CameraInfo of the colour image
    camera_info_topic: "camera/overhead/color/camera_info"
    # camera: latched PoseStamped of the optical frame in the base frame, read when camera_pose is [0.0]
    camera_pose_topic: "camera/overhead/pose"
    # camera: optical frame in the base frame, [x, y, z, qw, qx, qy, qz] (m); [0.0] = from camera_pose_topic
    camera_pose: [0.0]
    # camera: latched tag map (JSON, arm_driver's in simulation)
    tag_map_topic: "camera/overhead/tag_map"
    # camera: YAML tag map of a robot cell (docs/camera.md); '' = from tag_map_topic
    tag_map_file: ""
    # camera: subscription QoS, sensor (best effort, matches any camera driver) or reliable (every frame, as the simulated graph publishes them) (one of: sensor, reliable)
    camera_qos: "sensor"
    # camera: how long an observation waits for its frame before it is refused (s) [0.05, 60.0]
    frame_wait_s: 2.0
    # camera: an object nobody carries, unseen for longer, is lost (s) [0.0, 60.0]
    occluded_max_s: 30.0
    # camera: a held object unseen for longer is lost (s) [0.0, 600.0]
    held_max_s: 10.0
