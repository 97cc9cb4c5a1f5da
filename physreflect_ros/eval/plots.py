"""Figures of an evaluation (matplotlib, Agg backend: no display needed).

  success_by_task.png     success per task and variant, grouped bars with Wilson 95 % error bars
  stage_success.png       stage-wise success curves, one panel per task, one line per variant
  energy_hist.png         E_feas of executed segments, steps of successful vs failed episodes, per variant
  discrepancy_hist.png    ||delta|| (normalized state units) likewise, with the median tau_delta

The histograms split steps by the outcome of the episode they belong to: a step carries no success
label of its own (a stage completion is the closest, and it is rare for a weak policy).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.eval.records import EXPERT

AVERAGE = "average"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_success(res: Mapping[str, Any], path: Path) -> Path:
    """Grouped bars: success rate per task (and the average) for every variant, Wilson 95 % error bars."""
    plt = _plt()
    tasks, rows = [*res["tasks"], AVERAGE], res["rows"]
    x = np.arange(len(tasks))
    width = 0.8 / max(1, len(rows))
    fig, ax = plt.subplots(figsize=(max(7.0, 1.6 * len(tasks)), 4.2))
    for i, v in enumerate(rows):
        cells = [res["success"][v][t] for t in tasks]
        rate = np.array([c["rate"] for c in cells], dtype=float)
        lo = np.array([c["lo"] for c in cells], dtype=float)
        hi = np.array([c["hi"] for c in cells], dtype=float)
        yerr = np.nan_to_num(np.vstack([rate - lo, hi - rate]), nan=0.0).clip(min=0)
        ax.bar(x + (i - (len(rows) - 1) / 2) * width, np.nan_to_num(rate), width, yerr=yerr, capsize=2,
               label=v, hatch="//" if v == EXPERT else None, alpha=0.9)
    ax.set_xticks(x, [t.replace("_", "\n") for t in tasks])
    ax.set_ylabel("episode success rate")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"Success per task ({res['episodes_per_cell']} episodes per bar; "
                 "Wilson 95% CI, average: stratified bootstrap)", fontsize=9)
    # below the axes: inside, the legend would hide bars at mid height
    ax.legend(fontsize=8, ncol=min(6, len(rows)), loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_stages(res: Mapping[str, Any], path: Path) -> Path:
    """Per task: fraction of episodes that completed each stage, one line per variant, Wilson error bars."""
    plt = _plt()
    tasks, rows = res["tasks"], res["rows"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(3.2 * len(tasks), 3.4), squeeze=False, sharey=True)
    for ax, t in zip(axes[0], tasks, strict=True):
        for i, v in enumerate(rows):
            st = res["stages"][v][t]
            if not st:
                continue
            rate = np.array([s["rate"] for s in st], dtype=float)
            err = np.nan_to_num(np.vstack([rate - np.array([s["lo"] for s in st], dtype=float),
                                           np.array([s["hi"] for s in st], dtype=float) - rate]), nan=0.0).clip(min=0)
            # a small horizontal offset per variant keeps coinciding curves and error bars apart
            x = np.arange(len(st)) + 0.05 * (i - (len(rows) - 1) / 2)
            ax.errorbar(x, rate, yerr=err, marker="o", ms=3, capsize=2, label=v, ls="--" if v == EXPERT else "-")
        names: list[dict[str, Any]] = next((res["stages"][v][t] for v in rows if res["stages"][v][t]), [])
        ax.set_xticks(range(len(names)), [s["name"] for s in names], rotation=40, ha="right", fontsize=7)
        ax.set_title(t, fontsize=9)
        ax.set_ylim(-0.02, 1.05)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("share of episodes that completed the stage")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _values(records: Sequence[Mapping[str, Any]], field: str, success: bool) -> np.ndarray:
    vals = [x for r in records if bool(r["success"]) == success
            for x in (r.get("per_step") or {}).get(field, []) if x is not None]
    arr = np.asarray(vals, dtype=float)
    return arr[np.isfinite(arr)]


def plot_histograms(records: Sequence[Mapping[str, Any]], rows: Sequence[str], field: str, *, xlabel: str,
                    threshold_key: str, path: Path) -> Path:
    """Per variant: histogram of a per-step value over steps of successful vs failed episodes."""
    plt = _plt()
    rows = [v for v in rows if v != EXPERT]  # the expert is not scored: no energies, no predictions
    fig, axes = plt.subplots(1, max(1, len(rows)), figsize=(3.2 * max(1, len(rows)), 3.0), squeeze=False)
    for ax, v in zip(axes[0], rows, strict=False):
        recs = [r for r in records if r["variant"] == v]
        ok, bad = _values(recs, field, True), _values(recs, field, False)
        both = np.concatenate([ok, bad])
        if both.size == 0:
            ax.text(0.5, 0.5, "no scored steps", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(v, fontsize=9)
            continue
        positive = bool(np.all(both > 0))
        # energies and discrepancies span decades: log-spaced bins when every value is positive
        if positive and both.max() / both.min() > 100:
            bins = np.geomspace(both.min(), both.max(), 40)
            ax.set_xscale("log")
        else:
            bins = np.linspace(both.min(), both.max() if both.max() > both.min() else both.min() + 1, 40)
        for arr, label, color in ((ok, "successful episodes", "tab:green"), (bad, "failed episodes", "tab:red")):
            if arr.size:
                ax.hist(arr, bins=bins, density=True, alpha=0.5, color=color, label=f"{label} ({arr.size} steps)")
        th = [float(r[threshold_key]) for r in recs if r.get(threshold_key) is not None]
        if th and math.isfinite(float(np.median(th))):
            ax.axvline(float(np.median(th)), color="k", ls="--", lw=1, label=f"{threshold_key} {np.median(th):.3g}")
        ax.set_title(v, fontsize=9)
        ax.set_xlabel(xlabel, fontsize=8)
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("density")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_plots(out: Path, res: Mapping[str, Any], records: Sequence[Mapping[str, Any]]) -> list[Path]:
    """Every figure of the report; returns their paths."""
    if not res["rows"]:
        return []
    return [
        plot_success(res, out / "success_by_task.png"),
        plot_stages(res, out / "stage_success.png"),
        plot_histograms(records, res["rows"], "energy", xlabel="E_feas of the executed segment",
                        threshold_key="tau_e", path=out / "energy_hist.png"),
        plot_histograms(records, res["rows"], "delta_norm", xlabel="||delta|| (normalized state units)",
                        threshold_key="tau_delta", path=out / "discrepancy_hist.png"),
    ]
