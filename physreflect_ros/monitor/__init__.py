"""Live monitoring of a running graph: rclpy-free aggregation (aggregate), the subscriber node (node),
the terminal dashboard (dashboard) and the Foxglove WebSocket bridge (foxglove_bridge)."""
