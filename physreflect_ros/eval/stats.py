"""Interval estimates for the evaluation tables: Wilson intervals and (paired, stratified) bootstrap CIs.

Conventions used by every table and by the report:
- A success rate of one (task, variant) cell is k/n with the Wilson score interval at 95 %
  (z = Phi^-1(0.975) = 1.95996...). Wilson, unlike the normal approximation, stays inside [0, 1] and
  is not degenerate at 0/n or n/n, which matters for a policy that fails most episodes.
- A difference against `base` is a paired bootstrap: episodes are paired by (task, seed, episode
  index), i.e. the same scene, instruction and disturbance schedule under both variants; each
  replicate resamples *pairs* with replacement, so the between-episode difficulty cancels.
- The average over tasks is the unweighted mean of the per-task rates (every task counts the same,
  as in the paper's tables); its CI resamples episodes within each task (stratified bootstrap).
- Every bootstrap uses BOOTSTRAP_RESAMPLES = 10000 replicates, the percentile method (2.5th and
  97.5th percentile of the replicates, numpy's linear interpolation) and a fresh
  numpy.random.default_rng(seed) per call (default BOOTSTRAP_SEED), so a number never depends on
  which other numbers were computed before it.

Rates are ratios of sums (sum num / sum den) so one function covers success rates (den = 1 per
episode) and per-step rates pooled within a task (num = flagged steps, den = steps).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from statistics import NormalDist
from typing import Any

import numpy as np

from physreflect_ros.eval.errors import EvalError

Z95 = NormalDist().inv_cdf(0.975)
BOOTSTRAP_RESAMPLES = 10_000
BOOTSTRAP_SEED = 20_240_607
CI_LEVEL = 0.95
# a stratum of one item is the same item in every replicate: its CI would have zero width, which reads
# as certainty; with fewer items per stratum than this the CI is reported as undefined (NaN) instead
MIN_PER_STRATUM = 2
TOO_FEW = f"fewer than {MIN_PER_STRATUM} items in a stratum: no bootstrap CI"


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (NaNs when n = 0)."""
    if n < 0 or successes < 0 or successes > n:
        msg = f"need 0 <= successes <= n, got successes={successes}, n={n}"
        raise EvalError(msg)
    if n == 0:
        return math.nan, math.nan
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    center = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    # at 0/n and n/n the exact bound is 0 (1): center and half agree analytically, not in floating point
    lo = 0.0 if successes == 0 else max(0.0, center - half)
    hi = 1.0 if successes == n else min(1.0, center + half)
    return lo, hi


def proportion(successes: int, n: int) -> dict[str, Any]:
    """k, n, k/n and its Wilson 95 % interval as one table cell."""
    lo, hi = wilson_interval(successes, n)
    return {"successes": int(successes), "n": int(n), "rate": successes / n if n else math.nan, "lo": lo, "hi": hi}


def _as_float(x: Sequence[float] | np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(arr)):
        msg = f"{name} must be finite, got {arr[~np.isfinite(arr)][:3]}"
        raise EvalError(msg)
    return arr


def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    """num / den with NaN where den == 0 (no warning: an empty cell is expected, not an error)."""
    out = np.full(np.shape(num), math.nan)
    np.divide(num, den, out=out, where=den > 0)
    return out


def _macro(per_stratum: np.ndarray) -> np.ndarray:
    """Mean over axis 0 of the finite entries (NaN where none is finite), without nanmean's warning."""
    ok = np.isfinite(per_stratum)
    count = ok.sum(axis=0)
    total = np.where(ok, per_stratum, 0.0).sum(axis=0)
    return _ratio(total, count.astype(np.float64))


def _strata_members(strata: Sequence[Any] | None, n: int) -> list[np.ndarray]:
    if strata is None:
        return [np.arange(n)]
    labels = np.asarray([str(s) for s in strata])
    if labels.shape != (n,):
        msg = f"strata must have one label per item ({n}), got {labels.shape[0]}"
        raise EvalError(msg)
    # sorted labels: the replicates do not depend on the order the items came in per stratum label
    return [np.flatnonzero(labels == s) for s in sorted(set(labels.tolist()))]


def _percentiles(reps: np.ndarray) -> tuple[float, float, int]:
    valid = reps[np.isfinite(reps)]
    if valid.size == 0:
        return math.nan, math.nan, 0
    alpha = (1 - CI_LEVEL) / 2
    lo, hi = np.percentile(valid, [100 * alpha, 100 * (1 - alpha)])
    return float(lo), float(hi), int(valid.size)


def _check_lengths(*arrays: np.ndarray) -> int:
    n = arrays[0].shape[0]
    if any(a.shape[0] != n for a in arrays):
        msg = f"every array must have the same length, got {[a.shape[0] for a in arrays]}"
        raise EvalError(msg)
    return n


