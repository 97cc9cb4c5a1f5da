"""Exceptions of physreflect_ros.core; every error raised here derives from CoreError."""

from __future__ import annotations


class CoreError(Exception):
    """Root of every error raised by physreflect_ros.core."""


class ConfigError(CoreError, ValueError):
    """A configuration value is out of range or of the wrong kind."""


class ShapeError(CoreError, ValueError):
    """An array or tensor arrived with a shape other than the one expected."""


class DatasetError(CoreError, ValueError):
    """A transition dataset is inconsistent (lengths, ids, dtypes)."""


class CheckpointError(CoreError):
    """A checkpoint file is missing, malformed or incompatible with the caller."""


class SelectionError(CoreError):
    """Candidate selection received an unusable sampler output or configuration."""
