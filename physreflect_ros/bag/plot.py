"""`physreflect bag plot`: energy and discrepancy per decision step, guidance and stage changes marked.

One column of panels per episode (or the chosen one): on top the min energy of each scored attempt
(the executed one drawn solid, rejected attempts as crosses) and the median of the K candidate
energies, against tau_E; below ||delta|| against tau_delta. Guidance events are vertical lines
labelled with their token, stage changes are shaded bands with the stage name. Reads any bag our
reader can (a killed one as far as it is intact).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from physreflect_ros.bag.errors import BagError

ENERGY = "/physreflect/energy"
TRANSITION = "/physreflect/transition"
GUIDANCE = "/physreflect/guidance"
STATUS = "/physreflect/episode_status"


@dataclass
class EpisodeTrace:
    """What one episode of a bag shows on a plot."""

    episode_id: int
    task: str = ""
    variant: str = ""
    # step, attempt, min energy, median energy, chosen
    attempts: list[tuple[int, int, float, float, bool]] = field(default_factory=list)
    tau_e: list[tuple[int, float]] = field(default_factory=list)
    delta: list[tuple[int, float, float]] = field(default_factory=list)  # step, ||delta||, tau_delta
    guidance: list[tuple[int, str]] = field(default_factory=list)
    stages: list[tuple[int, int, str]] = field(default_factory=list)  # first step, stage index, name
    success: bool | None = None
    reason: str = ""


def load_traces(path: str | Path) -> tuple[dict[int, EpisodeTrace], Any]:
    """Episode traces of a bag, by episode id, and the ReadReport (damage says where reading stopped)."""
    import numpy as np

    from physreflect_ros.bag.plain import from_rosbags
    from physreflect_ros.bag.reader import ReadReport, iter_messages
    from physreflect_ros.bag.typestore import store_for

    report = ReadReport(Path(path))
    eps: dict[int, EpisodeTrace] = {}

    def ep(eid: int) -> EpisodeTrace:
        return eps.setdefault(eid, EpisodeTrace(eid))

    for m in iter_messages(path, topics=[ENERGY, TRANSITION, GUIDANCE, STATUS], report=report):
        st = store_for(m)
        p = from_rosbags(st.deserialize_cdr(m.data, m.typename), st)
        eid = int(p["episode_id"])
        if m.topic == ENERGY:
            en = np.asarray(p["energies"], dtype=np.float64)
            en = en[~np.isnan(en)]
            med = float(np.median(en)) if en.size else math.nan
            ep(eid).attempts.append((int(p["step_id"]), int(p["attempt"]), float(p["min_energy"]), med,
                                     int(p["chosen_index"]) >= 0))
            ep(eid).tau_e.append((int(p["step_id"]), float(p["tau_e"])))
        elif m.topic == TRANSITION:
            t = ep(eid)
            t.task = t.task or str(p["task"])
            t.variant = t.variant or str(p["variant"])
            sid = int(p["step_id"])
            t.delta.append((sid, float(p["delta_norm"]), float(p["tau_delta"])))
            stage = int(p["stage_index"])
            if not t.stages:
                t.stages.append((0, 0, ""))
            if stage != t.stages[-1][1]:
                # the step completed the stage: the new one is in force from the next step
                t.stages.append((sid + 1, stage, str(p["stage_name"])))
            if bool(p["done"]):
                t.success = bool(p["success"])
        elif m.topic == GUIDANCE:
            ep(eid).guidance.append((int(p["step_id"]), str(p["token"])))
        elif m.topic == STATUS and eid > 0:
            t = ep(eid)
            t.task = str(p["task"]) or t.task
            t.variant = str(p["variant"]) or t.variant
            names = [str(s) for s in p["stage_names"]]
            if t.stages and t.stages[0][2] == "" and names:
                t.stages[0] = (0, 0, names[0])
            elif not t.stages and names:
                t.stages.append((0, 0, names[0]))
            if bool(p["done"]):
                t.success = bool(p["success"])
                t.reason = str(p["termination_reason"])
    eps.pop(0, None)
    return eps, report


def plot_bag(path: str | Path, out: str | Path, *, episodes: Sequence[int] | None = None, log_energy: bool = True,
             width_in: float = 11.0, dpi: int = 110) -> dict[str, Any]:
    """Write the PNG (or any matplotlib format by suffix) and return what it shows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patches
    import matplotlib.pyplot as plt

    traces, report = load_traces(path)
    chosen = sorted(traces) if not episodes else [e for e in episodes if e in traces]
    if not chosen:
        have = ", ".join(str(e) for e in sorted(traces)) or "none"
        msg = f"{path}: no episode to plot (asked {list(episodes or [])}, the bag has: {have})"
        raise BagError(msg)
    n = len(chosen)
    fig, axes = plt.subplots(2, n, figsize=(max(width_in, 5.5 * n), 7.5), squeeze=False, sharex="col",
                             gridspec_kw={"height_ratios": [3, 2]})
    cmap = plt.get_cmap("Pastel2")
    for col, eid in enumerate(chosen):
        t = traces[eid]
        ax_e, ax_d = axes[0][col], axes[1][col]
        last_step = max([a[0] for a in t.attempts] + [d[0] for d in t.delta] + [0])
        # stages as shaded bands with their name
        for i, (start, idx, name) in enumerate(t.stages):
            stop = t.stages[i + 1][0] if i + 1 < len(t.stages) else last_step + 1
            for ax in (ax_e, ax_d):
                ax.axvspan(start - 0.5, stop - 0.5, color=cmap(idx % 8), alpha=0.35, lw=0)
            if i > 0:
                for ax in (ax_e, ax_d):
                    ax.axvline(start - 0.5, color="black", lw=1.2, ls="-")
            ax_e.text(start - 0.3, 1.0, f"stage {idx}: {name}", transform=ax_e.get_xaxis_transform(),
                      va="bottom", ha="left", fontsize=8)
        # energies
        chosen_pts = sorted((a[0], a[2]) for a in t.attempts if a[4])
        rejected = [(a[0], a[2]) for a in t.attempts if not a[4]]
        med = sorted((a[0], a[3]) for a in t.attempts if a[4])
        if chosen_pts:
            ax_e.plot([p[0] for p in chosen_pts], [p[1] for p in chosen_pts], "o-", ms=3, color="tab:blue",
                      label="min E (executed attempt)")
        if rejected:
            ax_e.plot([p[0] for p in rejected], [p[1] for p in rejected], "x", ms=4, color="tab:red",
                      label="min E (rejected attempt: resample)")
        if med:
            ax_e.plot([p[0] for p in med], [p[1] for p in med], "-", lw=1, color="tab:gray",
                      label="median E of the K candidates")
        if t.tau_e:
            taus = sorted(set(t.tau_e))
            ax_e.step([x[0] for x in taus], [x[1] for x in taus], where="post", color="tab:orange", lw=1.5,
                      ls="--", label="tau_E")
        pos = [a[2] for a in t.attempts if a[2] > 0] + [a[3] for a in t.attempts if a[3] > 0]
        if log_energy and pos:
            ax_e.set_yscale("log")
        ax_e.set_ylabel("E_feas (normalized action units^2)")
        result = "" if t.success is None else ("SUCCESS" if t.success else f"failure ({t.reason or 'not done'})")
        ax_e.set_title(f"episode {eid}  {t.task} / {t.variant}  {result}", fontsize=10, pad=16)
        # discrepancy
        dl = sorted(t.delta)
        ax_d.plot([d[0] for d in dl], [d[1] for d in dl], "o-", ms=3, color="tab:purple", label="||delta||")
        if dl:
            ax_d.step([d[0] for d in dl], [d[2] for d in dl], where="mid", color="tab:orange", ls="--", lw=1.5,
                      label="tau_delta")
        # guidance events
        for k, (sid, token) in enumerate(t.guidance):
            for ax in (ax_e, ax_d):
                ax.axvline(sid, color="tab:green", lw=0.8, alpha=0.6)
            prev = t.guidance[k - 1] if k else None
            if prev is None or prev[1] != token or sid - prev[0] > 3:
                ax_d.annotate(token, (sid, 1.0), xycoords=("data", "axes fraction"), rotation=90, fontsize=7,
                              va="top", ha="right", color="darkgreen")
        ax_d.plot([], [], color="tab:green", lw=0.8, label=f"guidance ({len(t.guidance)})")
        ax_d.set_xlabel("decision step t")
        ax_d.set_ylabel("||delta|| (normalized state units)")
        ax_e.grid(alpha=0.3)
        ax_d.grid(alpha=0.3)
    # one legend for all panels, below them, so it hides no data
    handles: list[Any] = []
    labels: list[str] = []
    for ax in (axes[0][0], axes[1][0]):
        h, lab = ax.get_legend_handles_labels()
        handles += h
        labels += lab
    stage_patch = matplotlib.patches.Patch(color=cmap(0), alpha=0.35, label="stage (shaded; line = stage change)")
    fig.legend([*handles, stage_patch], [*labels, str(stage_patch.get_label())], loc="lower center", ncol=4,
               fontsize=8, frameon=False)
    damage = "" if report.error is None else "  (bag damaged: read up to the damage)"
    fig.suptitle(f"{Path(path).name}{damage}", fontsize=11)
    fig.tight_layout(rect=(0.0, 0.07, 1.0, 1.0))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi)
    plt.close(fig)
    return {"out": str(out), "episodes": chosen, "damage": report.error,
            "per_episode": {e: {"steps": len(traces[e].delta), "energy_reports": len(traces[e].attempts),
                                "guidance": len(traces[e].guidance), "stages": len(traces[e].stages),
                                "success": traces[e].success} for e in chosen}}
