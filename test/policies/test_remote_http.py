"""The policy-server HTTP client: errors that name the URL, retries, circuit breaker, latency, safety."""

from __future__ import annotations

import time

import numpy as np
import pytest
from fake_policy_server import FakePolicyServer, free_port

from physreflect_ros.policies.errors import PolicyConfigError, PolicyError
from physreflect_ros.policies.remote.errors import PolicyServerError
from physreflect_ros.policies.remote.http import CLOSED, HALF_OPEN, OPEN, ClientConfig, HttpJsonClient
from physreflect_ros.policies.remote.openvla import parse_openvla_reply


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.t += s


def client(url: str, **kw: object) -> HttpJsonClient:
    cfg = {"timeout_s": 2.0, "retries": 0, "backoff_s": 0.0, **kw}
    return HttpJsonClient(ClientConfig(url=url, **cfg))  # type: ignore[arg-type]


def test_good_reply_is_parsed_and_latency_measured() -> None:
    with FakePolicyServer() as srv:
        c = client(srv.url)
        a = c.post("/act", {"image": np.zeros((4, 4, 3), np.uint8), "instruction": "go"}, parse=parse_openvla_reply)
        np.testing.assert_allclose(a, srv.action)
        assert srv.paths == ["/act"]
        assert srv.requests[0]["instruction"] == "go" and srv.requests[0]["image"].dtype == np.uint8
        c.post("/act", {"instruction": "again"}, parse=parse_openvla_reply)
        h = c.health()
        assert h["state"] == CLOSED and h["successes"] == 2 and h["failures"] == 0
        assert 0 < h["last_ms"] < 2000 and 0 < h["median_ms"] < 2000


@pytest.mark.parametrize(("mode", "kind", "needle"), [
    ("error", "error_reply", "answered 'error'"),
    ("wrong_shape", "shape", r"7-D action, got shape \(6,\)"),
    ("nan", "nan", "NaN"),
    ("malformed", "malformed_json", "malformed JSON"),
    ("http500", "http_status", "HTTP 500"),
    ("object_dtype", "bad_array", "refused dtype"),
    ("redirect", "redirect", "redirects are not followed"),
])
def test_bad_replies_raise_naming_the_url_and_the_problem(mode: str, kind: str, needle: str) -> None:
    with FakePolicyServer(mode=mode) as srv:
        c = client(srv.url)
        with pytest.raises(PolicyServerError, match=needle) as info:
            c.post("/act", {"instruction": "x"}, parse=parse_openvla_reply)
        assert info.value.kind == kind
        assert srv.url + "/act" in str(info.value)
        assert isinstance(info.value, PolicyError)
        assert c.health()["failures"] == 1 and c.health()["successes"] == 0


def test_connection_refused_is_named_and_retried() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    clock = FakeClock()
    c = HttpJsonClient(ClientConfig(url=url, retries=2, backoff_s=0.05, breaker_failures=10), clock=time.monotonic,
                       sleep=clock.sleep)
    with pytest.raises(PolicyServerError, match="connection refused") as info:
        c.post("/act", {"instruction": "x"})
    assert info.value.kind == "refused" and "after 3 attempts" in str(info.value) and url in str(info.value)
    assert clock.sleeps == [0.05, 0.1]  # exponential backoff between the three attempts
    assert c.health()["attempts"] == 3


def test_timeout_is_bounded_and_named() -> None:
    with FakePolicyServer(mode="sleep", delay_s=1.5) as srv:
        c = client(srv.url, timeout_s=0.2)
        t0 = time.monotonic()
        with pytest.raises(PolicyServerError, match=r"timed out after 0.2 s") as info:
            c.post("/act", {"instruction": "x"})
        assert time.monotonic() - t0 < 1.0
        assert info.value.kind == "timeout"


def test_http_500_is_retried_then_succeeds() -> None:
    with FakePolicyServer(script=["http500"]) as srv:
        c = client(srv.url, retries=1)
        np.testing.assert_allclose(c.post("/act", {}, parse=parse_openvla_reply), srv.action)
        assert len(srv.requests) == 2 and c.health()["consecutive_failures"] == 0


