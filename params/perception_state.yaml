# Parameters of the perception_state node (defaults as declared in physreflect_ros/nodes/perception_state.py).
perception_state:
  ros__parameters:
    # observations kept for P (velocity needs two) [2, 64]
    history: 4
