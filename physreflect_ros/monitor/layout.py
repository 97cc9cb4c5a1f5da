"""The Foxglove layout for our topics (foxglove/physreflect_layout.json), built with foxglove.layouts.

Tab "decisions": min energy against tau_E, ||delta|| against tau_delta, the stage index, the
guidance tokens as they fire, and the latest EnergyReport/Transition. Tab "episode": episode
status, latency per node, the monitor's JSON summary. Works on a live `physreflect monitor
--foxglove` connection and on our MCAP bags alike (same topic names and schemas).
Regenerate: `python -m physreflect_ros.monitor.layout > foxglove/physreflect_layout.json`.
"""

from __future__ import annotations

import json
from typing import Any

E = "/physreflect/energy"
T = "/physreflect/transition"
G = "/physreflect/guidance"
S = "/physreflect/episode_status"
C = "/physreflect/candidates"
SUMMARY = "/physreflect/monitor/summary"


def build_layout() -> dict[str, Any]:
    """The layout as a JSON-ready dict."""
    import foxglove.layouts as fl

    def plot(title: str, series: list[tuple[str, str, str, str]], y_label: str) -> Any:
        return fl.PlotPanel(title=title, config=fl.PlotConfig(
            paths=[fl.PlotSeries(value=v, label=label, color=color, line_style=style)  # type: ignore[arg-type]
                   for v, label, color, style in series],
            show_legend=True, legend_display="top", y_axis_label=y_label, x_axis_val="timestamp"))

    energy = plot("energy per decision vs tau_E", [
        (f"{E}.min_energy", "min E", "#1f77b4", "solid"),
        (f"{E}.tau_e", "tau_E", "#ff7f0e", "dashed"),
        (f"{T}.energy", "E executed", "#2ca02c", "dotted"),
    ], "E_feas")
    delta = plot("discrepancy ||delta|| vs tau_delta", [
        (f"{T}.delta_norm", "||delta||", "#9467bd", "solid"),
        (f"{T}.tau_delta", "tau_delta", "#ff7f0e", "dashed"),
        (f"{G}.delta_norm", "guidance fired", "#2ca02c", "dotted"),
    ], "||delta||")
    stages = fl.StateTransitionsPanel(title="stage, guidance, acceptance", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=f"{T}.stage_name", label="stage"),
               fl.StateTransitionsSeries(value=f"{G}.token", label="guidance token"),
               fl.StateTransitionsSeries(value=f"{E}.feasible", label="feasible"),
               fl.StateTransitionsSeries(value=f"{E}.resample_requested", label="resample")],
        show_points=True))
    latency = plot("latency per node (ms)", [
        (f"{C}.latency_ms", "policy_sampler", "#1f77b4", "solid"),
        (f"{E}.latency_ms", "feasibility_scorer", "#d62728", "solid"),
    ], "ms")
    guidance = fl.TablePanel(title="guidance tokens", config=fl.TableConfig(topic_path=G))
    raw_energy = fl.RawMessagesPanel(title="latest EnergyReport", config=fl.RawMessagesConfig(topic_path=E))
    raw_trans = fl.RawMessagesPanel(title="latest Transition", config=fl.RawMessagesConfig(topic_path=T))
    status = fl.RawMessagesPanel(title="episode status", config=fl.RawMessagesConfig(topic_path=S))
    summary = fl.RawMessagesPanel(title="monitor summary (physreflect monitor --foxglove)",
                                  config=fl.RawMessagesConfig(topic_path=SUMMARY))

    def split(direction: str, *items: tuple[float, Any]) -> Any:
        return fl.SplitContainer(direction=direction,  # type: ignore[arg-type]
                                 items=[fl.SplitItem(proportion=p, content=c) for p, c in items])

    decisions = split("row",
                      (2, split("column", (1, energy), (1, delta), (1, stages))),
                      (1, split("column", (1, guidance), (1, raw_energy), (1, raw_trans))))
    episode = split("row", (1, split("column", (1, status), (1, latency))), (1, summary))
    layout = fl.Layout(content=fl.TabContainer(tabs=[fl.TabItem(title="decisions", content=decisions),
                                                     fl.TabItem(title="episode", content=episode)]))
    out: dict[str, Any] = json.loads(layout.to_json())
    return out


def layout_json() -> str:
    """The committed file's text."""
    return json.dumps(build_layout(), indent=2, sort_keys=True) + "\n"


if __name__ == "__main__":
    print(layout_json(), end="")
