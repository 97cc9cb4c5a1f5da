"""OpenVLA deploy server backend (openvla/openvla vla-scripts/deploy.py): one greedy action per call.

Protocol: POST {url}/act, json-numpy body {"image": (H,W,3) uint8, "instruction": str,
"unnorm_key": str (only when set)}; the reply is the 7-D action as a json-numpy array (the server's
docstring says {"action": ...}, which is accepted too, as is the "encoded" double-encoded string
form). On any failure the server logs a traceback and answers the JSON string "error" with
HTTP 200, which we turn into a PolicyServerError.

Strategy for K candidates (the server decodes greedily, so it is a DeterministicPolicy): one call
per decision step gives the nominal action; the nominal segment of H actions is that action
followed by `segment_fill` ("repeat": held for H steps, a constant-velocity look-ahead for the
feasibility scorer; "still": zero motion after the first step). With execute_steps = 1 (the
default) only the first action is executed and the server is asked again on the next frame, so
the fill only shapes what F predicts. PerturbedPolicy (make_backend does the wrapping) draws the K
candidates around it: Gaussian noise on the deltas, gripper majority vote, candidate 0 = nominal.
A resample at the same step reuses the cached reply (same image and instruction) with new noise.
The abstract state is not sent: OpenVLA sees only the image and the instruction.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from physreflect_ros.policies.remote import jsonnumpy
from physreflect_ros.policies.remote.actions import as_action
from physreflect_ros.policies.remote.errors import JsonNumpyError, ReplyError
from physreflect_ros.policies.remote.server import ServerPolicy


def unwrap_reply(reply: Any, keys: tuple[str, ...]) -> Any:
    """The action part of an OpenVLA-style reply: a double-encoded string is decoded, a dict is
    looked up under `keys`; the string 'error' and unknown shapes are left for the validators."""
    if isinstance(reply, str) and reply.strip().lower() != "error":
        # the server's "encoded" mode answers json_numpy.dumps(action) inside a JSON string
        try:
            reply = jsonnumpy.loads(reply)
        except (json.JSONDecodeError, JsonNumpyError) as exc:
            msg = f"expected an action, got the string {reply[:80]!r} ({exc})"
            raise ReplyError(msg, kind="bad_reply") from None
    if isinstance(reply, dict):
        for k in keys:
            if k in reply:
                return reply[k]
        if "error" in reply:
            msg = f"server answered with an error: {str(reply['error'])[:200]}"
            raise ReplyError(msg, kind="error_reply")
    return reply


# the multi-dataset checkpoints answer "error" unless told which dataset's statistics de-normalize
# the action (prismatic's _check_unnorm_key asserts; deploy.py logs it and replies "error")
UNNORM_EXAMPLES = ("bridge_orig", "fractal20220817_data", "libero_spatial_no_noops")


def unnorm_hint(unnorm_key: str, said: str = "") -> str:
    """What to tell the user when an OpenVLA server answers 'error': most often the unnorm_key."""
    keys = re.findall(r"'([A-Za-z0-9_.\-]+)'", said[said.find("unnorm_key"):]) if "unnorm_key" in said else []
    offered = f"; the server offers: {', '.join(keys[:20])}" if keys else ""
    if not unnorm_key:
        return ("no unnorm_key was sent, and a checkpoint trained on several datasets (openvla/openvla-7b) "
                "refuses to de-normalize without one: set policy_sampler's unnorm_key (--params FILE) to the "
                f"dataset whose action statistics fit this arm, e.g. {' or '.join(UNNORM_EXAMPLES[:2])}{offered} "
                "(the server's log lists its keys after 'please pass a `unnorm_key` from the following options')")
    return (f"check that unnorm_key {unnorm_key!r} is one of the checkpoint's datasets{offered} (the server's log "
            "lists them); otherwise see the server's log for the exception")


def parse_openvla_reply(reply: Any, unnorm_key: str | None = None) -> np.ndarray:
    """(7,) float64 action of an OpenVLA /act reply; ReplyError for 'error', wrong shape or NaN.

    With unnorm_key given (the one sent), an 'error' reply says what most likely caused it."""
    try:
        return as_action(unwrap_reply(reply, ("action", "actions")))
    except ReplyError as exc:
        if unnorm_key is None or exc.kind != "error_reply":
            raise
        said = str(reply.get("error", "")) if isinstance(reply, dict) else ""
        msg = f"{exc}; {unnorm_hint(unnorm_key, said)}"
        raise ReplyError(msg, kind="error_reply") from None


class OpenVLAPolicy(ServerPolicy):
    """DeterministicPolicy over an OpenVLA deploy server (wrap in PerturbedPolicy for K candidates)."""

    def __init__(self, client: Any, *, unnorm_key: str = "", image_key: str = "overhead", **kwargs: Any) -> None:
        super().__init__(client, **kwargs)
        self.unnorm_key = unnorm_key
        self.image_key = image_key
        self.image_keys = (image_key,)

    def act(self, state: np.ndarray, instruction: str, *, horizon: int,
            images: Mapping[str, np.ndarray] | None = None) -> np.ndarray:
        """Nominal segment (H,7): the server's action, then `segment_fill`."""
        img = self.image(images, self.image_key)
        payload: dict[str, Any] = {"image": img, "instruction": str(instruction)}
        if self.unnorm_key:
            payload["unnorm_key"] = self.unnorm_key

        def fetch() -> np.ndarray:
            return self.client.post(self.path, payload, encoding="json_numpy",
                                    parse=lambda r: parse_openvla_reply(r, self.unnorm_key))[None]
        chunk = self.cached([img, instruction, self.unnorm_key], fetch)
        return self.to_segment(chunk, horizon)
