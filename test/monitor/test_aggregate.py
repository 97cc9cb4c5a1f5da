"""MonitorState without rclpy: counts, rates, thresholds, guidance, silence warnings, lost messages."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from rich.console import Console

from physreflect_ros.bag.reader import ReadReport, iter_messages
from physreflect_ros.monitor.aggregate import (
    CANDIDATES,
    ENERGY,
    EPISODE_STATUS,
    GUIDANCE,
    STATE,
    TRANSITION,
    MonitorState,
    summarize_bag,
)
from physreflect_ros.monitor.dashboard import render, sparkline

REFERENCE = Path(__file__).resolve().parents[2] / "bags" / "reference"


def _energy(step: int, attempt: int, energies: list[float], tau: float, chosen: int, **kw: object) -> dict:
    e = np.asarray(energies, dtype=np.float32)
    return {"episode_id": 1, "step_id": step, "attempt": attempt, "energies": e, "min_energy": float(e.min()),
            "tau_e": tau, "feasible": bool(e.min() <= tau), "resample_requested": chosen < 0,
            "chosen_index": chosen, "latency_ms": 2.0, **kw}


def _transition(step: int, delta: float, tau: float, **kw: object) -> dict:
    return {"episode_id": 1, "step_id": step, "delta_norm": delta, "tau_delta": tau, "discrepancy": delta > tau,
            "reflection_triggered": delta > tau, "task": "drawer_cycle", "variant": "full", "stage_index": 0,
            "stage_name": "align_handle", "success": False, "done": False, "attempts": 1, **kw}


def _feed_episode(st: MonitorState) -> float:
    t = 0.0
    st.on_message(EPISODE_STATUS, {"episode_id": 1, "event": 0, "task": "drawer_cycle", "variant": "full",
                                   "seed": 5, "stage_names": ["a", "b"], "stages_done": [False, False],
                                   "stage_index": 0, "done": False, "driver_state": "running"}, t, seq=1)
    for step in range(10):
        t += 0.1
        st.on_message(CANDIDATES, {"latency_ms": 3.0}, t, seq=step + 1)
        if step == 4:  # one resample: rejected attempt 0, chosen attempt 1 (relaxed)
            st.on_message(ENERGY, _energy(step, 0, [5.0, 6.0, 9.0], 1.0, -1), t, seq=step + 1)
            st.on_message(ENERGY, _energy(step, 1, [4.0, 8.0], 1.0, 0, fallback="relax"), t + 0.01, seq=step + 2)
        else:
            st.on_message(ENERGY, _energy(step, 0, [0.5 + step * 0.01, 2.0, 3.0], 1.0, 0), t,
                          seq=step + 1 + (step > 4))
        delta = 3.0 if step in (2, 7) else 0.5
        st.on_message(TRANSITION, _transition(step, delta, 1.0, stage_index=1 if step >= 6 else 0,
                                              stage_name="b" if step >= 6 else "a"), t + 0.05, seq=step + 1)
        if delta > 1.0:
            st.on_message(GUIDANCE, {"episode_id": 1, "step_id": step, "token": "reduce_force", "text": "x",
                                     "confidence": 0.9, "delta_norm": delta}, t + 0.05)
    return t + 0.05


def test_counts_rates_and_thresholds() -> None:
    st = MonitorState()
    end = _feed_episode(st)
    s = st.summary(end)
    json.dumps(s)  # JSON-ready
    assert s["topics"][ENERGY]["count"] == 11 and s["topics"][TRANSITION]["count"] == 10
    assert s["energy"]["reports"] == 11 and s["energy"]["steps"] == 10
    assert s["energy"]["resample_requests"] == 1 and s["energy"]["fallbacks"] == {"relax": 1}
    assert math.isclose(s["energy"]["acceptance_rate"], 9 / 11, rel_tol=1e-3)
    assert s["energy"]["min_energy"] == 0.5
    step4 = next(r for r in s["steps"] if r["step_id"] == 4)
    assert step4["attempts"] == 2 and step4["min_energy"] == [5.0, 4.0] and step4["median_energy"] == [6.0, 6.0]
    assert step4["accepted"] and step4["fallback"] == "relax"
    assert s["discrepancy"]["discrepancies"] == 2 and s["discrepancy"]["rate"] == 0.2
    assert s["guidance"]["tokens"] == {"reduce_force": 2}
    assert [g["step_id"] for g in s["guidance"]["recent"]] == [2, 7]
    assert s["stage_events"] == [{"episode_id": 1, "step_id": 6, "stage_index": 1, "stage_name": "b"}]
    assert math.isclose(s["decision_rate_hz"], 10.0, rel_tol=0.05)
    assert math.isclose(s["decision_rate_mean_hz"], 10.0, rel_tol=0.05)
    assert s["latency"]["policy_sampler"]["mean_ms"] == 3.0 and s["latency"]["feasibility_scorer"]["count"] == 11
    assert math.isclose(s["latency"]["step_period"]["p50_ms"], 100.0, rel_tol=0.05)
    assert s["episodes"][0]["seed"] == 5 and not s["episodes"][0]["done"]
    # no topic lost anything: energy's sequence numbers were contiguous
    assert all(v["lost"] == 0 for v in s["topics"].values())


def test_silence_and_loss_warnings() -> None:
    st = MonitorState(silence_s=1.0)
    end = _feed_episode(st)
    assert not [w for w in st.warnings(end) if "silent" in w]
    # the episode is still running and nothing comes for 3 s
    later = st.warnings(end + 3.0)
    assert any(w.startswith(f"{TRANSITION}: silent for 3.0 s") for w in later)
    assert any(w.startswith(f"{STATE}: no message yet") for w in later)
    # a gap in the publisher's sequence numbers is counted as lost
    st.on_message(TRANSITION, _transition(10, 0.1, 1.0), end + 3.1, seq=15)
    assert st.stats[TRANSITION].lost == 4
    assert any("4 messages lost" in w for w in st.warnings(end + 3.1))
    # after the END the silence is expected
    st.on_message(EPISODE_STATUS, {"episode_id": 1, "event": 2, "done": True, "success": True,
                                   "termination_reason": "success", "stage_names": ["a", "b"],
                                   "stages_done": [True, True], "stage_index": 1}, end + 3.2)
    assert not [w for w in st.warnings(end + 10.0) if "silent" in w]
    assert st.summary(end + 10)["episodes"][0]["success"] is True


def test_idle_status_of_episode_0_is_not_an_episode_and_decode_errors_are_counted() -> None:
    st = MonitorState()
    st.on_message(EPISODE_STATUS, {"episode_id": 0, "event": 2, "done": True, "driver_state": "idle"}, 0.0)
    st.on_decode_error(ENERGY, 0.1)
    s = st.summary(0.2)
    assert s["episodes"] == [] and s["driver_state"] == "idle"
    assert s["decode_errors"] == 1 and s["topics"][ENERGY]["count"] == 1


def test_dashboard_renders_every_section() -> None:
    st = MonitorState()
    end = _feed_episode(st)
    console = Console(record=True, width=140)
    console.print(render(st, end, domain_id=42, foxglove_url="ws://127.0.0.1:8765"))
    text = console.export_text()
    for needle in ("ROS_DOMAIN_ID=42", "decision rate", "tau_E", "tau_delta", "reduce_force", "policy_sampler",
                   "feasibility_scorer", "episode 1 drawer_cycle", "/physreflect/energy", "ws://127.0.0.1:8765"):
        assert needle in text, needle
    # an empty state renders too
    Console(record=True).print(render(MonitorState(), 0.0))
    assert len(sparkline([1.0, 2.0, math.nan, 3.0], 2.5)) == 4


def test_summary_of_the_reference_bag_matches_its_counts() -> None:
    s = summarize_bag(REFERENCE)
    rep = ReadReport(REFERENCE)
    for _ in iter_messages(REFERENCE, report=rep):
        pass
    for topic, v in s["topics"].items():
        assert v["count"] == rep.per_topic.get(topic, 0), topic
    assert s["energy"]["reports"] == rep.per_topic[ENERGY]
    assert s["discrepancy"]["transitions"] == rep.per_topic[TRANSITION] == len(s["steps"])
    assert s["guidance"]["count"] == rep.per_topic[GUIDANCE]
