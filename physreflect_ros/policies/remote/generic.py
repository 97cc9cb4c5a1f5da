"""Generic HTTP/JSON policy backend: request and reply mapping set by parameters, for other servers.

Request: a JSON template in which a string value that is exactly "${name}" is replaced by a value:
  ${instruction}  the instruction l (+) g (str)       ${state}        the abstract state (D,) float32
  ${image}        the overhead image (H,W,3) uint8    ${image.NAME}   the image of camera NAME
  ${k} ${horizon} ${temperature} ${seed}           what the sampler asks for (candidates mode)
Arrays are sent as nested lists (encoding "json") or json-numpy objects ("json_numpy"). Only whole
values are replaced (no interpolation inside strings), so a template cannot inject JSON.

Reply: `response_path` is a dot path into the reply ("actions", "result.chunk", "data.0.actions";
"" = the whole reply), and `returns` says what is found there:
  "action"      one 7-D action     -> nominal segment by segment_fill; DeterministicPolicy
  "chunk"       (N,7) actions       -> nominal segment of H (truncate / extend); DeterministicPolicy
  "candidates"  (K,N,7) candidates  -> used as they are (the server samples); PolicyBackend
make_backend wraps the deterministic modes in PerturbedPolicy for the K candidates. The reply's
gripper convention and scales are the same parameters as for OpenVLA.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.policies.base import check_sample_args
from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.remote.actions import as_action, as_candidates, as_chunk, fit_horizon
from physreflect_ros.policies.remote.config import HTTP_RETURNS as RETURNS
from physreflect_ros.policies.remote.errors import ReplyError
from physreflect_ros.policies.remote.http import ENCODINGS
from physreflect_ros.policies.remote.server import ServerPolicy

DEFAULT_TEMPLATE = '{"instruction": "${instruction}", "state": "${state}", "image": "${image}"}'
SCALARS = ("instruction", "state", "k", "horizon", "temperature", "seed")
_PLACEHOLDER = re.compile(r"^\$\{([A-Za-z_][A-Za-z0-9_]*(?:\.[A-Za-z0-9_]+)?)\}$")


@dataclass(frozen=True)
class HttpMapping:
    """How requests are built and replies read (see the module docstring)."""

    request_template: str = ""
    response_path: str = "actions"
    encoding: str = "json"
    returns: str = "chunk"

    def __post_init__(self) -> None:
        if self.encoding not in ENCODINGS:
            msg = f"http_encoding must be one of {ENCODINGS}, got {self.encoding!r}"
            raise PolicyConfigError(msg)
        if self.returns not in RETURNS:
            msg = f"http_returns must be one of {RETURNS}, got {self.returns!r}"
            raise PolicyConfigError(msg)
        self.template()  # fail at start-up, not at the first step

    def template(self) -> Any:
        """The parsed request template; PolicyConfigError for bad JSON or an unknown placeholder."""
        text = self.request_template or DEFAULT_TEMPLATE
        try:
            tree = json.loads(text)
        except json.JSONDecodeError as exc:
            msg = f"http_request_template is not JSON ({exc}): {text[:120]!r}"
            raise PolicyConfigError(msg) from None
        for name in placeholders(tree):
            if name not in SCALARS and name != "image" and not name.startswith("image."):
                msg = (f"http_request_template: unknown placeholder ${{{name}}}; known: "
                       f"{', '.join('${' + s + '}' for s in (*SCALARS, 'image', 'image.NAME'))}")
                raise PolicyConfigError(msg)
        return tree

    def image_keys(self) -> tuple[str, ...]:
        """Camera names the template sends."""
        keys = []
        for name in placeholders(self.template()):
            key = "overhead" if name == "image" else name.split(".", 1)[1] if name.startswith("image.") else None
            if key is not None and key not in keys:
                keys.append(key)
        return tuple(keys)


def placeholders(tree: Any) -> list[str]:
    """Names of the ${...} placeholders in a parsed template, in order."""
    out: list[str] = []
    if isinstance(tree, str):
        m = _PLACEHOLDER.match(tree)
        if m:
            out.append(m.group(1))
    elif isinstance(tree, dict):
        for v in tree.values():
            out += placeholders(v)
    elif isinstance(tree, list):
        for v in tree:
            out += placeholders(v)
    return out


def fill_template(tree: Any, values: Mapping[str, Any]) -> Any:
    """The template with every placeholder string replaced by its value."""
    if isinstance(tree, str):
        m = _PLACEHOLDER.match(tree)
        return values[m.group(1)] if m else tree
    if isinstance(tree, dict):
        return {k: fill_template(v, values) for k, v in tree.items()}
    if isinstance(tree, list):
        return [fill_template(v, values) for v in tree]
    return tree


def at_path(reply: Any, path: str) -> Any:
    """The value at a dot path ("result.chunk", "data.0.actions"); ReplyError naming what is missing."""
    if isinstance(reply, str) and reply.strip().lower() == "error":
        msg = "server answered 'error' (its model call raised; see the server's log)"
        raise ReplyError(msg, kind="error_reply")
    node = reply
    walked: list[str] = []
    for part in [p for p in path.split(".") if p]:
        if isinstance(node, dict) and part in node:
            node = node[part]
        elif isinstance(node, list) and part.lstrip("-").isdigit() and -len(node) <= int(part) < len(node):
            node = node[int(part)]
        else:
            where = ".".join(walked) or "the reply"
            have = f"keys {sorted(node)[:10]}" if isinstance(node, dict) else f"a {type(node).__name__}"
            err = f"; the server said: {str(node['error'])[:200]}" if isinstance(node, dict) and "error" in node else ""
            msg = f"reply has no {path!r} (no {part!r} under {where}, which is {have}){err}"
            raise ReplyError(msg, kind="error_reply" if err else "bad_reply")
        walked.append(part)
    return node


class _GenericBase(ServerPolicy):
    def __init__(self, client: Any, *, http: HttpMapping, **kwargs: Any) -> None:
        super().__init__(client, **kwargs)
        self.http = http
        self._template = http.template()
        self.image_keys = http.image_keys()

    def _values(self, state: np.ndarray, instruction: str, images: Mapping[str, np.ndarray] | None,
                **extra: Any) -> dict[str, Any]:
        values: dict[str, Any] = {"instruction": str(instruction), "state": np.asarray(state, np.float32), **extra}
        for key in self.image_keys:
            values["image" if key == "overhead" else f"image.{key}"] = self.image(images, key)
        return values

    def _post(self, values: Mapping[str, Any], parse: Any) -> Any:
        payload = fill_template(self._template, values)
        return self.client.post(self.path, payload, encoding=self.http.encoding, parse=parse)


class GenericChunkPolicy(_GenericBase):
    """DeterministicPolicy over a configurable HTTP/JSON server that returns one action or one chunk."""

    def act(self, state: np.ndarray, instruction: str, *, horizon: int,
            images: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Nominal segment (H,7) from the server's action or chunk."""
        values = self._values(state, instruction, images, k=1, horizon=int(horizon), temperature=0.0, seed=0)
        path, one = self.http.response_path, self.http.returns == "action"

        def parse(reply: Any) -> np.ndarray:
            value = at_path(reply, path)
            return as_action(value)[None] if one else as_chunk(value)
        parts = [values[k] for k in sorted(values) if k not in ("k", "seed", "temperature")]
        return self.to_segment(self.cached(parts, lambda: self._post(values, parse)), horizon)