def test_a_reply_that_arrived_is_not_retried() -> None:
    with FakePolicyServer(mode="nan") as srv:
        c = client(srv.url, retries=3)
        with pytest.raises(PolicyServerError, match="NaN"):
            c.post("/act", {}, parse=parse_openvla_reply)
        assert len(srv.requests) == 1


def test_circuit_breaker_opens_fails_fast_then_half_open_probe_recovers() -> None:
    clock = FakeClock()
    with FakePolicyServer(script=["http500"] * 4) as srv:
        c = HttpJsonClient(ClientConfig(url=srv.url, retries=0, breaker_failures=3, breaker_cooldown_s=5.0),
                           clock=clock, sleep=clock.sleep)
        for _ in range(3):
            with pytest.raises(PolicyServerError, match="HTTP 500"):
                c.post("/act", {}, parse=parse_openvla_reply)
        assert c.breaker.state == OPEN and len(srv.requests) == 3
        # open: fails at once, without a request, and says why and for how long
        with pytest.raises(PolicyServerError, match=r"circuit breaker open after 3 failed calls.*HTTP 500.*5.0 s") as e:
            c.post("/act", {}, parse=parse_openvla_reply)
        assert e.value.kind == "circuit_open" and len(srv.requests) == 3
        clock.t += 5.0
        assert c.breaker.state == HALF_OPEN
        # half-open probe fails (4th scripted 500): open again for another cooldown, one request only
        with pytest.raises(PolicyServerError, match="HTTP 500"):
            c.post("/act", {}, parse=parse_openvla_reply)
        assert c.breaker.state == OPEN and len(srv.requests) == 4
        clock.t += 5.0
        np.testing.assert_allclose(c.post("/act", {}, parse=parse_openvla_reply), srv.action)
        assert c.breaker.state == CLOSED and c.health()["consecutive_failures"] == 0


def test_half_open_probe_is_a_single_attempt() -> None:
    clock = FakeClock()
    url = f"http://127.0.0.1:{free_port()}"
    c = HttpJsonClient(ClientConfig(url=url, retries=3, breaker_failures=1, breaker_cooldown_s=1.0),
                       clock=clock, sleep=clock.sleep)
    with pytest.raises(PolicyServerError, match="after 4 attempts"):
        c.post("/act", {})
    clock.t += 1.0
    before = c.health()["attempts"]
    with pytest.raises(PolicyServerError, match="connection refused"):
        c.post("/act", {})
    assert c.health()["attempts"] == before + 1


def test_environment_proxies_are_ignored(monkeypatch: pytest.MonkeyPatch) -> None:
    # a proxy would receive every observation; the client must talk to the server directly
    dead = f"http://127.0.0.1:{free_port()}"
    for var in ("http_proxy", "HTTP_PROXY", "https_proxy", "all_proxy"):
        monkeypatch.setenv(var, dead)
    monkeypatch.delenv("no_proxy", raising=False)
    monkeypatch.delenv("NO_PROXY", raising=False)
    with FakePolicyServer() as srv:
        np.testing.assert_allclose(client(srv.url).post("/act", {}, parse=parse_openvla_reply), srv.action)


@pytest.mark.parametrize("url", ["file:///etc/passwd", "ftp://127.0.0.1/x", "127.0.0.1:8000", "http://",
                                 "http://user:secret@127.0.0.1:8000"])
def test_only_http_urls_without_credentials_are_accepted(url: str) -> None:
    with pytest.raises(PolicyConfigError, match="URL"):
        ClientConfig(url=url)


@pytest.mark.parametrize(("field", "value"), [("timeout_s", 0.0), ("retries", -1), ("breaker_failures", 0)])
def test_bad_client_settings_name_the_field(field: str, value: float) -> None:
    with pytest.raises(PolicyConfigError, match=field):
        ClientConfig(url="http://127.0.0.1:1", **{field: value})  # type: ignore[arg-type]


def test_oversized_reply_is_refused() -> None:
    with FakePolicyServer(action=np.zeros(7)) as srv:
        c = HttpJsonClient(ClientConfig(url=srv.url, retries=0, max_reply_bytes=16))
        with pytest.raises(PolicyServerError, match="larger than 16 bytes") as info:
            c.post("/act", {})
        assert info.value.kind == "too_large"
