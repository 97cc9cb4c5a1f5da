"""A small JSON-over-HTTP client for policy servers: timeouts, bounded retries, a circuit breaker.

stdlib only (urllib). One call = one POST, retried with exponential backoff on failures a second
attempt may cure (connection refused or dropped, timeout, HTTP 5xx or 429), never on a reply that
arrived but is wrong (malformed JSON, "error", wrong shape, NaN): the server answered, and asking
again would only double the latency.

Circuit breaker: after `breaker_failures` failed calls in a row the breaker opens, and for
`breaker_cooldown_s` every call fails at once with a PolicyServerError saying so (the sampler then
publishes nothing and the arm driver holds position) instead of waiting out timeouts on a dead
server. After the cooldown the breaker is half-open: the next call is a single attempt; success
closes the breaker, failure opens it for another cooldown.

Safety: proxies from the environment are ignored (observations would otherwise go to whatever
http_proxy names, off this machine) and redirects are not followed; only http:// and https://
URLs are accepted. Reach a remote GPU host through an SSH tunnel to loopback.

Timeouts: `timeout_s` bounds connecting and each read from the socket, and the whole reply is
abandoned once `timeout_s` has passed since the request was sent, so one attempt takes at most
about 2 x timeout_s; with retries a call takes at most (1 + retries) attempts plus the backoff.
"""

from __future__ import annotations

import http.client
import json
import statistics
import threading
import time
import urllib.error
import urllib.parse
import urllib.request
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.remote import jsonnumpy
from physreflect_ros.policies.remote.errors import JsonNumpyError, PolicyServerError, ReplyError

T = TypeVar("T")
ENCODINGS = ("json", "json_numpy")
CLOSED, OPEN, HALF_OPEN = "closed", "open", "half_open"


@dataclass
class ClientConfig:
    """Where the server is and how hard to try (seconds; counts)."""

    url: str
    timeout_s: float = 2.0
    retries: int = 1  # extra attempts after the first, for retryable failures
    backoff_s: float = 0.1  # wait before retry n is backoff_s * 2**(n-1), capped at backoff_max_s
    backoff_max_s: float = 2.0
    breaker_failures: int = 3  # failed calls in a row that open the breaker
    breaker_cooldown_s: float = 5.0
    max_reply_bytes: int = 32 * 1024 * 1024

    def __post_init__(self) -> None:
        parts = urllib.parse.urlsplit(self.url)
        if parts.scheme not in ("http", "https") or not parts.hostname:
            msg = f"policy server URL must be http://HOST[:PORT][/PATH] or https://..., got {self.url!r}"
            raise PolicyConfigError(msg)
        if parts.username or parts.password:
            msg = f"policy server URL must not carry credentials, got {parts.scheme}://***@{parts.hostname}"
            raise PolicyConfigError(msg)
        self.url = self.url.rstrip("/")
        checks = {
            "timeout_s": 0 < self.timeout_s <= 600, "retries": 0 <= self.retries <= 10,
            "backoff_s": 0 <= self.backoff_s <= 60, "backoff_max_s": 0 <= self.backoff_max_s <= 600,
            "breaker_failures": 1 <= self.breaker_failures <= 1000, "breaker_cooldown_s": self.breaker_cooldown_s >= 0,
            "max_reply_bytes": self.max_reply_bytes >= 1,
        }
        for name, ok in checks.items():
            if not ok:
                msg = f"ClientConfig.{name} is out of range: {getattr(self, name)!r}"
                raise PolicyConfigError(msg)


