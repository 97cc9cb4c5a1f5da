"""The method itself (paper Sec. III): pure Python + torch, never imports rclpy."""
