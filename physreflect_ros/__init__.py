"""physreflect_ros: execution-time feasibility filtering and reflection for VLA policies (PhysReflect-VLA)."""

from __future__ import annotations

__version__ = "0.1.0"