def bootstrap_rate(
    num: Sequence[float] | np.ndarray,
    den: Sequence[float] | np.ndarray | None = None,
    strata: Sequence[Any] | None = None,
    *,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """Mean over strata of sum(num)/sum(den) with a stratified percentile-bootstrap 95 % CI."""
    a = _as_float(num, "num")
    d = np.ones_like(a) if den is None else _as_float(den, "den")
    n = _check_lengths(a, d)
    members = _strata_members(strata, n)
    value = float(_macro(np.array([_ratio(a[m].sum(), d[m].sum()) for m in members])))
    if n == 0:
        return {"value": math.nan, "lo": math.nan, "hi": math.nan, "n": 0, "n_valid": 0, "note": "no items"}
    if min(m.size for m in members) < MIN_PER_STRATUM:
        return {"value": value, "lo": math.nan, "hi": math.nan, "n": n, "n_valid": 0, "note": TOO_FEW}
    rng = np.random.default_rng(seed)
    reps = np.empty((len(members), n_resamples))
    for s, m in enumerate(members):
        idx = m[rng.integers(0, m.size, size=(n_resamples, m.size))]
        reps[s] = _ratio(a[idx].sum(axis=1), d[idx].sum(axis=1))
    lo, hi, n_valid = _percentiles(_macro(reps))
    return {"value": value, "lo": lo, "hi": hi, "n": n, "n_valid": n_valid, "note": ""}


def paired_bootstrap_diff(
    treated_num: Sequence[float] | np.ndarray,
    reference_num: Sequence[float] | np.ndarray,
    treated_den: Sequence[float] | np.ndarray | None = None,
    reference_den: Sequence[float] | np.ndarray | None = None,
    strata: Sequence[Any] | None = None,
    *,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> dict[str, Any]:
    """Difference treated - reference of (macro-averaged) rates with a paired percentile-bootstrap 95 % CI.

    Item i of the treated arm is paired with item i of the reference arm; a replicate resamples the
    pairs (within each stratum when strata are given) and recomputes both rates on the same pairs.
    """
    tn = _as_float(treated_num, "treated_num")
    rn = _as_float(reference_num, "reference_num")
    td = np.ones_like(tn) if treated_den is None else _as_float(treated_den, "treated_den")
    rd = np.ones_like(rn) if reference_den is None else _as_float(reference_den, "reference_den")
    n = _check_lengths(tn, rn, td, rd)
    members = _strata_members(strata, n)
    t_val = float(_macro(np.array([_ratio(tn[m].sum(), td[m].sum()) for m in members])))
    r_val = float(_macro(np.array([_ratio(rn[m].sum(), rd[m].sum()) for m in members])))
    out: dict[str, Any] = {"treated": t_val, "reference": r_val, "diff": t_val - r_val, "n_pairs": n}
    if n == 0:
        out.update(diff=math.nan, lo=math.nan, hi=math.nan, n_valid=0, note="no pairs")
        return out
    if min(m.size for m in members) < MIN_PER_STRATUM:
        out.update(lo=math.nan, hi=math.nan, n_valid=0, note=TOO_FEW)
        return out
    rng = np.random.default_rng(seed)
    t_reps = np.empty((len(members), n_resamples))
    r_reps = np.empty((len(members), n_resamples))
    for s, m in enumerate(members):
        # one index draw for both arms: that is what makes the bootstrap paired
        idx = m[rng.integers(0, m.size, size=(n_resamples, m.size))]
        t_reps[s] = _ratio(tn[idx].sum(axis=1), td[idx].sum(axis=1))
        r_reps[s] = _ratio(rn[idx].sum(axis=1), rd[idx].sum(axis=1))
    lo, hi, n_valid = _percentiles(_macro(t_reps) - _macro(r_reps))
    out.update(lo=lo, hi=hi, n_valid=n_valid, note="" if n_valid else "the rate is undefined in every resample")
    return out


def verdict(lo: float, hi: float) -> str:
    """'higher', 'lower' or 'not significant' for a 95 % CI of a difference ('undetermined' when NaN)."""
    if math.isnan(lo) or math.isnan(hi):
        return "undetermined"
    if lo > 0:
        return "higher"
    if hi < 0:
        return "lower"
    return "not significant"


def describe(values: Sequence[float | None]) -> dict[str, Any]:
    """Mean, median, 95th percentile and count of the finite values (NaNs when there are none)."""
    arr = np.asarray([v for v in values if v is not None], dtype=np.float64)
    arr = arr[np.isfinite(arr)]
    if arr.size == 0:
        return {"mean": math.nan, "median": math.nan, "p95": math.nan, "n": 0}
    return {"mean": float(arr.mean()), "median": float(np.median(arr)), "p95": float(np.percentile(arr, 95)),
            "n": int(arr.size)}


def stage_rates(stage_names: Sequence[str], stages_done: Sequence[Sequence[bool]]) -> list[dict[str, Any]]:
    """Per stage: episodes that completed it, out of all episodes, with the Wilson interval."""
    n = len(stages_done)
    rows = []
    for i, name in enumerate(stage_names):
        k = sum(1 for done in stages_done if i < len(done) and bool(done[i]))
        rows.append({"stage": i, "name": name, **proportion(k, n)})
    return rows
