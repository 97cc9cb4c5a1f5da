# Parameters of the recorder node (defaults as declared in physreflect_ros/nodes/recorder.py).
recorder:
  ros__parameters:
    # folder of the bag to create (must not exist); '' = bags/run_<time>
    bag_path: ""
    # topics to record; [''] = every topic of the graph
    topics: [""]
    # close and flush the open chunk at least this often (s): bounds a kill's loss [0.05, 10.0]
    flush_interval_s: 0.5
    # chunk compression (one of: zstd, lz4, none)
    compression: "zstd"
    # configure and activate on start (no lifecycle manager needed)
    autostart: true
