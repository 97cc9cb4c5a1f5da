"""Teachers that label a failure context with a guidance token g (paper Sec. III-C, D_ref).

PhysicsTeacher reads the simulator's privileged diagnostics of the failing step (contact forces,
penetration, slip, task misalignment) and applies documented rules, in this order:

  slip_speed > 0.05 m/s while grasped, or a grasp that was held (s_t grasp flag) and is gone  -> regrasp
  max_seat_force / seat_force > 120 N, or non-pad contact force > 60 N                         -> reduce_force
  max_penetration > 4 mm                                                                        -> adjust_height
  clutter_max_displacement > 2 cm or knocked                                                    -> slow_down
  misalignment > 1 cm while in contact (pads or body > 5 N): pushing off-axis                    -> realign
  tilt > 0.2 rad                                                                                -> modify_approach
  otherwise, the hand moved unlike predicted                                                    -> adjust_magnitude

LLMTeacher asks an OpenAI-compatible chat-completions endpoint (base URL, model and key from its
config or the environment), with timeouts, bounded retries and strict parsing: the reply must name
exactly one vocabulary token (JSON {"token": ..., "confidence": ...} or the bare token); anything
else is a TeacherError, never a token outside the vocabulary. The overhead image is attached as a
data URL when `send_images` is set and an image is given. It is optional: nothing else needs it.
"""

from __future__ import annotations

import base64
import json
import os
import re
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from physreflect_ros.core.errors import CoreError
from physreflect_ros.core.guidance import TOKENS, VOCABULARY
from physreflect_ros.core.state_spec import StateSpec


class TeacherError(CoreError):
    """A teacher could not produce a valid guidance token; the message says why."""


@dataclass(frozen=True)
class FailureContext:
    """(s_t, a_fail, delta_t, l) plus what the simulator knew about the step."""

    s_t: np.ndarray
    a_fail: np.ndarray
    delta: np.ndarray
    instruction: str
    diagnostics: Mapping[str, float]
    image_png: bytes | None = None


@dataclass(frozen=True)
class Label:
    """A teacher's answer."""

    token: str
    confidence: float
    source: str
    reason: str = ""


class Teacher(Protocol):
    """Labels a failure context with a vocabulary token."""

    def label(self, ctx: FailureContext) -> Label: ...


class PhysicsTeacher:
    """Rules over privileged diagnostics (module docstring)."""

    def __init__(self, spec: StateSpec) -> None:
        self.spec = spec

    def label(self, ctx: FailureContext) -> Label:
        """The token the diagnostics call for."""
        d = {k: float(v) for k, v in ctx.diagnostics.items()}
        held_before = "grasp" in self.spec.blocks and float(ctx.s_t[self.spec.block("grasp")][0]) > 0.5
        grasped = d.get("grasped", 0.0) > 0.5
        if (grasped and d.get("slip_speed", 0.0) > 0.05) or (held_before and "grasped" in d and not grasped):
            return Label("regrasp", 0.9, "physics_teacher", "the held object slipped or was lost")
        seat = max(d.get("max_seat_force", 0.0), d.get("seat_force", 0.0))
        other_force = d.get("contact_force_total", 0.0) - d.get("pad_force", 0.0)
        if seat > 120.0 or other_force > 60.0:
            return Label("reduce_force", 0.85, "physics_teacher", f"contact force {max(seat, other_force):.0f} N")
        if d.get("max_penetration", 0.0) > 0.004:
            return Label("adjust_height", 0.8, "physics_teacher", f"penetration {d['max_penetration'] * 1e3:.1f} mm")
        if d.get("clutter_max_displacement", 0.0) > 0.02 or d.get("knocked", 0.0) > 0.5:
            return Label("slow_down", 0.8, "physics_teacher", "other objects were disturbed")
        in_contact = d.get("contact_force_total", 0.0) > 5.0
        if d.get("misalignment", 0.0) > 0.01 and in_contact:
            return Label("realign", 0.75, "physics_teacher", f"misaligned by {d['misalignment'] * 1e2:.1f} cm")
        if d.get("tilt", 0.0) > 0.2:
            return Label("modify_approach", 0.7, "physics_teacher", f"object tilted {d['tilt']:.2f} rad")
        return Label("adjust_magnitude", 0.5, "physics_teacher", "no contact anomaly: the motion itself was off")


@dataclass
class LLMConfig:
    """Endpoint settings; values left empty come from PHYSREFLECT_LLM_* / OPENAI_* environment variables."""

    base_url: str = ""
    model: str = ""
    api_key: str = ""
    timeout_s: float = 20.0
    retries: int = 2
    backoff_s: float = 0.5
    send_images: bool = True
    temperature: float = 0.0

    def __post_init__(self) -> None:
        self.base_url = (self.base_url or os.environ.get("PHYSREFLECT_LLM_BASE_URL")
                         or os.environ.get("OPENAI_BASE_URL", "")).rstrip("/")
        self.model = self.model or os.environ.get("PHYSREFLECT_LLM_MODEL", "")
        self.api_key = self.api_key or os.environ.get("PHYSREFLECT_LLM_API_KEY") or os.environ.get("OPENAI_API_KEY", "")
        if not self.base_url.startswith(("http://", "https://")):
            msg = f"LLMConfig.base_url must be an http(s) URL, got {self.base_url!r}"
            raise TeacherError(msg)
        if not self.model:
            msg = "LLMConfig.model is empty (set it or PHYSREFLECT_LLM_MODEL)"
            raise TeacherError(msg)
        if self.timeout_s <= 0 or self.retries < 0:
            msg = f"LLMConfig timeout_s must be > 0 and retries >= 0, got {self.timeout_s} and {self.retries}"
            raise TeacherError(msg)


