"""Exceptions of physreflect_ros.policies; every error raised here derives from PolicyError."""

from __future__ import annotations


class PolicyError(Exception):
    """Root of every error raised by physreflect_ros.policies."""


class PolicyConfigError(PolicyError, ValueError):
    """A policy configuration value is out of range or of the wrong kind."""


class PolicyInputError(PolicyError, ValueError):
    """A state, instruction or sampling argument arrived with the wrong shape or value."""
