"""Live aggregation of the graph's decision topics, free of rclpy: feed it decoded messages, read a summary.

`MonitorState.on_message(topic, plain, now, seq)` takes one message in its plain form (what
physreflect_ros.bag.plain.from_rosbags gives, the same for a live topic and for a bag) and updates:

- per topic: count, rate over a sliding window, seconds since the last message, lost messages
  (gaps in the publisher's sequence numbers, when the transport gives them), silent or not;
- energy (EnergyReport): per decision step the min and median energy of each attempt against
  tau_E, acceptance rate (feasible / reports), resample rate (resample_requested / reports),
  fallbacks;
- discrepancy (Transition): ||delta|| against tau_delta, discrepancy rate, decision rate in Hz;
- guidance tokens as they fire (Guidance), counted per token;
- episode, stage and success (EpisodeStatus, Transition);
- per-node latency: policy_sampler (CandidateSet.latency_ms), feasibility_scorer
  (EnergyReport.latency_ms), and the step period seen by the monitor.

`now` is passed in (seconds, any monotonic clock), so the logic is tested without time passing.
"""

from __future__ import annotations

import math
import statistics
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

ENERGY = "/physreflect/energy"
CANDIDATES = "/physreflect/candidates"
TRANSITION = "/physreflect/transition"
GUIDANCE = "/physreflect/guidance"
EPISODE_STATUS = "/physreflect/episode_status"
STATE = "/physreflect/state"
ACTION = "/physreflect/action_segment"

# what `physreflect monitor` watches unless told otherwise (the decision topics, no camera images)
DEFAULT_TOPICS: tuple[str, ...] = (ENERGY, CANDIDATES, TRANSITION, GUIDANCE, EPISODE_STATUS, STATE, ACTION)
# the topics whose content the aggregation reads; the others are only counted
DECODED_TOPICS = frozenset({ENERGY, CANDIDATES, TRANSITION, GUIDANCE, EPISODE_STATUS})
# topics published once per decision step (attempt): silence while an episode runs means trouble
PER_STEP_TOPICS = frozenset({ENERGY, CANDIDATES, TRANSITION, STATE, ACTION})

EVENT_NAMES = {0: "START", 1: "STAGE", 2: "END"}


