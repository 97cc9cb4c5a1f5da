"""MCAP recording, reading, repair and bag -> dataset conversion (no rclpy import)."""
