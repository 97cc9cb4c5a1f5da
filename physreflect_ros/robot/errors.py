"""Errors of the robot-side layer (kinematics, segment planning); one root exception."""

from __future__ import annotations


class RobotError(Exception):
    """Root of the robot-side errors."""


class KinematicsError(RobotError):
    """The arm model cannot be used (missing file, broken naming contract, bad configuration)."""


class SegmentError(RobotError):
    """An action segment or a trajectory cannot be planned (wrong shape, non-finite values)."""
