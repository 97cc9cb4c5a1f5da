"""Policy backends that propose candidate action segments (the VLA Phi_phi of the paper); no rclpy."""

from __future__ import annotations

from physreflect_ros.policies.base import DeterministicPolicy, PolicyBackend
from physreflect_ros.policies.errors import PolicyError

__all__ = ["DeterministicPolicy", "PolicyBackend", "PolicyError"]
