"""Errors of the evaluation layer."""

from __future__ import annotations


class EvalError(Exception):
    """Root of every error raised by physreflect_ros.eval."""


class EvalConfigError(EvalError):
    """An evaluation was asked for with a bad task, variant, seed list or option."""


class ResumeError(EvalError):
    """An output folder holds episodes of a run with other settings (or other checkpoints)."""