SYSTEM_PROMPT = (
    "You are a robot manipulation teacher. A feasibility model predicted the next state of a 7-DoF arm, "
    "and the observed state disagreed. Choose the ONE corrective guidance token that best fixes the "
    "failure. Answer with JSON only: {\"token\": <token>, \"confidence\": <0..1>}. Tokens: "
    + "; ".join(f"{g.token} = {g.text}" for g in VOCABULARY)
)


def parse_reply(text: str) -> tuple[str, float]:
    """Strictly parse a reply into (token, confidence); raise TeacherError for anything else."""
    body = text.strip()
    fenced = re.fullmatch(r"```(?:json)?\s*(.*?)\s*```", body, re.S)
    if fenced:
        body = fenced.group(1)
    if body.startswith("{"):
        try:
            obj = json.loads(body)
        except json.JSONDecodeError as exc:
            msg = f"reply is not valid JSON: {exc}: {text[:120]!r}"
            raise TeacherError(msg) from None
        token = obj.get("token") if isinstance(obj, dict) else None
        conf = obj.get("confidence", 0.5) if isinstance(obj, dict) else 0.5
        if not isinstance(token, str) or token not in TOKENS:
            msg = f"reply names no vocabulary token: {token!r} (vocabulary: {list(TOKENS)})"
            raise TeacherError(msg)
        if not isinstance(conf, int | float) or not 0.0 <= float(conf) <= 1.0:
            msg = f"reply confidence must be a number in [0, 1], got {conf!r}"
            raise TeacherError(msg)
        return token, float(conf)
    words = [w for w in re.findall(r"[a-z_]+", body.lower()) if w in TOKENS]
    if len(set(words)) == 1 and len(body) <= 64:
        return words[0], 0.5
    msg = f"reply is neither JSON nor a single vocabulary token: {text[:120]!r}"
    raise TeacherError(msg)


class LLMTeacher:
    """Guidance labels from an OpenAI-compatible chat-completions endpoint."""

    def __init__(self, config: LLMConfig, spec: StateSpec) -> None:
        self.config = config
        self.spec = spec

    def _messages(self, ctx: FailureContext) -> list[dict[str, Any]]:
        blocks = {name: float(np.linalg.norm(ctx.delta[self.spec.block(name)])) for name in self.spec.blocks}
        worst = sorted(blocks.items(), key=lambda kv: -kv[1])[:4]
        action = np.round(ctx.a_fail.reshape(-1)[:7], 4).tolist()
        text = (
            f"Instruction: {ctx.instruction}\n"
            f"Executed action (dx dy dz m, droll dpitch dyaw rad, gripper): {action}\n"
            f"Largest prediction errors by state block: {', '.join(f'{k}={v:.3f}' for k, v in worst)}\n"
            f"Simulator diagnostics: {json.dumps({k: round(float(v), 4) for k, v in ctx.diagnostics.items()})}"
        )
        content: list[dict[str, Any]] | str = text
        if self.config.send_images and ctx.image_png:
            url = "data:image/png;base64," + base64.b64encode(ctx.image_png).decode()
            content = [{"type": "text", "text": text}, {"type": "image_url", "image_url": {"url": url}}]
        return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": content}]

    def label(self, ctx: FailureContext) -> Label:
        """Ask the endpoint; retry transient failures; refuse anything outside the vocabulary."""
        cfg = self.config
        payload = json.dumps({"model": cfg.model, "messages": self._messages(ctx), "temperature": cfg.temperature})
        headers = {"Content-Type": "application/json"}
        if cfg.api_key:
            headers["Authorization"] = f"Bearer {cfg.api_key}"
        last = ""
        for attempt in range(cfg.retries + 1):
            if attempt:
                time.sleep(cfg.backoff_s * attempt)
            req = urllib.request.Request(f"{cfg.base_url}/chat/completions", data=payload.encode(),
                                         headers=headers, method="POST")
            try:
                with urllib.request.urlopen(req, timeout=cfg.timeout_s) as resp:
                    body = json.loads(resp.read().decode())
            except urllib.error.HTTPError as exc:
                last = f"HTTP {exc.code} from {cfg.base_url}"
                if exc.code < 500 and exc.code != 429:
                    break  # a client error will not go away by asking again
                continue
            except (urllib.error.URLError, TimeoutError, OSError) as exc:
                last = f"cannot reach {cfg.base_url}: {exc}"
                continue
            except json.JSONDecodeError:
                last = "the endpoint answered with something that is not JSON"
                continue
            try:
                choice = body["choices"][0]["message"]
                content = choice.get("content")
                if choice.get("refusal") or not isinstance(content, str) or not content.strip():
                    msg = f"the model refused or answered nothing: {choice.get('refusal') or content!r}"
                    raise TeacherError(msg)
                token, conf = parse_reply(content)
            except (KeyError, IndexError, TypeError) as exc:
                last = f"malformed chat-completions response ({exc!r})"
                continue
            except TeacherError as exc:
                last = str(exc)
                continue
            return Label(token, conf, "llm_teacher")
        msg = f"LLM teacher gave no valid token after {cfg.retries + 1} attempt(s): {last}"
        raise TeacherError(msg)


def diagnostics_dict(names: Sequence[str], values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """Diagnostics as a name -> value mapping (the Transition stores them as two arrays)."""
    return {str(n): float(v) for n, v in zip(names, values, strict=True)}
