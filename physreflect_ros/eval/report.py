"""Tables, results.json, CSVs and the Markdown report of an evaluation, all computed from the episode records.

analyze() is pure (records in, one JSON-ready dict out); write_all() writes
  results.json          everything below, plus the run's settings, machine and sessions
  success.csv           success per task x variant, Wilson 95 % CI (and the task average, bootstrap CI)
  vs_base.csv           difference in success vs base, paired bootstrap 95 % CI (per task and average)
  vs_full.csv           the same against full (the paper's ablation view: what removing a part costs)
  stages.csv            stage-wise success per task x variant x stage, Wilson 95 % CI
  counts.csv            resamples, reflections, discrepancies, infeasible/clamped steps, latency, wall time
  questions.csv         the metrics behind the paper's three questions, paired bootstrap 95 % CI
  report.md             the above as text, answering the questions from the measured numbers
and the figures of plots.py. No conclusion is written in advance: every sentence of the answers is
chosen by the sign of a measured difference and whether its CI excludes 0.
"""

from __future__ import annotations

import csv
import json
import math
import shlex
import time
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.eval.records import EXPERT, jsonable, record_key
from physreflect_ros.eval.stats import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    bootstrap_rate,
    describe,
    paired_bootstrap_diff,
    proportion,
    stage_rates,
    verdict,
)

RECOVERY_WINDOW = 20  # decision steps after a discrepancy in which a stage must complete to count as recovered
COUNT_METRICS = ("steps", "resamples", "reflections", "discrepancies", "infeasible_steps", "above_tau_e_steps",
                 "clamped_steps", "wall_s")
AVERAGE = "average"
SMALL_SAMPLE = 20  # episodes per cell below which the report calls its answers provisional

# the paper's questions: which pair isolates which mechanism (treated, reference)
Q1_PAIRS = (("no_reflection", "base"), ("full", "no_feasibility"))  # feasibility selection on vs off
Q2_PAIRS = (("full", "no_reflection"), ("no_feasibility", "base"))  # reflection on vs off
Q3_PAIRS = (("full", "base"),)  # both mechanisms vs neither


def episode_recovery(per_step: Mapping[str, Sequence[Any]], window: int = RECOVERY_WINDOW) -> dict[str, int]:
    """Discrepancy events of one episode, how many a stage completion followed within `window` steps,
    and how often a discrepancy step was directly followed by another (repeated failure)."""
    disc = [bool(x) for x in per_step.get("discrepancy", [])]
    adv = [bool(x) for x in per_step.get("stage_advanced", [])]
    n = len(disc)
    events = sum(disc)
    recovered = sum(1 for t in range(n) if disc[t] and any(adv[t + 1: t + 1 + window]))
    repeat_den = sum(1 for t in range(n - 1) if disc[t])
    repeat_num = sum(1 for t in range(n - 1) if disc[t] and disc[t + 1])
    return {"events": events, "recovered": recovered, "repeat_num": repeat_num, "repeat_den": repeat_den}


def _group(records: Sequence[Mapping[str, Any]]) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    out: dict[tuple[str, str], list[Mapping[str, Any]]] = defaultdict(list)
    for r in records:
        out[(str(r["task"]), str(r["variant"]))].append(r)
    return out


def _pair_key(r: Mapping[str, Any]) -> tuple[str, int, int]:
    return (str(r["task"]), int(r["seed"]), int(r["episode"]))


# per-episode (num, den) of every rate the questions compare; den 0 drops the episode from that rate
EpisodeRate = Callable[[Mapping[str, Any], int], tuple[float, float]]