def _f(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return math.nan


def _round(x: float, nd: int = 6) -> float | None:
    return None if x is None or math.isnan(x) else round(x, nd)


@dataclass
class LatencyStat:
    """Count, mean, max and a recent window (for p50/p95) of latencies in ms."""

    window: int = 500
    count: int = 0
    total: float = 0.0
    max: float = 0.0
    recent: deque[float] = field(default_factory=deque)

    def add(self, ms: float) -> None:
        """Add one latency (NaN is ignored)."""
        if math.isnan(ms):
            return
        self.count += 1
        self.total += ms
        self.max = max(self.max, ms)
        self.recent.append(ms)
        while len(self.recent) > self.window:
            self.recent.popleft()

    def summary(self) -> dict[str, Any]:
        """count, mean, p50, p95 (of the recent window), max; ms."""
        if not self.count:
            return {"count": 0, "mean_ms": None, "p50_ms": None, "p95_ms": None, "max_ms": None}
        r = sorted(self.recent)
        p95 = r[min(len(r) - 1, math.ceil(0.95 * len(r)) - 1)]
        return {"count": self.count, "mean_ms": round(self.total / self.count, 3),
                "p50_ms": round(statistics.median(r), 3), "p95_ms": round(p95, 3), "max_ms": round(self.max, 3)}


@dataclass
class TopicStat:
    """What arrived on one topic."""

    count: int = 0
    first: float | None = None
    last: float | None = None
    lost: int = 0
    last_seq: int | None = None
    times: deque[float] = field(default_factory=deque)

    def add(self, now: float, seq: int | None, window_s: float) -> None:
        """Count one message received at `now` with publisher sequence number `seq` (None: unknown)."""
        self.count += 1
        self.first = now if self.first is None else self.first
        self.last = now
        if seq is not None and seq > 0:
            if self.last_seq is not None and seq > self.last_seq + 1:
                self.lost += seq - self.last_seq - 1
            self.last_seq = seq if self.last_seq is None else max(self.last_seq, seq)
        self.times.append(now)
        self._trim(now, window_s)

    def _trim(self, now: float, window_s: float) -> None:
        while self.times and self.times[0] < now - window_s:
            self.times.popleft()

    def rate(self, now: float, window_s: float) -> float:
        """Messages per second over the last `window_s` (or since the first message, if shorter)."""
        self._trim(now, window_s)
        if not self.times or self.first is None:
            return 0.0
        span = min(window_s, now - self.first)
        return len(self.times) / span if span > 1e-6 else 0.0


@dataclass
class StepRecord:
    """The energy side of one decision step (episode, step): one entry per scored attempt."""

    episode_id: int
    step_id: int
    tau_e: float = math.nan
    min_energy: list[float] = field(default_factory=list)  # per attempt, in arrival order
    median_energy: list[float] = field(default_factory=list)
    accepted: bool = False
    fallback: str = ""
    delta_norm: float = math.nan
    tau_delta: float = math.nan

    @property
    def best(self) -> float:
        """Lowest min energy over the attempts of the step (NaN if none)."""
        vals = [v for v in self.min_energy if not math.isnan(v)]
        return min(vals) if vals else math.nan


class MonitorState:
    """Aggregates the decision topics of one graph; rclpy-free and deterministic given `now`."""

    def __init__(self, topics: tuple[str, ...] | list[str] = DEFAULT_TOPICS, *, rate_window_s: float = 5.0,
                 silence_s: float = 2.0, max_steps_kept: int = 10000, max_events_kept: int = 200,
                 start: float = 0.0) -> None:
        self.topics = [t if t.startswith("/") else "/" + t for t in topics]
        self.rate_window_s = rate_window_s
        self.silence_s = silence_s
        self.start = start
        self.stats: dict[str, TopicStat] = {t: TopicStat() for t in self.topics}
        self.steps: OrderedDict[tuple[int, int], StepRecord] = OrderedDict()
        self.max_steps_kept = max_steps_kept
        self.guidance: deque[dict[str, Any]] = deque(maxlen=max_events_kept)
        self.token_counts: dict[str, int] = {}
        self.stage_events: deque[dict[str, Any]] = deque(maxlen=max_events_kept)
        self.episodes: OrderedDict[int, dict[str, Any]] = OrderedDict()
        self.latency = {"policy_sampler": LatencyStat(), "feasibility_scorer": LatencyStat(),
                        "step_period": LatencyStat()}
        self.energy_reports = 0
        self.feasible_reports = 0
        self.resample_requests = 0
        self.fallbacks: dict[str, int] = {}
        self.transitions = 0
        self.discrepancies = 0
        self.reflections = 0
        self.successes = 0
        self.decode_errors = 0
        self._transition_times: deque[float] = deque()
        self._last_transition: float | None = None
        self.current_episode: int | None = None
        self.driver_state = ""
        self._first_transition: float | None = None
        self.last_seen = start

    # input ----------------------------------------------------------------------------------------
    def on_message(self, topic: str, plain: dict[str, Any] | None, now: float, seq: int | None = None) -> None:
        """One message on `topic` (plain form, or None for a counted-only topic) received at `now`."""
        stat = self.stats.get(topic)
        if stat is None:
            stat = self.stats[topic] = TopicStat()
        stat.add(now, seq, self.rate_window_s)
        self.last_seen = max(self.last_seen, now)
        if plain is None:
            return
        handler = _HANDLERS.get(topic)
        if handler is not None:
            handler(self, plain, now)

    def on_decode_error(self, topic: str, now: float) -> None:
        """A message arrived that could not be decoded: counted, never fatal."""
        self.decode_errors += 1
        self.on_message(topic, None, now)

    def _step(self, episode_id: int, step_id: int) -> StepRecord:
        key = (episode_id, step_id)
        rec = self.steps.get(key)
        if rec is None:
            rec = self.steps[key] = StepRecord(episode_id, step_id)
            while len(self.steps) > self.max_steps_kept:
                self.steps.popitem(last=False)
        return rec

    def _episode(self, episode_id: int) -> dict[str, Any]:
        ep = self.episodes.get(episode_id)
        if ep is None:
            ep = self.episodes[episode_id] = {
                "episode_id": episode_id, "task": "", "variant": "", "seed": None, "steps": 0,
                "stage_index": 0, "stage_name": "", "stage_names": [], "stages_done": [],
                "success": False, "done": False, "termination_reason": "", "driver_state": "",
                "resamples": 0, "reflections": 0,
            }
        return ep

    def _on_energy(self, m: dict[str, Any], now: float) -> None:
        self.energy_reports += 1
        feasible = bool(m.get("feasible", False))
        self.feasible_reports += feasible
        self.resample_requests += bool(m.get("resample_requested", False))
        fb = str(m.get("fallback", "") or "")
        if fb:
            self.fallbacks[fb] = self.fallbacks.get(fb, 0) + 1
        self.latency["feasibility_scorer"].add(_f(m.get("latency_ms")))
        rec = self._step(int(m.get("episode_id", 0)), int(m.get("step_id", 0)))
        rec.tau_e = _f(m.get("tau_e"))
        rec.min_energy.append(_f(m.get("min_energy")))
        energies = np.asarray(m.get("energies") if m.get("energies") is not None else [], dtype=np.float64)
        energies = energies[~np.isnan(energies)]
        rec.median_energy.append(float(np.median(energies)) if energies.size else math.nan)
        if int(m.get("chosen_index", -1)) >= 0:
            rec.accepted = True
            rec.fallback = fb

    def _on_candidates(self, m: dict[str, Any], now: float) -> None:
        self.latency["policy_sampler"].add(_f(m.get("latency_ms")))

    def _on_transition(self, m: dict[str, Any], now: float) -> None:
        self.transitions += 1
        self.discrepancies += bool(m.get("discrepancy", False))
        self.reflections += bool(m.get("reflection_triggered", False))
        self._transition_times.append(now)
        while self._transition_times and self._transition_times[0] < now - self.rate_window_s:
            self._transition_times.popleft()
        if self._first_transition is None:
            self._first_transition = now
        if self._last_transition is not None:
            self.latency["step_period"].add((now - self._last_transition) * 1000.0)
        self._last_transition = now
        eid, sid = int(m.get("episode_id", 0)), int(m.get("step_id", 0))
        rec = self._step(eid, sid)
        rec.delta_norm = _f(m.get("delta_norm"))
        rec.tau_delta = _f(m.get("tau_delta"))
        ep = self._episode(eid)
        self.current_episode = eid
        ep["steps"] = max(ep["steps"], sid + 1)
        ep["task"] = ep["task"] or str(m.get("task", ""))
        ep["variant"] = ep["variant"] or str(m.get("variant", ""))
        prev_stage = ep["stage_index"]
        ep["stage_index"] = int(m.get("stage_index", 0))
        ep["stage_name"] = str(m.get("stage_name", ""))
        if bool(m.get("stage_advanced", False)) or ep["stage_index"] != prev_stage:
            self.stage_events.append({"episode_id": eid, "step_id": sid, "stage_index": ep["stage_index"],
                                      "stage_name": ep["stage_name"]})
        if bool(m.get("success", False)) and not ep["success"]:
            self.successes += 1
        ep["success"] = ep["success"] or bool(m.get("success", False))
        ep["done"] = ep["done"] or bool(m.get("done", False))
        ep["reflections"] += bool(m.get("reflection_triggered", False))
        ep["resamples"] += max(0, int(m.get("attempts", 1)) - 1)

    def _on_guidance(self, m: dict[str, Any], now: float) -> None:
        token = str(m.get("token", ""))
        self.token_counts[token] = self.token_counts.get(token, 0) + 1
        self.guidance.append({
            "episode_id": int(m.get("episode_id", 0)), "step_id": int(m.get("step_id", 0)), "token": token,
            "text": str(m.get("text", "")), "confidence": _round(_f(m.get("confidence")), 4),
            "delta_norm": _round(_f(m.get("delta_norm")), 4), "t": round(now - self.start, 3),
        })

    def _on_status(self, m: dict[str, Any], now: float) -> None:
        eid = int(m.get("episode_id", 0))
        self.driver_state = str(m.get("driver_state", ""))
        if eid == 0:  # the driver's idle status before any episode: no episode of its own
            return
        ep = self._episode(eid)
        self.current_episode = eid
        ep["task"] = str(m.get("task", "")) or ep["task"]
        ep["variant"] = str(m.get("variant", "")) or ep["variant"]
        ep["seed"] = int(m.get("seed", 0))
        ep["stage_names"] = [str(s) for s in (m.get("stage_names") or [])]
        done = m.get("stages_done")
        ep["stages_done"] = [] if done is None else [bool(s) for s in done]
        ep["stage_index"] = int(m.get("stage_index", ep["stage_index"]))
        if ep["stage_names"] and ep["stage_index"] < len(ep["stage_names"]):
            ep["stage_name"] = ep["stage_names"][ep["stage_index"]]
        ep["steps"] = max(ep["steps"], int(m.get("step_id", 0)))
        ep["driver_state"] = str(m.get("driver_state", ""))
        ep["event"] = EVENT_NAMES.get(int(m.get("event", 0)), str(m.get("event")))
        if bool(m.get("done", False)):
            ep["done"] = True
            ep["termination_reason"] = str(m.get("termination_reason", ""))
            ep["success"] = bool(m.get("success", False))

    # output ---------------------------------------------------------------------------------------
    def decision_rate_hz(self, now: float) -> float:
        """Transitions (executed decision steps) per second over the rate window."""
        while self._transition_times and self._transition_times[0] < now - self.rate_window_s:
            self._transition_times.popleft()
        n = len(self._transition_times)
        if n < 2:
            return 0.0
        span = max(now - self._transition_times[0], self._transition_times[-1] - self._transition_times[0])
        return (n - 1) / span if span > 1e-6 else 0.0

    def mean_decision_rate_hz(self) -> float:
        """Transitions per second from the first to the last one seen (0 with fewer than two)."""
        if self._first_transition is None or self._last_transition is None or self.transitions < 2:
            return 0.0
        span = self._last_transition - self._first_transition
        return (self.transitions - 1) / span if span > 1e-6 else 0.0

    def running(self) -> bool:
        """An episode has started and not ended (as far as the monitor saw)."""
        if self.current_episode is None:
            return False
        return not self.episodes[self.current_episode]["done"]

    def warnings(self, now: float) -> list[str]:
        """Topics gone silent (per-step topics while an episode runs; any topic that never spoke)."""
        out: list[str] = []
        running = self.running()
        for topic, st in self.stats.items():
            if st.last is None:
                if now - self.start > self.silence_s and (running or topic in PER_STEP_TOPICS):
                    out.append(f"{topic}: no message yet ({now - self.start:.1f} s)")
            elif running and topic in PER_STEP_TOPICS and now - st.last > self.silence_s:
                out.append(f"{topic}: silent for {now - st.last:.1f} s")
            if st.lost:
                out.append(f"{topic}: {st.lost} messages lost")
        if self.decode_errors:
            out.append(f"{self.decode_errors} messages could not be decoded")
        return out

    def summary(self, now: float, *, steps: bool = True) -> dict[str, Any]:
        """Everything aggregated so far, JSON-ready (NaN as null)."""
        er = self.energy_reports
        mins = [r.best for r in self.steps.values() if not math.isnan(r.best)]
        out: dict[str, Any] = {
            "elapsed_s": round(now - self.start, 3),
            "topics": {t: {"count": st.count, "rate_hz": round(st.rate(now, self.rate_window_s), 2),
                           "last_age_s": None if st.last is None else round(now - st.last, 3),
                           "lost": st.lost}
                       for t, st in sorted(self.stats.items())},
            "decision_rate_hz": round(self.decision_rate_hz(now), 2),
            "decision_rate_mean_hz": round(self.mean_decision_rate_hz(), 2),
            "driver_state": self.driver_state,
            "energy": {
                "reports": er, "steps": len(self.steps),
                "acceptance_rate": _round(self.feasible_reports / er, 4) if er else None,
                "resample_rate": _round(self.resample_requests / er, 4) if er else None,
                "resample_requests": self.resample_requests, "feasible_reports": self.feasible_reports,
                "fallbacks": dict(self.fallbacks),
                "min_energy": _round(min(mins)) if mins else None,
                "median_step_min_energy": _round(statistics.median(mins)) if mins else None,
            },
            "discrepancy": {
                "transitions": self.transitions, "discrepancies": self.discrepancies,
                "rate": _round(self.discrepancies / self.transitions, 4) if self.transitions else None,
                "reflections": self.reflections,
            },
            "guidance": {"count": sum(self.token_counts.values()), "tokens": dict(self.token_counts),
                         "recent": list(self.guidance)[-20:]},
            "stage_events": list(self.stage_events),
            "episodes": list(self.episodes.values()),
            "current_episode": self.current_episode,
            "latency": {k: v.summary() for k, v in self.latency.items()},
            "warnings": self.warnings(now),
            "decode_errors": self.decode_errors,
        }
        if steps:
            out["steps"] = [self.step_row(r) for r in self.steps.values()]
        return out

    @staticmethod
    def step_row(r: StepRecord) -> dict[str, Any]:
        """One decision step as a JSON row."""
        return {"episode_id": r.episode_id, "step_id": r.step_id, "attempts": len(r.min_energy),
                "min_energy": [_round(v) for v in r.min_energy],
                "median_energy": [_round(v) for v in r.median_energy],
                "tau_e": _round(r.tau_e), "accepted": r.accepted, "fallback": r.fallback,
                "delta_norm": _round(r.delta_norm), "tau_delta": _round(r.tau_delta)}

    def recent_steps(self, n: int) -> list[StepRecord]:
        """The last `n` decision steps, oldest first."""
        keys = list(self.steps.keys())[-n:]
        return [self.steps[k] for k in keys]


_HANDLERS = {
    ENERGY: MonitorState._on_energy,
    CANDIDATES: MonitorState._on_candidates,
    TRANSITION: MonitorState._on_transition,
    GUIDANCE: MonitorState._on_guidance,
    EPISODE_STATUS: MonitorState._on_status,
}


def summarize_bag(path: Any, topics: tuple[str, ...] | list[str] = DEFAULT_TOPICS) -> dict[str, Any]:
    """The same summary, computed from a bag (log times as `now`): what a monitor would have shown."""
    from physreflect_ros.bag.plain import from_rosbags
    from physreflect_ros.bag.reader import iter_messages
    from physreflect_ros.bag.typestore import store_for

    state: MonitorState | None = None
    last = 0.0
    wanted = [t if t.startswith("/") else "/" + t for t in topics]
    for m in iter_messages(path, topics=wanted):
        now = m.log_time / 1e9
        if state is None:
            state = MonitorState(wanted, start=now)
        st = store_for(m)
        plain = from_rosbags(st.deserialize_cdr(m.data, m.typename), st) if m.topic in DECODED_TOPICS else None
        state.on_message(m.topic, plain, now)
        last = now
    if state is None:
        state = MonitorState(wanted)
    return state.summary(last)
