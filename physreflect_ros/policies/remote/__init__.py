"""Policy backends served over HTTP (OpenVLA, OpenVLA-OFT, a configurable generic server); no rclpy.

Every reply is validated (shape, finite) before it becomes an action; a bad reply raises
PolicyServerError, so nothing reaches the arm (the sampler publishes no candidates and the arm
driver's watchdog holds position). See the README section "Real VLA policy servers".
"""

from __future__ import annotations

from physreflect_ros.policies.remote.config import BACKENDS, REMOTE_BACKENDS, RemoteConfig
from physreflect_ros.policies.remote.errors import JsonNumpyError, PolicyServerError
from physreflect_ros.policies.remote.factory import RemotePolicy, make_backend

__all__ = ["BACKENDS", "REMOTE_BACKENDS", "JsonNumpyError", "PolicyServerError", "RemoteConfig", "RemotePolicy",
           "make_backend"]