def _rate_defs() -> dict[str, tuple[str, EpisodeRate]]:
    def rec(r: Mapping[str, Any], w: int) -> dict[str, int]:
        return episode_recovery(r.get("per_step") or {}, w)

    return {
        "success": ("episode success rate", lambda r, _w: (float(r["success"]), 1.0)),
        "above_tau_e_rate": ("share of executed segments with E_feas > tau_E",
                             lambda r, _w: (float(r["above_tau_e_steps"]), float(r["scored_steps"]))),
        "clamped_rate": ("share of steps the arm clamped (joint/velocity limits)",
                         lambda r, _w: (float(r["clamped_steps"]), float(r["steps"]))),
        "failed_rate": ("share of episodes ended by an irrecoverable failure",
                        lambda r, _w: (float(r["failed"]), 1.0)),
        "success_after_discrepancy": (
            "success rate of episodes with >= 1 detected discrepancy",
            lambda r, _w: (float(bool(r["success"]) and r["discrepancies"] > 0), float(r["discrepancies"] > 0))),
        "recovery_rate": ("share of discrepancies followed by a stage completion within the window",
                          lambda r, w: (float(rec(r, w)["recovered"]), float(rec(r, w)["events"]))),
        "repeat_rate": ("share of discrepancy steps directly followed by another discrepancy",
                        lambda r, w: (float(rec(r, w)["repeat_num"]), float(rec(r, w)["repeat_den"]))),
    }


RATE_DEFS = _rate_defs()


