"""Two evaluations of the same episodes, compared pair by pair (`physreflect compare A B`).

Each folder is an `physreflect eval --out` folder. Episodes are paired by (task, variant, seed,
episode), so the two runs saw the same scenes and disturbances and differ only in what their
settings change (for example `--perception camera` against the default). Per variant: both success
rates, their difference A - B with a paired percentile-bootstrap 95% CI stratified by task
(eval/stats.py), and the same per task.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from physreflect_ros.eval.errors import EvalConfigError
from physreflect_ros.eval.stats import paired_bootstrap_diff

EPISODES_FILE = "episodes.jsonl"


def _records(folder: Path) -> dict[tuple[str, str, int, int], dict[str, Any]]:
    path = Path(folder) / EPISODES_FILE
    if not path.is_file():
        msg = f"{path} not found: give the --out folder of a `physreflect eval` run"
        raise EvalConfigError(msg)
    out = {}
    lines = path.read_text().splitlines()
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
            out[(str(r["task"]), str(r["variant"]), int(r["seed"]), int(r["episode"]))] = r
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            if n < len(lines):  # a cut last line is what a killed run leaves
                msg = f"{path}:{n} is not an episode record"
                raise EvalConfigError(msg) from None
    return out


def compare(a: Path, b: Path, n_resamples: int = 10_000) -> dict[str, Any]:
    """Paired success differences A - B per variant (stratified by task) and per task."""
    ra, rb = _records(a), _records(b)
    shared = sorted(set(ra) & set(rb))
    if not shared:
        msg = f"{a} and {b} share no episode (task, variant, seed, episode)"
        raise EvalConfigError(msg)
    rows: list[dict[str, Any]] = []
    for variant in sorted({k[1] for k in shared}):
        keys = [k for k in shared if k[1] == variant]
        tasks = [k[0] for k in keys]
        sa = [float(ra[k]["success"]) for k in keys]
        sb = [float(rb[k]["success"]) for k in keys]
        d = paired_bootstrap_diff(sa, sb, strata=tasks, n_resamples=n_resamples)
        rows.append({"variant": variant, "task": "average", "n_pairs": len(keys), "a": d["treated"],
                     "b": d["reference"], "diff": d["diff"], "lo": d["lo"], "hi": d["hi"]})
        for task in sorted(set(tasks)):
            tk = [k for k in keys if k[0] == task]
            dt = paired_bootstrap_diff([float(ra[k]["success"]) for k in tk], [float(rb[k]["success"]) for k in tk],
                                       n_resamples=n_resamples)
            rows.append({"variant": variant, "task": task, "n_pairs": len(tk), "a": dt["treated"],
                         "b": dt["reference"], "diff": dt["diff"], "lo": dt["lo"], "hi": dt["hi"]})
    return {"a": str(a), "b": str(b), "pairs": len(shared), "only_a": len(set(ra) - set(rb)),
            "only_b": len(set(rb) - set(ra)), "rows": rows}


def format_table(res: dict[str, Any], names: Sequence[str] = ("A", "B")) -> str:
    """The comparison as a plain-text table."""
    a, b = names
    lines = [f"A = {res['a']}, B = {res['b']}: {res['pairs']} paired episodes "
             f"({res['only_a']} only in A, {res['only_b']} only in B)",
             f"{'variant':<18} {'task':<14} {'pairs':>5} {a:>7} {b:>7} {'A - B':>7}  95% CI (paired bootstrap)"]
    for r in res["rows"]:
        ci = "-" if r["lo"] != r["lo"] else f"[{100 * r['lo']:+.1f}, {100 * r['hi']:+.1f}]"
        lines.append(f"{r['variant']:<18} {r['task']:<14} {r['n_pairs']:>5} {100 * r['a']:>6.1f}% "
                     f"{100 * r['b']:>6.1f}% {100 * r['diff']:>+6.1f}  {ci}")
    return "\n".join(lines)