class GenericSamplingPolicy(_GenericBase):
    """PolicyBackend over a configurable HTTP/JSON server that samples K candidates itself."""

    def __init__(self, client: Any, *, http: HttpMapping, default_k: int = 16, **kwargs: Any) -> None:
        super().__init__(client, http=http, **kwargs)
        self._default_k = int(default_k)

    @property
    def default_k(self) -> int:
        """Default number of candidates."""
        return self._default_k

    def sample(self, state: np.ndarray, instruction: str, *, k: int, horizon: int, temperature: float = 1.0,
               images: Mapping[str, np.ndarray] | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        """K candidates (K,H,7) as the server sampled them (seed drawn from rng, so attempts differ)."""
        check_sample_args(k, horizon, temperature)
        seed = int((rng if rng is not None else np.random.default_rng()).integers(0, 2**31 - 1))
        values = self._values(state, instruction, images, k=int(k), horizon=int(horizon),
                              temperature=float(temperature), seed=seed)
        path = self.http.response_path

        def parse(reply: Any) -> np.ndarray:
            return as_candidates(at_path(reply, path), int(k))
        cands = self._post(values, parse)
        out = np.empty((k, horizon, 7), dtype=np.float32)
        for i in range(k):
            ours, n = self.mapping.to_ours(cands[i])
            self.clipped += n
            out[i] = fit_horizon(ours, horizon, self.segment_fill)
        return out