def _paired(recs_t: Sequence[Mapping[str, Any]], recs_r: Sequence[Mapping[str, Any]], metric: str, *, window: int,
            n_boot: int, seed: int) -> dict[str, Any]:
    """Paired bootstrap of metric(treated) - metric(reference) over the (task, seed, episode) pairs both have."""
    fn = RATE_DEFS[metric][1]
    ref = {_pair_key(r): r for r in recs_r}
    pairs = [(t, ref[_pair_key(t)]) for t in recs_t if _pair_key(t) in ref]
    tn, td, rn, rd = (np.array([fn(p[i], window)[j] for p in pairs], dtype=np.float64)
                      for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    strata = [str(p[0]["task"]) for p in pairs]
    res = paired_bootstrap_diff(tn, rn, td, rd, strata, n_resamples=n_boot, seed=seed)
    res["verdict"] = verdict(res["lo"], res["hi"])
    res["treated_den"], res["reference_den"] = float(td.sum()), float(rd.sum())
    return res


def analyze(records: Sequence[Mapping[str, Any]], config: Mapping[str, Any], *, n_boot: int = BOOTSTRAP_RESAMPLES,
            boot_seed: int = BOOTSTRAP_SEED, recovery_window: int = RECOVERY_WINDOW) -> dict[str, Any]:
    """Every table of the evaluation from its episode records (JSON-ready)."""
    tasks = [t for t in config["tasks"] if any(r["task"] == t for r in records)] or list(config["tasks"])
    rows = [v for v in [*config["variants"], EXPERT] if any(r["variant"] == v for r in records)]
    by = _group(records)
    expected = len(config["seeds"]) * int(config["episodes"])
    out: dict[str, Any] = {
        "tasks": tasks, "rows": rows, "episodes_per_cell": expected, "n_records": len(records),
        "bootstrap": {"n_resamples": n_boot, "seed": boot_seed, "method": "percentile", "ci": 0.95,
                      "paired_by": ["task", "seed", "episode"], "average": "unweighted mean over tasks, "
                      "episodes resampled within each task (stratified)"},
        "recovery_window_steps": recovery_window,
    }
    incomplete = {f"{t}/{v}": len(by.get((t, v), [])) for v in rows for t in tasks
                  if len(by.get((t, v), [])) != expected}
    out["incomplete_cells"] = incomplete

    # success per task x variant (Wilson), the task average (stratified bootstrap) and the pooled count
    success: dict[str, Any] = {}
    for v in rows:
        cells: dict[str, Any] = {}
        for t in tasks:
            rs = by.get((t, v), [])
            cells[t] = proportion(sum(bool(r["success"]) for r in rs), len(rs))
        allr = [r for t in tasks for r in by.get((t, v), [])]
        avg = bootstrap_rate([float(r["success"]) for r in allr], None, [r["task"] for r in allr],
                             n_resamples=n_boot, seed=boot_seed)
        cells[AVERAGE] = {"rate": avg["value"], "lo": avg["lo"], "hi": avg["hi"], "n": avg["n"],
                          "method": "stratified bootstrap"}
        cells["pooled"] = proportion(sum(bool(r["success"]) for r in allr), len(allr))
        success[v] = cells
    out["success"] = success

    # differences in success against base and against full (paired bootstrap)
    for ref_name, key in (("base", "vs_base"), ("full", "vs_full")):
        table: dict[str, Any] = {}
        if ref_name in rows:
            for v in rows:
                if v == ref_name:
                    continue
                cells = {}
                for t in tasks:
                    cells[t] = _paired(by.get((t, v), []), by.get((t, ref_name), []), "success",
                                       window=recovery_window, n_boot=n_boot, seed=boot_seed)
                allv = [r for t in tasks for r in by.get((t, v), [])]
                allref = [r for t in tasks for r in by.get((t, ref_name), [])]
                cells[AVERAGE] = _paired(allv, allref, "success", window=recovery_window, n_boot=n_boot,
                                          seed=boot_seed)
                table[v] = cells
        out[key] = table

    # stage-wise success
    stages: dict[str, Any] = {}
    for v in rows:
        stages[v] = {}
        for t in tasks:
            rs = by.get((t, v), [])
            names = list(rs[0]["stage_names"]) if rs else []
            stages[v][t] = stage_rates(names, [r["stages_done"] for r in rs])
    out["stages"] = stages

    # counts, latency and wall time per task x variant and over all tasks
    counts: dict[str, Any] = {}
    for v in rows:
        counts[v] = {}
        for t in [*tasks, "all"]:
            rs = [r for tt in tasks for r in by.get((tt, v), [])] if t == "all" else by.get((t, v), [])
            cell = {m: describe([float(r[m]) for r in rs]) for m in COUNT_METRICS}
            for lat in ("decision_ms", "step_period_ms"):
                per: list[Mapping[str, Any]] = [r[lat] for r in rs if r.get(lat)]
                n = sum(int(p["n"]) for p in per)
                cell[lat] = {
                    "mean": sum(float(p["mean"] or 0) * int(p["n"]) for p in per) / n if n else math.nan,
                    "median_of_episode_medians": describe([p["median"] for p in per])["median"],
                    "p95_of_episode_p95": describe([p["p95"] for p in per])["median"],
                    "n_steps": n,
                }
            counts[v][t] = cell
    out["counts"] = counts

    # the paper's three questions
    def question(pairs: Sequence[tuple[str, str]], metrics: Sequence[str]) -> list[dict[str, Any]]:
        res = []
        for treated, reference in pairs:
            if treated not in rows or reference not in rows:
                res.append({"treated": treated, "reference": reference, "missing": True})
                continue
            allt = [r for t in tasks for r in by.get((t, treated), [])]
            allr = [r for t in tasks for r in by.get((t, reference), [])]
            res.append({"treated": treated, "reference": reference, "missing": False, "metrics": {
                m: {"label": RATE_DEFS[m][0],
                    **_paired(allt, allr, m, window=recovery_window, n_boot=n_boot, seed=boot_seed)}
                for m in metrics}})
        return res

    out["questions"] = {
        "q1_feasibility": question(Q1_PAIRS, ("above_tau_e_rate", "clamped_rate", "failed_rate", "success")),
        "q2_reflection": question(Q2_PAIRS, ("success_after_discrepancy", "recovery_rate", "repeat_rate",
                                             "success")),
        "q3_combination": question(Q3_PAIRS, ("success",)),
    }
    return out


# ---------------------------------------------------------------------------------------------------
# text


def _pct(x: float | None, signed: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return f"{100 * x:+.1f}" if signed else f"{100 * x:.1f}"


def _ci(lo: float | None, hi: float | None, signed: bool = False) -> str:
    return f"[{_pct(lo, signed)}, {_pct(hi, signed)}]"


def _diff_text(d: Mapping[str, Any], treated: str, reference: str, label: str) -> str:
    """One sentence for a measured difference, worded by its CI (never decided in advance)."""
    v = d["verdict"]
    head = (f"{label[:1].upper()}{label[1:]}: {treated} {_pct(d['treated'])}% vs {reference} {_pct(d['reference'])}%, "
            f"difference {_pct(d['diff'], True)} points (95% CI {_ci(d['lo'], d['hi'], True)}, {d['n_pairs']} pairs")
    # a zero-width percentile CI means every resample gave the same value, not that the value is certain
    head += "; zero-width CI: no pair differs in a way a resample can change)" if (
        d["n_valid"] and d["lo"] == d["hi"]) else ")"
    if v == "higher":
        return f"{head}: higher under {treated}; the CI excludes 0."
    if v == "lower":
        return f"{head}: lower under {treated}; the CI excludes 0."
    if v == "not significant":
        return f"{head}: not significant: the CI includes 0."
    why = d.get("note") or "no episode where this rate is defined"
    return f"{head}: undetermined ({why})."


def _answers(q: Sequence[Mapping[str, Any]], answer: Callable[[str, str, Mapping[str, Any]], list[str]]) -> list[str]:
    """The lines answering one question: per comparison `answer(treated, reference, metrics)`, or a
    note when the run lacks one of its variants."""
    lines = []
    for item in q:
        t, r = item["treated"], item["reference"]
        if item["missing"]:
            lines.append(f"- {t} vs {r}: not answered, the run does not include both variants.")
            continue
        lines += answer(t, r, item["metrics"])
    return lines


def _diff_lines(m: Mapping[str, Any], t: str, r: str, keys: Sequence[str]) -> list[str]:
    return [f"  - {_diff_text(m[k], t, r, m[k]['label'])}" for k in keys]


def _answer_q1(q: Sequence[Mapping[str, Any]]) -> list[str]:
    def answer(t: str, r: str, m: Mapping[str, Any]) -> list[str]:
        word = {"lower": "reduced", "higher": "increased", "not significant": "made no measurable difference to",
                "undetermined": "could not be assessed (no CI) on"}[m["above_tau_e_rate"]["verdict"]]
        s = f"Feasibility selection ({t} vs {r}) {word} the share of executed segments above tau_E"
        return [f"- {s}.", *_diff_lines(m, t, r, ("above_tau_e_rate", "clamped_rate", "failed_rate", "success"))]

    return _answers(q, answer)


def _answer_q2(q: Sequence[Mapping[str, Any]]) -> list[str]:
    def answer(t: str, r: str, m: Mapping[str, Any]) -> list[str]:
        rec, succ = m["recovery_rate"], m["success_after_discrepancy"]
        better = [k for k, d in (("recovery", rec), ("success after a discrepancy", succ)) if d["verdict"] == "higher"]
        worse = [k for k, d in (("recovery", rec), ("success after a discrepancy", succ)) if d["verdict"] == "lower"]
        if better and not worse:
            s = f"Reflection ({t} vs {r}) improved {' and '.join(better)}"
        elif worse and not better:
            s = f"Reflection ({t} vs {r}) worsened {' and '.join(worse)}"
        elif better and worse:
            s = f"Reflection ({t} vs {r}) gave mixed results (better: {', '.join(better)}; worse: {', '.join(worse)})"
        elif all(d["verdict"] == "undetermined" for d in (rec, succ)):
            s = f"Reflection ({t} vs {r}): the effect on recovery could not be assessed (no CI)"
        else:
            s = f"Reflection ({t} vs {r}) showed no measurable effect on recovery after a detected discrepancy"
        return [f"- {s}.", *_diff_lines(m, t, r, ("success_after_discrepancy", "recovery_rate", "repeat_rate"))]

    return _answers(q, answer)


def _answer_q3(q: Sequence[Mapping[str, Any]], success: Mapping[str, Any]) -> list[str]:
    def answer(t: str, r: str, m: Mapping[str, Any]) -> list[str]:
        d = m["success"]
        word = {"higher": "improved", "lower": "reduced", "not significant": "did not measurably change",
                "undetermined": "could not be compared on"}[d["verdict"]]
        lines = [f"- The combination ({t} vs {r}) {word} average task success.",
                 f"  - {_diff_text(d, t, r, 'average episode success over tasks')}"]
        base = success.get(r, {}).get(AVERAGE, {}).get("rate", math.nan)
        if isinstance(base, float) and not math.isnan(base) and base < 0.15:
            lines.append(f"- Caveat: {r} succeeds in {_pct(base)}% of episodes on average; near the floor "
                         "a difference is hard to detect and a non-significant result is weak evidence either way.")
        return lines

    return _answers(q, answer)


def _cell(c: Mapping[str, Any]) -> str:
    return f"{_pct(c['rate'])} {_ci(c['lo'], c['hi'])}"


def _md_table(header: Sequence[str], body: Sequence[Sequence[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header),
            *["| " + " | ".join(row) + " |" for row in body]]


def render_markdown(res: Mapping[str, Any], meta: Mapping[str, Any], figures: Sequence[str]) -> str:
    """report.md: command, seeds, machine, wall time, tables and the answers to the paper's questions."""
    cfg = meta["config"]
    tasks, rows = res["tasks"], res["rows"]
    lines = [f"# Evaluation report: {Path(cfg['out']).name}", ""]
    lines += ["## Run", "", f"- Command: `{meta['command']}`",
              f"- Tasks: {', '.join(cfg['tasks'])}; variants: {', '.join(cfg['variants'])}"
              f"{' + scripted expert' if cfg['expert'] else ''}",
              f"- Base seeds: {', '.join(map(str, cfg['seeds']))}; {cfg['episodes']} episodes per seed, "
              f"i.e. {res['episodes_per_cell']} episodes per task x variant; episode e of seed s of task T runs "
              "sim seed graph.episode.episode_seed(s, T, e), the same for every variant (paired)",
              f"- Disturbances: {cfg['disturb']}; step cap: {cfg['max_steps'] or 'task default'}; mode: {cfg['mode']}; "
              + (f"Ray tasks on {cfg['ray']}" if cfg.get("ray") else f"workers: {cfg['workers']}"),
              f"- Models: {cfg['models']} (sha256 " + ", ".join(f"{k} {v[:12]}" for k, v in
                                                              meta["checkpoints"].items()) + ")"]
    if cfg.get("execution"):
        files = ", ".join(cfg.get("params_files") or []) or "none"
        lines.append("- Decision parameters in force (params/<node>.yaml, then --params: " + files + "): "
                     + ", ".join(f"{k} {v}" for k, v in cfg["execution"].items()))
    git = meta.get("git") or {}
    if git:
        lines.append(f"- Code: commit {git['commit'][:12]}{' with local changes' if git['dirty'] else ''}")
    m = meta["machine"]
    lines.append(f"- Machine: {m.get('platform')}, {m.get('cpu_model') or m.get('processor') or m.get('machine')}, "
                 f"{m.get('cpu_count')} cores ({m.get('cpus_usable')} usable), Python {m.get('python')}, "
                 f"torch {m.get('torch', '?')}, MuJoCo {m.get('mujoco', '?')}")
    sess = meta["sessions"]
    written = meta.get("written") or time.strftime("%Y-%m-%dT%H:%M:%S%z")
    lines.append(f"- Wall time: {sum(float(s['wall_s']) for s in sess):.0f} s over {len(sess)} session(s) "
                 f"({sum(int(s['run']) for s in sess)} episodes run); report written {written}")
    lines.append(f"- Episodes: {res['n_records']} records" + (
        f"; INCOMPLETE cells (episodes found): {res['incomplete_cells']}" if res["incomplete_cells"] else ""))
    b = res["bootstrap"]
    lines += [f"- Statistics: Wilson 95% intervals per cell; differences by paired bootstrap over (task, seed, "
              f"episode) pairs, {b['n_resamples']} resamples, percentile method, numpy default_rng({b['seed']}); "
              "task averages are unweighted means over tasks with CIs from resampling episodes within each task. "
              f"Recovery window: {res['recovery_window_steps']} decision steps.", ""]

    lines += ["## Answers to the paper's questions", ""]
    if res["episodes_per_cell"] < SMALL_SAMPLE:
        lines += [f"With {res['episodes_per_cell']} episode(s) per task and variant these answers are provisional: "
                  "intervals are wide, and a percentile bootstrap on so few pairs understates its own uncertainty.",
                  ""]
    lines += ["1. Does feasibility-aware selection reduce physically infeasible or unstable actions?", ""]
    lines += _answer_q1(res["questions"]["q1_feasibility"])
    lines += ["", "2. Does reflection help recover after a discrepancy between predicted and observed transitions?",
              ""]
    lines += _answer_q2(res["questions"]["q2_reflection"])
    lines += ["", "3. Does the combination improve overall task success?", ""]
    lines += _answer_q3(res["questions"]["q3_combination"], res["success"])
    lines += [""]

    lines += ["## Success rate (%) per task, Wilson 95% CI", ""]
    body = [[v, *(_cell(res["success"][v][t]) for t in tasks), _cell(res["success"][v][AVERAGE]),
             _cell(res["success"][v]["pooled"])] for v in rows]
    lines += _md_table(["variant", *tasks, "average (bootstrap CI)", "pooled (Wilson)"], body)
    lines += ["", "The bootstrap CI of the average has zero width when every episode of a variant has the same "
              "outcome; the pooled Wilson interval (all episodes of the variant as one count) does not."]
    for key, ref in (("vs_base", "base"), ("vs_full", "full")):
        if res[key]:
            lines += ["", f"## Difference in success vs {ref} (points), paired bootstrap 95% CI", ""]
            body = [[v, *(f"{_pct(c['diff'], True)} {_ci(c['lo'], c['hi'], True)}" + ("*" if c["verdict"] in
                                                                                       ("higher", "lower") else "")
                          for c in (res[key][v][t] for t in [*tasks, AVERAGE]))] for v in res[key]]
            lines += _md_table(["variant", *tasks, AVERAGE], body)
            lines += ["", "\\* the CI excludes 0."]
    lines += ["", "## Stage-wise success (%), Wilson 95% CI", ""]
    for t in tasks:
        stage_names = [s["name"] for s in next((res["stages"][v][t] for v in rows if res["stages"][v][t]), [])]
        lines += [f"### {t}", ""]
        body = [[v, *(_cell(s) for s in res["stages"][v][t])] for v in rows]
        lines += [*_md_table(["variant", *stage_names], body), ""]
    lines += ["## Counts, latency and wall time per episode (all tasks)", ""]
    body = []
    for v in rows:
        c = res["counts"][v]["all"]
        lat = c["decision_ms"] if c["decision_ms"]["n_steps"] else c["step_period_ms"]
        body.append([v, *(f"{c[k]['mean']:.1f} / {c[k]['median']:.0f}" for k in COUNT_METRICS[:-1]),
                     f"{lat['median_of_episode_medians']:.2f}" if lat["n_steps"] else "n/a",
                     f"{c['wall_s']['mean']:.2f} / {c['wall_s']['median']:.2f}"])
    lines += _md_table(["variant", *(f"{k} mean / median" for k in COUNT_METRICS[:-1]),
                        "decision ms (median)", "wall s mean / median"], body)
    lines += ["", "Decision ms: median over episodes of each episode's median decision time (sample, score, "
              "select); in --graph mode the time between consecutive Transitions instead. infeasible_steps: "
              "executed after the selector fell back (relax/hold), so 0 by construction for variants without "
              "selection; above_tau_e_steps: executed segments whose E_feas exceeded tau_E, for every variant.", ""]
    if figures:
        lines += ["## Figures", ""] + [f"![{Path(f).stem}]({Path(f).name})" for f in figures] + [""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------
# files


def _write_csv(path: Path, header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in rows:
            w.writerow(["" if (isinstance(x, float) and math.isnan(x)) or x is None else x for x in row])


def write_csvs(out: Path, res: Mapping[str, Any]) -> list[Path]:
    """One CSV per table; returns their paths."""
    tasks, rows = res["tasks"], res["rows"]
    paths = []
    p = out / "success.csv"
    body: list[list[Any]] = []
    for v in rows:
        for t in tasks:
            c = res["success"][v][t]
            body.append([t, v, c["successes"], c["n"], c["rate"], c["lo"], c["hi"], "wilson"])
        c = res["success"][v][AVERAGE]
        body.append([AVERAGE, v, "", c["n"], c["rate"], c["lo"], c["hi"], "stratified_bootstrap"])
        c = res["success"][v]["pooled"]
        body.append(["pooled", v, c["successes"], c["n"], c["rate"], c["lo"], c["hi"], "wilson"])
    _write_csv(p, ["task", "variant", "successes", "episodes", "rate", "ci_lo", "ci_hi", "ci_method"], body)
    paths.append(p)
    for key in ("vs_base", "vs_full"):
        p = out / f"{key}.csv"
        body = [[t, v, c["treated"], c["reference"], c["diff"], c["lo"], c["hi"], c["n_pairs"], c["verdict"]]
                for v, cells in res[key].items() for t, c in cells.items()]
        _write_csv(p, ["task", "variant", "rate", "reference_rate", "diff", "ci_lo", "ci_hi", "n_pairs", "verdict"],
                   body)
        paths.append(p)
    p = out / "stages.csv"
    body = [[t, v, s["stage"], s["name"], s["successes"], s["n"], s["rate"], s["lo"], s["hi"]]
            for v in rows for t in tasks for s in res["stages"][v][t]]
    _write_csv(p, ["task", "variant", "stage", "stage_name", "successes", "episodes", "rate", "ci_lo", "ci_hi"], body)
    paths.append(p)
    p = out / "counts.csv"
    head = ["task", "variant", *(f"{m}_{s}" for m in COUNT_METRICS for s in ("mean", "median")),
            "decision_ms_mean", "decision_ms_median", "decision_ms_p95", "step_period_ms_median"]
    body = []
    for v in rows:
        for t, c in res["counts"][v].items():
            body.append([t, v, *(c[m][s] for m in COUNT_METRICS for s in ("mean", "median")),
                         c["decision_ms"]["mean"], c["decision_ms"]["median_of_episode_medians"],
                         c["decision_ms"]["p95_of_episode_p95"], c["step_period_ms"]["median_of_episode_medians"]])
    _write_csv(p, head, body)
    paths.append(p)
    p = out / "questions.csv"
    body = []
    for q, items in res["questions"].items():
        for item in items:
            for m, d in (item.get("metrics") or {}).items():
                body.append([q, item["treated"], item["reference"], m, d["treated"], d["reference"], d["diff"],
                             d["lo"], d["hi"], d["n_pairs"], d["verdict"]])
    _write_csv(p, ["question", "treated", "reference", "metric", "treated_value", "reference_value", "diff",
                   "ci_lo", "ci_hi", "n_pairs", "verdict"], body)
    paths.append(p)
    return paths


def write_all(out: Path, records: Sequence[Mapping[str, Any]], meta: Mapping[str, Any], *,
              n_boot: int = BOOTSTRAP_RESAMPLES, boot_seed: int = BOOTSTRAP_SEED,
              recovery_window: int = RECOVERY_WINDOW, plots: bool = True) -> dict[str, Any]:
    """Analyze the records and write results.json, the CSVs, the figures and report.md into out."""
    out.mkdir(parents=True, exist_ok=True)
    res = analyze(records, meta["config"], n_boot=n_boot, boot_seed=boot_seed, recovery_window=recovery_window)
    meta = {**meta, "written": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    figures: list[str] = []
    if plots:
        from physreflect_ros.eval.plots import write_plots

        figures = [str(p) for p in write_plots(out, res, records)]
    csvs = write_csvs(out, res)
    doc = {**meta, "results": res, "files": {"csv": [p.name for p in csvs], "figures": [Path(f).name for f in figures]},
           "episode_keys": [list(record_key(r)) for r in records]}
    (out / "results.json").write_text(json.dumps(jsonable(doc), indent=1, allow_nan=False) + "\n")
    (out / "report.md").write_text(render_markdown(res, meta, figures))
    return doc


def command_line(argv: Sequence[str]) -> str:
    """The exact command as a shell would take it."""
    return "physreflect eval " + shlex.join(list(argv))
