"""Robot-side layer for real arms: the topic contract, arm kinematics and damped least-squares IK,
and planning an ActionSegment into joint targets. Plain Python + numpy + mujoco, no rclpy: the
trajectory_bridge node is a thin adapter over it, and it is tested without ROS."""
