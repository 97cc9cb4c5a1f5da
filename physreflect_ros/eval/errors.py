"""Errors of the evaluation layer."""

from __future__ import annotations


class EvalError(Exception):
    """Root of every error raised by physreflect_ros.eval."""


class EvalConfigError(EvalError):
    """An evaluation was asked for with a bad task, variant, seed list or option."""


class ResumeError(EvalError):
    """An output folder holds episodes of a run with other settings (or other checkpoints)."""


def exit_code(exc: EvalError) -> int:
    """The exit status of a command that failed with `exc`: 2 for bad arguments or a resume with
    other settings, 1 for anything else."""
    return 2 if isinstance(exc, (EvalConfigError, ResumeError)) else 1
