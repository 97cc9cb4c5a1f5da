"""RemoteConfig: every knob of the server backends, named as the policy_sampler parameters are.

Defaults here are the defaults of nodes/policy_sampler.py and params/policy_sampler.yaml
(test_remote_factory checks that they agree). Importing this module is cheap (no torch, no
rclpy), so the node can take its choices from here.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.remote.actions import GRIPPER_CONVENTIONS, SEGMENT_FILLS
from physreflect_ros.policies.remote.http import ENCODINGS as HTTP_ENCODINGS

BACKENDS = ("builtin", "openvla", "openvla_oft", "http")
REMOTE_BACKENDS = BACKENDS[1:]
WRIST_SOURCES = ("overhead", "wrist", "none")
HTTP_RETURNS = ("action", "chunk", "candidates")


@dataclass
class RemoteConfig:
    """Server URL, robustness, conversion and perturbation settings of a remote policy backend."""

    policy_url: str = "http://127.0.0.1:8000"
    policy_timeout_s: float = 2.0
    policy_retries: int = 1
    policy_backoff_s: float = 0.1
    breaker_failures: int = 3
    breaker_cooldown_s: float = 5.0
    unnorm_key: str = ""
    image_size: int = 256
    action_scale_pos: float = 1.0
    action_scale_rot: float = 1.0
    gripper_convention: str = "openvla"
    segment_fill: str = "repeat"
    perturb_sigma_m: float = 0.005
    perturb_sigma_rad: float = 0.03
    perturb_sigma_gripper: float = 0.2
    proprio_blocks: str = "ee_pos,ee_axisangle,gripper"
    oft_wrist_source: str = "overhead"
    http_path: str = "/act"
    http_request_template: str = ""
    http_response_path: str = "actions"
    http_encoding: str = "json"
    http_returns: str = "chunk"
    k: int = 16
    horizon: int = 8

    def __post_init__(self) -> None:
        choices = {
            "gripper_convention": GRIPPER_CONVENTIONS, "segment_fill": SEGMENT_FILLS,
            "oft_wrist_source": WRIST_SOURCES, "http_encoding": HTTP_ENCODINGS, "http_returns": HTTP_RETURNS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                msg = f"{name} must be one of {list(allowed)}, got {getattr(self, name)!r}"
                raise PolicyConfigError(msg)
        positive = ("policy_timeout_s", "action_scale_pos", "action_scale_rot")
        non_negative = ("policy_backoff_s", "breaker_cooldown_s", "perturb_sigma_m", "perturb_sigma_rad",
                        "perturb_sigma_gripper")
        for name in positive + non_negative:
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0 or (name in positive and v == 0):
                msg = f"{name} must be finite and {'> 0' if name in positive else '>= 0'}, got {v!r}"
                raise PolicyConfigError(msg)
        ints = {"policy_retries": (0, 10), "breaker_failures": (1, 1000), "image_size": (16, 1024),
                "k": (1, 1024), "horizon": (1, 64)}
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if int(v) != v or not lo <= v <= hi:
                msg = f"{name} must be an integer in [{lo}, {hi}], got {v!r}"
                raise PolicyConfigError(msg)

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> RemoteConfig:
        """The config of the fields present in a node's parameter dict (others keep their defaults)."""
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in params.items() if k in names})
