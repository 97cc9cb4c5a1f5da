"""A local stand-in for VLA policy servers (OpenVLA, OpenVLA-OFT, a generic JSON one) on 127.0.0.1.

ThreadingHTTPServer on an ephemeral port. It decodes every request (json-numpy or plain JSON) and
keeps it in `requests`, and answers according to `mode` (or the next entry of `script`, one per
request): good, error ("error" with HTTP 200, as OpenVLA's deploy.py does), sleep (answer after
`delay_s`), wrong_shape, nan, malformed (truncated JSON), http500, object_dtype (a json-numpy
object array, which must never be unpickled), redirect (307).

`norm_stats` makes the OpenVLA stand-in behave like deploy.py over a checkpoint trained on those
datasets: prismatic's predict_action asserts on a missing unnorm_key (more than one dataset) or
an unknown one, and deploy.py catches it, logs the keys and answers "error" with HTTP 200.
`num_images` does the same for OFT's deploy.py (--num_images_in_input, default 3 there): its
get_vla_action stacks full_image and every key containing "wrist", and a model built for another
count raises; the reply is "error".
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import numpy as np

from physreflect_ros.policies.remote import jsonnumpy

MODES = ("good", "error", "sleep", "wrong_shape", "nan", "malformed", "http500", "object_dtype", "redirect")


def free_port() -> int:
    """A loopback port nothing listens on (bound, then closed)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class FakePolicyServer:
    """One fake server; use as a context manager."""

    def __init__(self, protocol: str = "openvla", *, mode: str = "good", script: Sequence[str] = (),
                 action: Sequence[float] = (0.01, -0.02, 0.005, 0.0, 0.0, 0.1, 1.0), chunk_len: int = 8,
                 delay_s: float = 1.0, encoding: str = "json_numpy",
                 reply: Callable[[Any], Any] | None = None, norm_stats: Sequence[str] = (),
                 num_images: int = 0) -> None:
        self.protocol = protocol
        self.norm_stats = tuple(norm_stats)
        self.num_images = num_images
        self.log: list[str] = []  # what the real server would write to its log
        self.mode = mode
        self.script = list(script)
        self.action = np.asarray(action, dtype=np.float64)
        self.chunk_len = chunk_len
        self.delay_s = delay_s
        self.encoding = encoding
        self.reply = reply
        self.requests: list[Any] = []
        self.paths: list[str] = []
        self._lock = threading.Lock()
        self._server = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.02},
                                        daemon=True)

    @property
    def url(self) -> str:
        """Base URL (http://127.0.0.1:PORT)."""
        return f"http://127.0.0.1:{self._server.server_address[1]}"

    def chunk(self) -> np.ndarray:
        """The good chunk of the OFT protocol: the action with dx growing by 0.001 per row."""
        c = np.repeat(self.action[None], self.chunk_len, axis=0)
        c[:, 0] += 0.001 * np.arange(self.chunk_len)
        return c

    def __enter__(self) -> FakePolicyServer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._server.shutdown()
        self._server.server_close()

    def _next_mode(self) -> str:
        with self._lock:
            return self.script.pop(0) if self.script else self.mode

    def _dump(self, obj: Any) -> bytes:
        if self.encoding == "json_numpy":
            return jsonnumpy.dumps(obj).encode()
        return json.dumps(obj, default=lambda o: o.tolist()).encode()  # allow_nan: NaN goes out as a token

    def _good(self, payload: Any) -> Any:
        if self.reply is not None:
            return self.reply(payload)
        if self.protocol == "oft":
            return list(self.chunk())  # OFT: JSONResponse(list of np arrays)
        return self.action  # OpenVLA: JSONResponse(np array)

    def refuses(self, payload: Any) -> bool:
        """Whether the real deploy script's model call would raise on this request (logged, not sent)."""
        if self.protocol == "openvla" and self.norm_stats:
            key = payload.get("unnorm_key")
            if key is None and len(self.norm_stats) != 1:
                self.log.append("Your model was trained on more than one dataset, please pass a `unnorm_key` from "
                                f"the following options to choose the statistics: {self.norm_stats}")
                return True
            if key is not None and key not in self.norm_stats:
                self.log.append("The `unnorm_key` you chose is not in the set of available dataset statistics, "
                                f"please choose from: {self.norm_stats}")
                return True
        if self.protocol == "oft" and self.num_images:
            # get_vla_action: full_image plus every key with "wrist" in it, into a model built for num_images
            got = int("full_image" in payload) + sum("wrist" in k for k in payload)
            if got != self.num_images:
                self.log.append(f"the vision backbone expects {self.num_images} images, got {got}")
                return True
        return False

    def _bad(self, mode: str) -> Any:
        if mode == "wrong_shape":
            return np.zeros(6) if self.protocol == "openvla" else [np.zeros(6)] * 3
        if mode == "nan":
            a = self.action.copy()
            a[2] = np.nan
            return a if self.protocol == "openvla" else [a] * 3
        return None

    def _handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args: Any) -> None:
                pass

            def _send(self, code: int, body: bytes, headers: dict[str, str] | None = None) -> None:
                try:
                    self.send_response(code)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    for k, v in (headers or {}).items():
                        self.send_header(k, v)
                    self.end_headers()
                    self.wfile.write(body)
                except (BrokenPipeError, ConnectionResetError):  # the client gave up (timeout tests)
                    pass

            def do_POST(self) -> None:
                n = int(self.headers.get("Content-Length", "0"))
                raw = self.rfile.read(n)
                payload = jsonnumpy.loads(raw) if server.encoding == "json_numpy" else json.loads(raw)
                mode = server._next_mode()
                with server._lock:
                    server.requests.append(payload)
                    server.paths.append(self.path)
                if mode == "sleep":
                    time.sleep(server.delay_s)
                    mode = "good"
                if mode == "good" and server.refuses(payload):
                    mode = "error"
                if mode == "good":
                    self._send(200, server._dump(server._good(payload)))
                elif mode == "error":
                    self._send(200, b'"error"')
                elif mode == "malformed":
                    self._send(200, b'{"__numpy__": "AAAA", "dtype": "<f8", "sha')
                elif mode == "http500":
                    self._send(500, b'{"detail": "CUDA out of memory"}')
                elif mode == "object_dtype":
                    self._send(200, json.dumps({"__numpy__": "gASVAAAAAAAAAAA=", "dtype": "|O", "shape": [1]}).encode())
                elif mode == "redirect":
                    self._send(307, b"", {"Location": "http://10.0.0.1:8000/act"})
                else:
                    self._send(200, server._dump(server._bad(mode)))

        return Handler
