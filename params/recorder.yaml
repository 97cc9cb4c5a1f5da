# Parameters of the recorder node (defaults as declared in physreflect_ros/nodes/recorder.py).
recorder:
  ros__parameters:
    # folder of the bag to create (must not exist); '' = bags/run_<time>
    bag_path: ""
    # topics to record; [''] = every topic of the graph
    topics: [""]
    # more topics to record, each 'name=pkg/msg/Type' or 'name=pkg/msg/Type@qos' (qos: sensor, reliable (the default), latched or command), e.g. a remapped bridge command topic
    extra_topics: [""]
    # of every Image and CameraInfo topic keep the messages whose publication sequence number is 1, 1 + N, 1 + 2N, ... (1 = all); losses are counted against what the stride keeps [1, 10000]
    image_stride: 1
    # close and flush the open chunk at least this often (s): bounds a kill's loss [0.05, 10.0]
    flush_interval_s: 0.5
    # chunk compression (one of: zstd, lz4, none)
    compression: "zstd"
    # configure and activate on start (no lifecycle manager needed)
    autostart: true
