rosbag2_bagfile_information:
  compression_format: ''
  compression_mode: ''
  custom_data:
    physreflect.recorder_errors: '0'
    physreflect.topic_counts: '{"/joint_states": {"lost": 0, "published": 33, "written":
      33}, "/object_poses": {"lost": 0, "published": 33, "written": 33}, "/physreflect/action_segment":
      {"lost": 0, "published": 60, "written": 60}, "/physreflect/candidates": {"lost":
      0, "published": 73, "written": 73}, "/physreflect/energy": {"lost": 0, "published":
      73, "written": 73}, "/physreflect/episode_command": {"lost": 0, "published":
      1, "written": 1}, "/physreflect/episode_status": {"lost": 0, "published": 6,
      "written": 6}, "/physreflect/guidance": {"lost": 0, "published": 48, "written":
      48}, "/physreflect/observation": {"lost": 0, "published": 61, "written": 61},
      "/physreflect/resample_request": {"lost": 0, "published": 13, "written": 13},
      "/physreflect/state": {"lost": 0, "published": 61, "written": 61}, "/physreflect/step_report":
      {"lost": 0, "published": 60, "written": 60}, "/physreflect/transition": {"lost":
      0, "published": 60, "written": 60}, "/wrist_wrench": {"lost": 0, "published":
      33, "written": 33}}'
  duration:
    nanoseconds: 5680868386
  files:
  - duration:
      nanoseconds: 5680868386
    message_count: 615
    path: reference_0.mcap
    starting_time:
      nanoseconds_since_epoch: 1797230806916979964
  message_count: 615
  relative_file_paths:
  - reference_0.mcap
  ros_distro: jazzy
  starting_time:
    nanoseconds_since_epoch: 1797230806916979964
  storage_identifier: mcap
  topics_with_message_count:
  - message_count: 33
    topic_metadata:
      name: /joint_states
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: sensor_msgs/msg/JointState
      type_description_hash: 
        RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e
  - message_count: 33
    topic_metadata:
      name: /wrist_wrench
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: geometry_msgs/msg/WrenchStamped
      type_description_hash: 
        RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77
  - message_count: 33
    topic_metadata:
      name: /object_poses
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: best_effort
      serialization_format: cdr
      type: geometry_msgs/msg/PoseArray
      type_description_hash: 
        RIHS01_af0cc36d190e104d546d168d6b39df04fa4b4ccecf59cb4c9ed328d3d5004aa0
  - message_count: 61
    topic_metadata:
      name: /physreflect/observation
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/ArmObservation
      type_description_hash: 
        RIHS01_5dd78a2d37f88b1cb6d5eb20220c9471dde2da1bc24ea2263d7f4a0626ad773e
  - message_count: 61
    topic_metadata:
      name: /physreflect/state
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/AbstractState
      type_description_hash: 
        RIHS01_7b46dcff78eef51ca80ed806ec96341a678e39270f467f1c8d4936bc029efd5f
  - message_count: 73
    topic_metadata:
      name: /physreflect/candidates
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/CandidateSet
      type_description_hash: 
        RIHS01_ce298c0f52ba4934016c6634c5e3321d03967d4534a987a6ce08024c812879cd
  - message_count: 73
    topic_metadata:
      name: /physreflect/energy
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/EnergyReport
      type_description_hash: 
        RIHS01_6c04c3649f81f7452db40dbe67ddf6916ea89d923417b2a47bd345a8b10b4dc5
  - message_count: 13
    topic_metadata:
      name: /physreflect/resample_request
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/ResampleRequest
      type_description_hash: 
        RIHS01_c465be65cb6e65aa93a7ccac08a8b854588429c7e4b64b42e728bf2c4b425cdc
  - message_count: 60
    topic_metadata:
      name: /physreflect/action_segment
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/ActionSegment
      type_description_hash: 
        RIHS01_9870a0d84aa012fca95b62f2f6b5fcaa023d2bff68c99d357e6719fb9e45e075
  - message_count: 60
    topic_metadata:
      name: /physreflect/step_report
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/StepReport
      type_description_hash: 
        RIHS01_f7f5bd8a8a71cc9c031baf40dad5564b8e3b06f52ecd16c444ac954e4af1abe3
  - message_count: 60
    topic_metadata:
      name: /physreflect/transition
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/Transition
      type_description_hash: 
        RIHS01_5674dc150497cf41f7bed92869a041b43d8841fb85d25102de36a2e3de48e900
  - message_count: 48
    topic_metadata:
      name: /physreflect/guidance
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/Guidance
      type_description_hash: 
        RIHS01_135af6cab6ff50596aafeb8c19acc633ae4c623ea42a5e2982f27b5f82577e0c
  - message_count: 6
    topic_metadata:
      name: /physreflect/episode_status
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: transient_local
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/EpisodeStatus
      type_description_hash: 
        RIHS01_77d080329d750a56ee1cf704b46dbf6d8f28747a4fd566e09954befa6fba6383
  - message_count: 1
    topic_metadata:
      name: /physreflect/episode_command
      offered_qos_profiles:
      - avoid_ros_namespace_conventions: false
        deadline:
          nsec: 854775807
          sec: 9223372036
        depth: 10
        durability: volatile
        history: keep_last
        lifespan:
          nsec: 854775807
          sec: 9223372036
        liveliness: automatic
        liveliness_lease_duration:
          nsec: 854775807
          sec: 9223372036
        reliability: reliable
      serialization_format: cdr
      type: physreflect_msgs/msg/EpisodeCommand
      type_description_hash: 
        RIHS01_b444d1f3c087121c469aa6e22aaa1cbba551e8fabd0967b904baf609fbc9203c
  version: 9
