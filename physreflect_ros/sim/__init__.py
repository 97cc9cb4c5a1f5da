"""MuJoCo 7-DoF arm and the paper's five long-horizon tasks (pure Python + mujoco, no rclpy).

Public API: make_env, Env, StepResult, Obs, perceive, STATE_SPEC, DisturbanceConfig, make_expert, TASKS.
"""

from __future__ import annotations

from physreflect_ros.sim.disturbances import LEVELS, DisturbanceConfig
from physreflect_ros.sim.env import Env, Expert, StepResult, make_env, make_expert, run_episode
from physreflect_ros.sim.errors import ActionError, ConfigError, SimError, StateError
from physreflect_ros.sim.perception import STATE_SPEC, Obs, perceive
from physreflect_ros.sim.tasks import TASKS

__all__ = [
    "LEVELS",
    "STATE_SPEC",
    "TASKS",
    "ActionError",
    "ConfigError",
    "DisturbanceConfig",
    "Env",
    "Expert",
    "Obs",
    "SimError",
    "StateError",
    "StepResult",
    "make_env",
    "make_expert",
    "perceive",
    "run_episode",
]
