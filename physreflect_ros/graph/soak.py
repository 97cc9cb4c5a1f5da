"""The soak's bookkeeping (no rclpy): episodes, hangs, each node's memory over time and its growth per hour.

`physreflect bench soak` runs episodes through one graph for N episodes or T minutes and feeds a
SoakLog; memory is sampled after a warm-up (the first episodes load models, fill caches and grow
DDS history) and the growth is the least-squares slope of RSS against time, in MB per hour.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass
class SoakLog:
    """What a soak saw: one entry per episode, hangs with their last status, RSS samples per node."""

    episodes: int = 0
    successes: int = 0
    hangs: list[dict[str, Any]] = field(default_factory=list)
    samples: list[tuple[float, dict[str, float | None]]] = field(default_factory=list)

    def episode(self, success: bool) -> None:
        """One episode ended."""
        self.episodes += 1
        self.successes += int(success)

    def hang(self, episode_id: int, seconds: float, last_status: str) -> None:
        """An episode made no progress for `seconds` (the bound)."""
        self.hangs.append({"episode": episode_id, "after_s": round(seconds, 1), "last_status": last_status})

    def sample(self, t_s: float, rss_mb: dict[str, float | None]) -> None:
        """RSS of every node at time t_s (seconds since the soak started)."""
        self.samples.append((float(t_s), dict(rss_mb)))

    def memory(self) -> dict[str, dict[str, float | None]]:
        """Per node: RSS at the first and last sample (MiB) and the growth per hour (least squares)."""
        out: dict[str, dict[str, float | None]] = {}
        names = sorted({n for _t, r in self.samples for n in r})
        for n in names:
            pts = [(t, r[n]) for t, r in self.samples if r.get(n) is not None]
            first = pts[0][1] if pts else None
            last = pts[-1][1] if pts else None
            out[n] = {"start_mb": _r(first), "end_mb": _r(last), "growth_mb_per_h": _r(growth_per_hour(pts))}
        return out

    def summary(self, wall_s: float, topic_counts: dict[str, dict[str, int]]) -> dict[str, Any]:
        """Everything the benchmark prints, as plain data."""
        lost = {t: int(c.get("lost") or 0) for t, c in topic_counts.items()}  # None: publisher count unknown
        return {"episodes": self.episodes, "successes": self.successes, "hangs": len(self.hangs),
                "hang_details": self.hangs, "wall_s": round(wall_s, 1),
                "messages": sum(int(c.get("written") or 0) for c in topic_counts.values()),
                "lost_per_topic": lost, "lost": sum(lost.values()), "memory": self.memory(),
                "memory_window_s": round(self.samples[-1][0] - self.samples[0][0], 1) if self.samples else 0.0}


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 2)


def growth_per_hour(points: list[tuple[float, float | None]]) -> float | None:
    """Slope of value against time (s), per hour; None with fewer than two samples or no time between them."""
    pts = [(t, v) for t, v in points if v is not None]
    if len(pts) < 2:
        return None
    t = np.array([p[0] for p in pts])
    v = np.array([p[1] for p in pts], dtype=np.float64)
    if np.ptp(t) <= 0:
        return None
    slope = np.polyfit(t, v, 1)[0]
    return float(slope * 3600.0)


def format_soak(s: dict[str, Any]) -> str:
    """The console table."""
    lines = [f"episodes {s['episodes']} ({s['successes']} successful) in {s['wall_s']} s; hangs: {s['hangs']}; "
             f"messages recorded {s['messages']}, lost {s['lost']}"]
    for h in s["hang_details"]:
        lines.append(f"  hang: episode {h['episode']}, no end after {h['after_s']} s; last status: {h['last_status']}")
    bad = {t: n for t, n in s["lost_per_topic"].items() if n}
    lines.append("  lost per topic: " + (", ".join(f"{t} {n}" for t, n in bad.items()) if bad else "none"))
    lines.append(f"RSS per node over {s['memory_window_s']} s after warm-up (MiB: start -> end, growth MB/h):")
    for n, m in s["memory"].items():
        g = m["growth_mb_per_h"]
        lines.append(f"  {n:20s} {m['start_mb']} -> {m['end_mb']}  {'n/a' if g is None else f'{g:+.1f}'}")
    return "\n".join(lines)
