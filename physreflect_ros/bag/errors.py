"""Errors of the bag layer."""

from __future__ import annotations


class BagError(Exception):
    """Root of every error raised by physreflect_ros.bag."""


class MessageDefinitionError(BagError):
    """Our .msg definitions cannot be found or parsed."""


class BagFormatError(BagError):
    """A bag is corrupt, truncated, or not in the expected layout."""