class CircuitBreaker:
    """Closed -> open after N consecutive failures -> half-open after a cooldown -> closed on success."""

    def __init__(self, failures: int, cooldown_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.failures = failures
        self.cooldown_s = cooldown_s
        self.clock = clock
        self.consecutive = 0
        self.opened_at: float | None = None
        self.last_error = ""

    @property
    def state(self) -> str:
        """closed, open, or half_open (open and the cooldown has passed)."""
        if self.opened_at is None:
            return CLOSED
        return HALF_OPEN if self.clock() - self.opened_at >= self.cooldown_s else OPEN

    def remaining_s(self) -> float:
        """Seconds until an open breaker lets a probe through (0 when not open)."""
        if self.opened_at is None:
            return 0.0
        return max(0.0, self.cooldown_s - (self.clock() - self.opened_at))

    def record_success(self) -> None:
        """Close the breaker."""
        self.consecutive = 0
        self.opened_at = None

    def record_failure(self, error: str) -> None:
        """Count a failed call; open (or re-open, from half-open) when the count reaches the limit."""
        self.consecutive += 1
        self.last_error = error
        if self.opened_at is not None or self.consecutive >= self.failures:
            self.opened_at = self.clock()


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    # returning None makes urllib raise HTTPError with the 3xx status instead of following it
    def redirect_request(self, *args: Any, **kwargs: Any) -> None:
        return None


def _opener() -> urllib.request.OpenerDirector:
    # ProxyHandler({}) replaces the default one that reads http_proxy/https_proxy from the environment
    return urllib.request.build_opener(urllib.request.ProxyHandler({}), _NoRedirect())


class HttpJsonClient:
    """POSTs JSON (or json-numpy) to one server and parses the reply; thread-safe, one call at a time."""

    def __init__(self, config: ClientConfig, *, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], None] = time.sleep) -> None:
        self.config = config
        self.clock = clock
        self.sleep = sleep
        self.breaker = CircuitBreaker(config.breaker_failures, config.breaker_cooldown_s, clock)
        self._opener = _opener()
        self._call_lock = threading.Lock()  # one call at a time, so the breaker sees them in order
        self._stats_lock = threading.Lock()  # short: health() from another thread never waits for a call
        self._latencies: deque[float] = deque(maxlen=100)
        self.last_ms = float("nan")
        self.calls = 0
        self.successes = 0
        self.failed = 0
        self.attempts = 0

    @property
    def url(self) -> str:
        """Base URL of the server."""
        return self.config.url

    @property
    def median_ms(self) -> float:
        """Median round trip of the last 100 successful calls (ms; NaN before the first)."""
        return statistics.median(self._latencies) if self._latencies else float("nan")

    def health(self) -> dict[str, Any]:
        """Counters, latency and breaker state, for the node's diagnostics."""
        with self._stats_lock:
            b = self.breaker
            return {
                "url": self.url, "state": b.state, "calls": self.calls, "successes": self.successes,
                "failures": self.failed, "attempts": self.attempts, "consecutive_failures": b.consecutive,
                "last_ms": self.last_ms, "median_ms": self.median_ms, "last_error": b.last_error,
                "open_for_s": round(b.remaining_s(), 3),
            }

    def post(self, path: str, payload: Any, *, encoding: str = "json_numpy",
             parse: Callable[[Any], T] | None = None) -> T:
        """POST payload to url+path and return parse(decoded reply); PolicyServerError on any failure."""
        if encoding not in ENCODINGS:
            msg = f"encoding must be one of {ENCODINGS}, got {encoding!r}"
            raise PolicyConfigError(msg)
        url = self.url + ("/" + path.lstrip("/") if path else "")
        try:
            body = (jsonnumpy.dumps(payload) if encoding == "json_numpy" else jsonnumpy.dumps_plain(payload)).encode()
        except (TypeError, ValueError) as exc:
            msg = f"policy server {url}: cannot encode the request: {exc}"
            raise PolicyServerError(msg, url=url, kind="bad_request") from None
        with self._call_lock:
            with self._stats_lock:
                self.calls += 1
                state = self.breaker.state
                if state == OPEN:
                    b = self.breaker
                    msg = (f"policy server {url}: circuit breaker open after {b.consecutive} failed calls in a row "
                           f"(last: {b.last_error}); failing fast, next try in {b.remaining_s():.1f} s")
                    self.failed += 1
                    raise PolicyServerError(msg, url=url, kind="circuit_open")
            # half-open: one probe attempt, so a still-dead server costs one timeout, not 1 + retries
            n_attempts = 1 if state == HALF_OPEN else 1 + self.config.retries
            try:
                result, rtt_ms = self._call(url, body, encoding, parse, n_attempts)
            except PolicyServerError as exc:
                with self._stats_lock:
                    self.failed += 1
                    self.breaker.record_failure(str(exc))
                raise
            with self._stats_lock:
                self.successes += 1
                self.breaker.record_success()
                self.last_ms = rtt_ms
                self._latencies.append(rtt_ms)
            return result

    def _call(self, url: str, body: bytes, encoding: str, parse: Callable[[Any], T] | None,
              n_attempts: int) -> tuple[T, float]:
        last: PolicyServerError | None = None
        for attempt in range(n_attempts):
            if attempt:
                self.sleep(min(self.config.backoff_max_s, self.config.backoff_s * 2 ** (attempt - 1)))
            self.attempts += 1
            t0 = self.clock()
            try:
                raw = self._roundtrip(url, body)
            except PolicyServerError as exc:
                last = exc
                if exc.retryable:
                    continue
                raise
            reply = self._decode(url, raw, encoding)
            if parse is None:
                return reply, (self.clock() - t0) * 1e3
            try:
                result = parse(reply)
            except ReplyError as exc:
                msg = f"policy server {url}: {exc}"
                raise PolicyServerError(msg, url=url, kind=exc.kind) from None
            except (ValueError, TypeError, KeyError, IndexError) as exc:  # a reply shape parse did not foresee
                msg = f"policy server {url}: unusable reply: {type(exc).__name__}: {exc}"
                raise PolicyServerError(msg, url=url, kind="bad_reply") from None
            return result, (self.clock() - t0) * 1e3
        if last is None:  # n_attempts >= 1, so a failure was recorded; this keeps the type checker honest
            msg = f"policy server {url}: no attempt was made"
            raise PolicyServerError(msg, url=url, kind="connection")
        tries = f" (after {n_attempts} attempts)" if n_attempts > 1 else ""
        raise PolicyServerError(str(last) + tries, url=url, kind=last.kind, retryable=True)

    def _roundtrip(self, url: str, body: bytes) -> bytes:
        cfg = self.config
        req = urllib.request.Request(url, data=body, method="POST",
                                     headers={"Content-Type": "application/json", "Accept": "application/json"})
        deadline = self.clock() + cfg.timeout_s
        where = f"policy server {url}"
        try:
            with self._opener.open(req, timeout=cfg.timeout_s) as resp:
                chunks: list[bytes] = []
                size = 0
                while True:
                    chunk = resp.read(65536)
                    if not chunk:
                        break
                    size += len(chunk)
                    if size > cfg.max_reply_bytes:
                        msg = f"{where}: reply larger than {cfg.max_reply_bytes} bytes"
                        raise PolicyServerError(msg, url=url, kind="too_large")
                    if self.clock() > deadline:
                        raise TimeoutError
                    chunks.append(chunk)
                return b"".join(chunks)
        except PolicyServerError:
            raise
        except urllib.error.HTTPError as exc:
            code = exc.code
            try:
                snippet = exc.read(200).decode("utf-8", "replace").strip()
            except Exception:  # the body of an error reply is only for the message
                snippet = ""
            if 300 <= code < 400:
                to = exc.headers.get("Location", "?")
                msg = f"{where}: HTTP {code} redirect to {to} (redirects are not followed)"
                raise PolicyServerError(msg, url=url, kind="redirect") from None
            detail = f": {snippet}" if snippet else ""
            msg = f"{where}: HTTP {code} {exc.reason}{detail}"
            raise PolicyServerError(msg, url=url, kind="http_status", retryable=code >= 500 or code == 429) from None
        except urllib.error.URLError as exc:
            reason = exc.reason
            if isinstance(reason, ConnectionRefusedError):
                msg = f"{where}: connection refused (is the server running, and the SSH tunnel up?)"
                raise PolicyServerError(msg, url=url, kind="refused", retryable=True) from None
            if isinstance(reason, TimeoutError):
                msg = f"{where}: timed out after {cfg.timeout_s} s"
                raise PolicyServerError(msg, url=url, kind="timeout", retryable=True) from None
            msg = f"{where}: cannot connect: {reason}"
            raise PolicyServerError(msg, url=url, kind="connection", retryable=True) from None
        except TimeoutError:
            msg = f"{where}: timed out after {cfg.timeout_s} s"
            raise PolicyServerError(msg, url=url, kind="timeout", retryable=True) from None
        except ConnectionRefusedError:
            msg = f"{where}: connection refused (is the server running, and the SSH tunnel up?)"
            raise PolicyServerError(msg, url=url, kind="refused", retryable=True) from None
        except (http.client.HTTPException, OSError) as exc:
            msg = f"{where}: connection dropped: {type(exc).__name__}: {exc}"
            raise PolicyServerError(msg, url=url, kind="connection", retryable=True) from None

    def _decode(self, url: str, raw: bytes, encoding: str) -> Any:
        where = f"policy server {url}"
        try:
            text = raw.decode("utf-8")
            return jsonnumpy.loads(text) if encoding == "json_numpy" else json.loads(text)
        except JsonNumpyError as exc:
            msg = f"{where}: bad json-numpy array in the reply: {exc}"
            raise PolicyServerError(msg, url=url, kind="bad_array") from None
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            head = raw[:80].decode("utf-8", "replace")
            msg = f"{where}: malformed JSON reply ({exc}); it starts {head!r}"
            raise PolicyServerError(msg, url=url, kind="malformed_json") from None
