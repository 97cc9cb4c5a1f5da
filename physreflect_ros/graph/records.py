"""Plain records of the graph's messages, built the same way in-process and in the nodes.

Transition is the record D_mix, D_hq and D_fail are built from: one per executed decision step.
The in-process runner (graph.episode) and the reflector node both call `transition_record`, so a
bag written by `collect`, by `run` and by the graph hold the same schema and the same values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

TRANSITION_TYPE = "physreflect_msgs/msg/Transition"
TRANSITION_TOPIC = "/physreflect/transition"  # as recorded by the graph (and written by collect)


def header(stamp_ns: int, frame_id: str = "base") -> dict[str, Any]:
    """std_msgs/Header in plain form."""
    return {"stamp": {"sec": int(stamp_ns // 1_000_000_000), "nanosec": int(stamp_ns % 1_000_000_000)},
            "frame_id": frame_id}


def diagnostics_arrays(diag: Mapping[str, Any] | None) -> tuple[list[str], np.ndarray]:
    """Numeric diagnostics as (sorted names, float32 values); bools become 0/1, others are dropped."""
    if not diag:
        return [], np.zeros(0, dtype=np.float32)
    names, values = [], []
    for key in sorted(diag):
        v = diag[key]
        if isinstance(v, bool | int | float | np.integer | np.floating) and not isinstance(v, str):
            names.append(str(key))
            values.append(float(v))
    return names, np.asarray(values, dtype=np.float32)


def _f32(x: Any) -> np.ndarray:
    return np.zeros(0, dtype=np.float32) if x is None else np.asarray(x, dtype=np.float32).reshape(-1)


def transition_record(
    *,
    stamp_ns: int,
    episode_id: int,
    step_id: int,
    task: str,
    variant: str,
    source: str,
    s_t: np.ndarray,
    actions: np.ndarray,
    commanded_actions: np.ndarray,
    s_next: np.ndarray,
    s_hat_next: np.ndarray | None,
    delta_norm: float = math.nan,
    tau_delta: float = math.nan,
    exceeded: bool | None = None,
    energy: float = math.nan,
    tau_e: float = math.inf,
    attempts: int = 1,
    reflection_triggered: bool = False,
    new_guidance_token: str = "",
    instruction: str = "",
    guidance_token: str = "",
    stage_index: int = 0,
    stage_name: str = "",
    stage_advanced: bool = False,
    success: bool = False,
    done: bool = False,
    clamped: bool = False,
    diagnostics: Mapping[str, Any] | None = None,
    sim_state: np.ndarray | None = None,
    layout_digest: str = "",
) -> dict[str, Any]:
    """The plain Transition for one executed step (physreflect_msgs/msg/Transition)."""
    acts = np.asarray(actions, dtype=np.float32).reshape(-1, 7)
    cmd = np.asarray(commanded_actions, dtype=np.float32).reshape(-1, 7)
    s_hat = None if s_hat_next is None else _f32(s_hat_next)
    delta = None if s_hat is None else (_f32(s_next) - s_hat)
    names, values = diagnostics_arrays(diagnostics)
    scored = not math.isnan(energy)
    return {
        "header": header(stamp_ns),
        "episode_id": int(episode_id),
        "step_id": int(step_id),
        "task": task,
        "variant": variant,
        "source": source,
        "s_t": _f32(s_t),
        "execute_steps": int(acts.shape[0]),
        "action_dim": 7,
        "actions": acts.reshape(-1),
        "commanded_actions": cmd.reshape(-1),
        "s_next": _f32(s_next),
        "s_hat_next": _f32(s_hat),
        "delta": _f32(delta),
        "delta_norm": float(delta_norm),
        "tau_delta": float(tau_delta),
        "energy": float(energy),
        "tau_e": float(tau_e),
        "feasible": bool(scored and energy <= tau_e) if scored else True,
        "attempts": int(attempts),
        # exceeded: global norm or any calibrated block (Discrepancy.exceeded); else the global test
        "discrepancy": bool(exceeded) if exceeded is not None else bool(
            not math.isnan(delta_norm) and not math.isnan(tau_delta) and delta_norm > tau_delta
        ),
        "reflection_triggered": bool(reflection_triggered),
        "new_guidance_token": new_guidance_token,
        "instruction": instruction,
        "guidance_token": guidance_token,
        "stage_index": int(stage_index),
        "stage_name": stage_name,
        "stage_advanced": bool(stage_advanced),
        "success": bool(success),
        "done": bool(done),
        "clamped": bool(clamped),
        "diagnostic_names": names,
        "diagnostics": values,
        "sim_state": np.zeros(0) if sim_state is None else np.asarray(sim_state, dtype=np.float64).reshape(-1),
        "layout_digest": layout_digest,
    }


def comparable(record: Mapping[str, Any], drop: Sequence[str] = ("header",)) -> dict[str, Any]:
    """A record without the fields that legitimately differ between runs (wall-clock stamps)."""
    return {k: v for k, v in record.items() if k not in drop}
