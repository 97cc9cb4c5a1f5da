"""eval.stats and the per-episode analysis helpers against hand-computed values and independent implementations."""

from __future__ import annotations

import json
import math
import random

import numpy as np
import pytest

from physreflect_ros.eval import stats
from physreflect_ros.eval.errors import EvalConfigError, EvalError
from physreflect_ros.eval.records import jsonable, make_jobs, read_episodes, repair_tail
from physreflect_ros.eval.report import episode_recovery
from physreflect_ros.eval.runner import parse_names, parse_seeds

# Wilson 95 %, by hand with z = 1.959964, z^2 = 3.841459:
#  7/10: p = 0.7, 1 + z^2/n = 1.3841459, center = (0.7 + 0.1920729) / 1.3841459 = 0.644494,
#        half = (1.959964 / 1.3841459) * sqrt(0.7 * 0.3 / 10 + 3.841459 / 400) = 1.416008 * 0.174939 = 0.247715
#        -> [0.396779, 0.892209]
#  0/10: center = 0.1920729 / 1.3841459 = 0.138766, half = 1.416008 * sqrt(3.841459 / 400) = 0.138767 -> [0, 0.277533]
# 10/10: the mirror image of 0/10 -> [0.722467, 1]
#  1/3:  1 + z^2/3 = 2.2804863, center = (1/3 + 0.6402432) / 2.2804863 = 0.426917,
#        half = (1.959964 / 2.2804863) * sqrt(2/27 + 3.841459/36) = 0.859451 * 0.425184 = 0.365425
#        -> [0.061492, 0.792342]
WILSON_BY_HAND = [
    (7, 10, 0.396779, 0.892209),
    (0, 10, 0.0, 0.277533),
    (10, 10, 0.722467, 1.0),
    (1, 3, 0.061492, 0.792342),
]


@pytest.mark.parametrize(("k", "n", "lo", "hi"), WILSON_BY_HAND)
def test_wilson_interval_matches_hand_computation(k: int, n: int, lo: float, hi: float) -> None:
    got = stats.wilson_interval(k, n)
    assert got == pytest.approx((lo, hi), abs=2e-5), f"Wilson {k}/{n}: expected [{lo}, {hi}], got {got}"


def test_wilson_bounds_are_exact_at_the_edges_and_nan_without_episodes() -> None:
    assert stats.wilson_interval(0, 10)[0] == 0.0
    assert stats.wilson_interval(10, 10)[1] == 1.0
    assert all(math.isnan(x) for x in stats.wilson_interval(0, 0))
    assert abs(stats.Z95 - 1.959964) < 1e-6


@pytest.mark.parametrize(("k", "n"), [(-1, 3), (4, 3), (0, -1)])
def test_wilson_rejects_impossible_counts(k: int, n: int) -> None:
    with pytest.raises(EvalError, match="successes"):
        stats.wilson_interval(k, n)


def test_proportion_cell() -> None:
    c = stats.proportion(7, 10)
    assert (c["successes"], c["n"], c["rate"]) == (7, 10, 0.7)
    assert (c["lo"], c["hi"]) == stats.wilson_interval(7, 10)


