"""Exceptions of the simulator: every error raised by physreflect_ros.sim derives from SimError."""

from __future__ import annotations


class SimError(Exception):
    """Root of all simulator errors."""


class ActionError(SimError, ValueError):
    """An action is malformed (wrong shape, NaN or infinite); out-of-range values are clamped instead."""


class ConfigError(SimError, ValueError):
    """A task name, disturbance level, arm MJCF or other configuration is invalid."""


class StateError(SimError, ValueError):
    """A saved simulator state does not match the environment it is restored into."""
