"""The terminal dashboard of `physreflect monitor`, drawn with rich from a MonitorState."""

from __future__ import annotations

import math
from typing import Any

from rich.console import Group
from rich.panel import Panel
from rich.table import Table
from rich.text import Text

from physreflect_ros.monitor.aggregate import MonitorState

BARS = " ▁▂▃▄▅▆▇█"


def _fmt(x: float | None, nd: int = 3) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    return f"{x:.{nd}f}"


def sparkline(values: list[float], threshold: float | None = None, width: int = 40, *, log: bool = False) -> Text:
    """One character per value, scaled to the window's range (log10 when `log` and all > 0); red above `threshold`."""
    vals = values[-width:]
    finite = [v for v in vals if not math.isnan(v)]
    text = Text()
    if not finite:
        return text
    has_tau = threshold is not None and not math.isnan(threshold)
    log = log and min(finite) > 0 and (not has_tau or (threshold or 0.0) > 0)

    def scale(v: float) -> float:
        return math.log10(v) if log else v

    pool = [scale(v) for v in finite] + ([scale(threshold or 0.0)] if has_tau else [])
    lo, hi = min(pool), max(pool)
    span = hi - lo if hi > lo else 1.0
    for v in vals:
        if math.isnan(v):
            text.append(" ")
            continue
        ch = BARS[1 + min(len(BARS) - 2, int((scale(v) - lo) / span * (len(BARS) - 2)))]
        over = threshold is not None and not math.isnan(threshold) and v > threshold
        text.append(ch, style="red" if over else "green")
    return text


def render(state: MonitorState, now: float, *, domain_id: int | None = None, foxglove_url: str | None = None) -> Group:
    """The whole dashboard as one rich renderable."""
    s = state.summary(now, steps=False)
    head = Text()
    head.append("physreflect monitor", style="bold")
    if domain_id is not None:
        head.append(f"  ROS_DOMAIN_ID={domain_id}")
    head.append(f"  {s['elapsed_s']:.0f} s")
    head.append(f"  decision rate {s['decision_rate_hz']:.1f} Hz", style="bold cyan")
    head.append(f" (mean {s['decision_rate_mean_hz']:.1f} Hz)")
    if foxglove_url:
        head.append(f"  foxglove {foxglove_url}", style="magenta")

    ep_line = Text("no episode seen yet", style="dim")
    if s["current_episode"] is not None:
        ep = state.episodes[s["current_episode"]]
        stages = " ".join(("[x]" if d else "[ ]") + n for n, d in zip(ep["stage_names"], ep["stages_done"],
                                                                      strict=False))
        result = ("SUCCESS" if ep["success"] else ep["termination_reason"] or "failure") if ep["done"] else "running"
        ep_line = Text(f"episode {ep['episode_id']} {ep['task']} ({ep['variant']}) step {ep['steps']}  "
                       f"stage {ep['stage_index']} {ep['stage_name']}  {result}  {stages}  "
                       f"driver: {ep['driver_state'] or '-'}")

    recent = state.recent_steps(40)
    tau_e = recent[-1].tau_e if recent else math.nan
    tau_d = next((r.tau_delta for r in reversed(recent) if not math.isnan(r.tau_delta)), math.nan)
    e = s["energy"]
    d = s["discrepancy"]
    dec = Table.grid(padding=(0, 2))
    dec.add_column(style="bold")
    dec.add_column()
    dec.add_column()
    dec.add_row("", Text(f"last {len(recent)} steps, log scale for E; red: above the threshold", style="dim"), "")
    dec.add_row("min E / step", sparkline([r.best for r in recent], tau_e, log=True),
                f"last {_fmt(recent[-1].best if recent else None)}  tau_E {_fmt(tau_e)}")
    dec.add_row("median E", sparkline([r.median_energy[-1] if r.median_energy else math.nan for r in recent], tau_e,
                                          log=True),
                f"last {_fmt(recent[-1].median_energy[-1] if recent and recent[-1].median_energy else None)}")
    dec.add_row("||delta||", sparkline([r.delta_norm for r in recent], tau_d),
                f"last {_fmt(recent[-1].delta_norm if recent else None)}  tau_delta {_fmt(tau_d)}")
    dec.add_row("acceptance", f"{_fmt(e['acceptance_rate'], 2)} of {e['reports']} energy reports",
                f"resample rate {_fmt(e['resample_rate'], 2)}  fallbacks {e['fallbacks'] or '-'}")
    dec.add_row("discrepancy", f"{_fmt(d['rate'], 2)} of {d['transitions']} steps",
                f"reflections {d['reflections']}")

    lat = Table("node", "count", "mean ms", "p50", "p95", "max", box=None, header_style="bold")
    for name, v in s["latency"].items():
        lat.add_row(name, str(v["count"]), _fmt(v["mean_ms"], 1), _fmt(v["p50_ms"], 1), _fmt(v["p95_ms"], 1),
                    _fmt(v["max_ms"], 1))

    topics = Table("topic", "count", "Hz", "last", "lost", box=None, header_style="bold")
    for t, v in s["topics"].items():
        age = "-" if v["last_age_s"] is None else f"{v['last_age_s']:.1f} s"
        topics.add_row(t, str(v["count"]), f"{v['rate_hz']:.1f}", age, str(v["lost"]) if v["lost"] else "")

    guid = Table("ep", "step", "token", "conf", "||delta||", box=None, header_style="bold")
    for g in s["guidance"]["recent"][-8:]:
        guid.add_row(str(g["episode_id"]), str(g["step_id"]), g["token"], _fmt(g["confidence"], 2),
                     _fmt(g["delta_norm"], 3))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(s["guidance"]["tokens"].items(), key=lambda kv: -kv[1]))

    warn: Any = Text("no warnings", style="green")
    if s["warnings"]:
        warn = Text("\n".join(s["warnings"]), style="bold yellow")
    return Group(
        Panel(Group(head, ep_line), border_style="blue"),
        Panel(dec, title="decisions"),
        Panel(Group(guid, Text(counts or "no guidance yet", style="dim")), title="guidance tokens"),
        Panel(lat, title="latency per node"),
        Panel(topics, title="topics"),
        Panel(warn, title="warnings"),
    )