def _arms(n: int, p_ref: float, p_treated: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    ref = (rng.random(n) < p_ref).astype(float)
    # correlated pairs, like the same scene under two variants
    treated = np.where(rng.random(n) < 0.6, ref, (rng.random(n) < p_treated).astype(float))
    return treated, ref


def test_paired_bootstrap_identical_arms_give_a_zero_interval() -> None:
    treated, _ = _arms(50, 0.4, 0.6, 1)
    d = stats.paired_bootstrap_diff(treated, treated.copy())
    assert (d["diff"], d["lo"], d["hi"]) == (0.0, 0.0, 0.0)
    assert d["n_pairs"] == 50 and d["n_valid"] == stats.BOOTSTRAP_RESAMPLES
    assert stats.verdict(d["lo"], d["hi"]) == "not significant"


def test_paired_bootstrap_all_versus_nothing_is_certain() -> None:
    d = stats.paired_bootstrap_diff(np.ones(20), np.zeros(20))
    assert (d["diff"], d["lo"], d["hi"]) == (1.0, 1.0, 1.0)
    assert stats.verdict(d["lo"], d["hi"]) == "higher"


def test_paired_bootstrap_is_deterministic_antisymmetric_and_seeded() -> None:
    treated, ref = _arms(80, 0.3, 0.6, 2)
    a = stats.paired_bootstrap_diff(treated, ref)
    assert a == stats.paired_bootstrap_diff(treated, ref)
    b = stats.paired_bootstrap_diff(ref, treated)
    assert b["diff"] == pytest.approx(-a["diff"])
    assert (b["lo"], b["hi"]) == pytest.approx((-a["hi"], -a["lo"]))
    c = stats.paired_bootstrap_diff(treated, ref, seed=7)
    assert (c["lo"], c["hi"]) != (a["lo"], a["hi"])  # another seed: other replicates
    assert c["lo"] == pytest.approx(a["lo"], abs=0.03) and c["hi"] == pytest.approx(a["hi"], abs=0.03)


def _simple_paired_bootstrap(treated: list[float], ref: list[float], n_boot: int, seed: int) -> tuple[float, float]:
    """Textbook version: resample pair indices one replicate at a time, sort, read the 2.5/97.5 % order stats."""
    rnd = random.Random(seed)
    n = len(treated)
    diffs = []
    for _ in range(n_boot):
        idx = [rnd.randrange(n) for _ in range(n)]
        diffs.append(sum(treated[i] - ref[i] for i in idx) / n)
    diffs.sort()
    return diffs[int(0.025 * n_boot)], diffs[int(0.975 * n_boot) - 1]


def test_paired_bootstrap_agrees_with_an_independent_implementation() -> None:
    treated, ref = _arms(60, 0.35, 0.65, 3)
    d = stats.paired_bootstrap_diff(treated, ref)
    lo, hi = _simple_paired_bootstrap(treated.tolist(), ref.tolist(), 10_000, 11)
    # two Monte Carlo estimates of the same percentiles: one pair's step is 1/60 ~ 0.017
    assert d["lo"] == pytest.approx(lo, abs=0.02) and d["hi"] == pytest.approx(hi, abs=0.02), (d, lo, hi)
    assert d["diff"] == pytest.approx(float(np.mean(treated - ref)))
    # and with the normal approximation of the mean paired difference
    se = float(np.std(treated - ref, ddof=1) / math.sqrt(60))
    assert d["lo"] == pytest.approx(d["diff"] - 1.96 * se, abs=0.03)
    assert d["hi"] == pytest.approx(d["diff"] + 1.96 * se, abs=0.03)


def test_paired_bootstrap_pairs_items_a_shuffle_breaks_it() -> None:
    # strongly correlated arms: pairing removes the between-episode variance, so the paired CI is narrow
    rng = np.random.default_rng(4)
    ref = (rng.random(100) < 0.5).astype(float)
    treated = ref.copy()
    treated[:5] = 1.0
    paired = stats.paired_bootstrap_diff(treated, ref)
    unpaired = stats.paired_bootstrap_diff(treated, rng.permutation(ref))
    assert paired["hi"] - paired["lo"] < 0.5 * (unpaired["hi"] - unpaired["lo"])


def test_stratified_average_is_the_mean_of_per_task_rates() -> None:
    # task A 3/4, task B 1/2: the average over tasks is 0.625 (pooled would be 4/6)
    r = stats.bootstrap_rate([1, 1, 1, 0, 1, 0], None, ["A", "A", "A", "A", "B", "B"])
    assert r["value"] == pytest.approx(0.625)
    # resampling within tasks: A always 1, B always 0 -> every replicate is exactly 0.5
    r = stats.bootstrap_rate([1, 1, 1, 0, 0], None, ["A", "A", "A", "B", "B"])
    assert (r["value"], r["lo"], r["hi"]) == (0.5, 0.5, 0.5)
    # without strata the same data does vary
    r = stats.bootstrap_rate([1, 1, 1, 0, 0])
    assert r["lo"] < r["value"] < r["hi"]


def test_a_stratum_of_one_item_has_no_interval() -> None:
    # one episode per task: every replicate repeats it, a zero-width CI would claim certainty
    d = stats.paired_bootstrap_diff([1, 0, 1], [0, 0, 0], strata=["A", "B", "C"])
    assert d["diff"] == pytest.approx(2 / 3)
    assert math.isnan(d["lo"]) and math.isnan(d["hi"]) and stats.verdict(d["lo"], d["hi"]) == "undetermined"
    assert "fewer than 2" in d["note"]
    r = stats.bootstrap_rate([1, 0, 1, 1], None, ["A", "A", "B", "C"])
    assert r["value"] == pytest.approx((0.5 + 1 + 1) / 3) and math.isnan(r["lo"])


def test_ratio_of_sums_and_empty_denominators() -> None:
    r = stats.bootstrap_rate([1, 2, 0], [4, 4, 0])  # 3 / 8; the third item has no steps
    assert r["value"] == pytest.approx(3 / 8)
    d = stats.paired_bootstrap_diff([0, 0], [0, 0], [0, 0], [0, 0])
    assert math.isnan(d["diff"]) and d["n_valid"] == 0 and stats.verdict(d["lo"], d["hi"]) == "undetermined"
    with pytest.raises(EvalError, match="same length"):
        stats.paired_bootstrap_diff([1, 0], [1])


def test_describe_and_stage_rates() -> None:
    d = stats.describe([1.0, 2.0, None, float("nan"), 6.0])
    assert (d["mean"], d["median"], d["n"]) == (3.0, 2.0, 3)
    rows = stats.stage_rates(["a", "b"], [[True, False], [True, True], [False, False]])
    assert [(r["name"], r["successes"], r["n"]) for r in rows] == [("a", 2, 3), ("b", 1, 3)]
    assert (rows[1]["lo"], rows[1]["hi"]) == stats.wilson_interval(1, 3)


def test_episode_recovery_counts_by_hand() -> None:
    # steps:      0  1  2  3  4  5  6
    # discrepancy 1  1  0  0  1  0  0
    # stage adv.  0  0  0  1  0  0  0
    ps = {"discrepancy": [1, 1, 0, 0, 1, 0, 0], "stage_advanced": [0, 0, 0, 1, 0, 0, 0]}
    # window 2: step 0 sees steps 1-2 (no), step 1 sees 2-3 (yes), step 4 sees 5-6 (no)
    assert episode_recovery(ps, 2) == {"events": 3, "recovered": 1, "repeat_num": 1, "repeat_den": 3}
    # window 3: step 0 sees 1-3 (yes) too
    assert episode_recovery(ps, 3)["recovered"] == 2


def test_names_and_seeds_parsing() -> None:
    assert parse_names("all", ("a", "b"), "task") == ("a", "b")
    assert parse_names("b, a,b", ("a", "b"), "task") == ("b", "a")
    with pytest.raises(EvalConfigError, match="unknown task 'c'"):
        parse_names("a,c", ("a", "b"), "task")
    assert parse_seeds("1000") == (1000,)
    assert parse_seeds("1000,1001") == (1000, 1001)
    for bad in ("x", "", "-1"):
        with pytest.raises(EvalConfigError, match="seeds"):
            parse_seeds(bad)


def test_job_order_interleaves_variants() -> None:
    jobs = make_jobs(["t1", "t2"], ["base", "full"], [5, 6], 2, expert=True)
    assert len(jobs) == 2 * 3 * 2 * 2
    assert [j.variant for j in jobs[:3]] == ["base", "full", "expert"]
    assert len({j.key for j in jobs}) == len(jobs)


def test_log_tail_repair_and_reader(tmp_path) -> None:
    p = tmp_path / "episodes.jsonl"
    rec = {"task": "t", "variant": "v", "seed": 1, "episode": 0, "x": float("nan")}
    line = json.dumps(jsonable(rec), allow_nan=False)
    p.write_text(line + "\n" + line + "\n" + line.replace('"episode":0', '"episode":1')[:20])
    assert repair_tail(p) == 20
    assert p.read_text().endswith("\n")
    got = read_episodes(p)
    assert len(got.records) == 1 and got.duplicates == 1 and got.bad_lines == 0
    assert got.records[0]["x"] is None


def test_constants_match_their_sources() -> None:
    from physreflect_ros.cli import eval as cli_eval
    from physreflect_ros.core.selection import Variant
    from physreflect_ros.eval import records
    from physreflect_ros.sim.perception import TASK_NAMES

    assert records.TASKS == TASK_NAMES == cli_eval.TASKS
    assert records.VARIANTS == tuple(v.value for v in Variant) == cli_eval.VARIANTS
