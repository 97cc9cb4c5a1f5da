"""Teachers: physics rules on hand-made diagnostics; the LLM teacher against a local chat-completions server."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from physreflect_ros.core.guidance import TOKENS
from physreflect_ros.core.teachers import (
    FailureContext,
    LLMConfig,
    LLMTeacher,
    PhysicsTeacher,
    TeacherError,
    parse_reply,
)
from physreflect_ros.sim.perception import STATE_SPEC


def _ctx(diag: dict[str, float], held: bool = False, image: bytes | None = None) -> FailureContext:
    s = np.zeros(STATE_SPEC.dim, dtype=np.float32)
    if held:
        s[STATE_SPEC.block("grasp")] = 1.0
    return FailureContext(s, np.zeros((1, 7), np.float32), np.ones(STATE_SPEC.dim, np.float32), "open the drawer",
                          diag, image)


@pytest.mark.parametrize(("diag", "held", "token"), [
    ({"grasped": 1.0, "slip_speed": 0.2}, True, "regrasp"),
    ({"grasped": 0.0, "slip_speed": 0.0}, True, "regrasp"),
    ({"max_seat_force": 180.0}, False, "reduce_force"),
    ({"contact_force_total": 100.0, "pad_force": 10.0}, False, "reduce_force"),
    ({"max_penetration": 0.008}, False, "adjust_height"),
    ({"clutter_max_displacement": 0.05}, False, "slow_down"),
    ({"misalignment": 0.03, "contact_force_total": 20.0, "pad_force": 15.0}, False, "realign"),
    ({"misalignment": 0.03}, False, "adjust_magnitude"),  # far from the target without contact: just moving
    ({"tilt": 0.5}, False, "modify_approach"),
    ({"contact_force_total": 5.0, "pad_force": 5.0}, False, "adjust_magnitude"),
])
def test_physics_teacher_rules(diag: dict[str, float], held: bool, token: str) -> None:
    label = PhysicsTeacher(STATE_SPEC).label(_ctx(diag, held))
    assert label.token == token and label.source == "physics_teacher"


class _Server:
    """A chat-completions endpoint on 127.0.0.1 whose next replies the test scripts."""

    def __init__(self) -> None:
        self.replies: list[tuple[str, object]] = []
        self.requests: list[dict] = []
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: object) -> None:
                pass

            def do_POST(self) -> None:
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                server.requests.append({"path": self.path, "body": body, "auth": self.headers.get("Authorization")})
                kind, value = server.replies.pop(0) if server.replies else ("content", "slow_down")
                if kind == "sleep":
                    time.sleep(float(value))  # type: ignore[arg-type]
                    kind, value = "content", "slow_down"
                if kind == "status":
                    self.send_response(int(value))  # type: ignore[call-overload]
                    self.end_headers()
                    return
                if kind == "raw":
                    data = str(value).encode()
                else:
                    msg = {"role": "assistant", "content": value}
                    if kind == "refusal":
                        msg = {"role": "assistant", "content": None, "refusal": value}
                    data = json.dumps({"choices": [{"message": msg}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def server() -> Iterator[_Server]:
    s = _Server()
    yield s
    s.close()


def _teacher(server: _Server, **kw: object) -> LLMTeacher:
    cfg = LLMConfig(base_url=server.url, model="test-model", api_key="k", timeout_s=1.0, retries=1,
                    backoff_s=0.01, **kw)  # type: ignore[arg-type]
    return LLMTeacher(cfg, STATE_SPEC)


def test_good_reply_and_the_request_it_answers(server: _Server) -> None:
    server.replies = [("content", '{"token": "reduce_force", "confidence": 0.8}')]
    label = _teacher(server).label(_ctx({"seat_force": 10.0}, image=b"\x89PNG fake"))
    assert (label.token, label.confidence, label.source) == ("reduce_force", 0.8, "llm_teacher")
    req = server.requests[0]
    assert req["path"] == "/v1/chat/completions" and req["auth"] == "Bearer k"
    assert req["body"]["model"] == "test-model"
    user = req["body"]["messages"][1]["content"]
    assert user[1]["type"] == "image_url" and user[1]["image_url"]["url"].startswith("data:image/png;base64,")


@pytest.mark.parametrize("reply", [
    ("content", '{"token": "fly_away", "confidence": 0.9}'),  # outside the vocabulary
    ("content", '{"token": "slow_down", "confidence": 7}'),  # confidence out of range
    ("content", "I think you should maybe slow_down or regrasp"),  # two tokens, prose
    ("content", "{not json"),
    ("raw", "<html>gateway</html>"),
    ("raw", '{"choices": []}'),
    ("refusal", "I can't help with that."),
    ("status", 500),
])
def test_bad_replies_never_become_tokens(server: _Server, reply: tuple[str, object]) -> None:
    server.replies = [reply, reply]  # the retry sees the same fault
    with pytest.raises(TeacherError):
        _teacher(server).label(_ctx({}))
    assert len(server.requests) == 2  # first try + one retry


def test_client_error_is_not_retried(server: _Server) -> None:
    server.replies = [("status", 401)]
    with pytest.raises(TeacherError, match="HTTP 401"):
        _teacher(server).label(_ctx({}))
    assert len(server.requests) == 1


def test_timeout_then_recovery(server: _Server) -> None:
    server.replies = [("sleep", 2.0), ("content", "regrasp")]
    label = _teacher(server).label(_ctx({}))
    assert label.token == "regrasp"


def test_unreachable_endpoint_is_a_clear_error() -> None:
    cfg = LLMConfig(base_url="http://127.0.0.1:9/v1", model="m", timeout_s=0.5, retries=0)
    with pytest.raises(TeacherError, match="cannot reach"):
        LLMTeacher(cfg, STATE_SPEC).label(_ctx({}))


def test_parse_reply_accepts_only_vocabulary() -> None:
    assert parse_reply("```json\n{\"token\": \"realign\", \"confidence\": 0.4}\n```") == ("realign", 0.4)
    assert parse_reply("slow_down") == ("slow_down", 0.5)
    for token in TOKENS:
        assert parse_reply(json.dumps({"token": token}))[0] == token
    with pytest.raises(TeacherError):
        parse_reply("")


def test_config_is_validated() -> None:
    with pytest.raises(TeacherError, match="base_url"):
        LLMConfig(base_url="ftp://x", model="m")
    with pytest.raises(TeacherError, match="model"):
        LLMConfig(base_url="http://127.0.0.1:1", model="")
