"""Exceptions of physreflect_ros.policies.remote; all derive from policies.errors.PolicyError."""

from __future__ import annotations

from physreflect_ros.policies.errors import PolicyError


class PolicyServerError(PolicyError):
    """A call to a policy server failed; the message names the URL and what went wrong.

    `kind` says which way it failed, for callers and tests that branch on it: refused, timeout,
    connection, http_status, redirect, too_large, malformed_json, bad_array, error_reply, shape,
    nan, bad_reply, circuit_open. `retryable` is true for failures a second attempt may cure
    (transport errors, HTTP 5xx and 429).
    """

    def __init__(self, message: str, *, url: str = "", kind: str = "bad_reply", retryable: bool = False) -> None:
        super().__init__(message)
        self.url = url
        self.kind = kind
        self.retryable = retryable


class JsonNumpyError(PolicyError, ValueError):
    """A json-numpy array object is malformed or of a refused dtype."""


class ReplyError(PolicyError, ValueError):
    """A reply arrived but is not a valid action (shape, NaN, 'error'); the HTTP client adds the URL."""

    def __init__(self, message: str, *, kind: str = "bad_reply") -> None:
        super().__init__(message)
        self.kind = kind
