"""The soak benchmark: its bookkeeping (growth per hour, hangs, losses) and one short run through a graph."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from physreflect_ros.graph.soak import SoakLog, format_soak, growth_per_hour


def test_growth_is_the_least_squares_slope_per_hour() -> None:
    assert growth_per_hour([(0.0, 100.0), (1800.0, 110.0), (3600.0, 120.0)]) == pytest.approx(20.0)
    # noise around a flat line is no growth
    assert abs(growth_per_hour([(0.0, 100.0), (600.0, 101.0), (1200.0, 99.0), (1800.0, 100.0)])) < 2.0
    assert growth_per_hour([(0.0, 1.0)]) is None and growth_per_hour([(5.0, 1.0), (5.0, 2.0)]) is None
    assert growth_per_hour([(0.0, None), (10.0, 3.0)]) is None


def test_summary_counts_hangs_losses_and_memory() -> None:
    log = SoakLog()
    log.sample(0.0, {"recorder": 100.0, "reflector": 300.0})
    for i in range(4):
        log.episode(success=i % 2 == 0)
    log.hang(5, 60.0, "episode 5 event 1 step 3")
    log.sample(3600.0, {"recorder": 113.2, "reflector": None})  # the reflector had gone
    s = log.summary(3600.0, {"physreflect/transition": {"written": 90, "published": 92, "lost": 2},
                             "physreflect/state": {"written": 100, "published": None, "lost": None}})
    assert s["episodes"] == 4 and s["successes"] == 2 and s["hangs"] == 1
    assert s["messages"] == 190 and s["lost"] == 2 and s["lost_per_topic"]["physreflect/state"] == 0
    assert s["memory"]["recorder"] == {"start_mb": 100.0, "end_mb": 113.2, "growth_mb_per_h": pytest.approx(13.2)}
    assert s["memory"]["reflector"]["growth_mb_per_h"] is None
    text = format_soak(s)
    assert "hang: episode 5" in text and "physreflect/transition 2" in text


@pytest.mark.graph
def test_a_short_soak_through_the_graph(ros_environ: dict[str, str]) -> None:
    out = subprocess.run([sys.executable, "-m", "physreflect_ros.cli.main", "bench", "soak", "--episodes", "8",
                          "--warmup", "2", "--sample-every", "3", "--max-steps", "6", "--json"],
                         env=ros_environ, capture_output=True, text=True, timeout=300, check=False)
    assert out.returncode == 0, out.stderr[-3000:] + out.stdout[-2000:]
    s = json.loads(out.stdout)
    assert s["episodes"] == 8 and s["hangs"] == 0 and s["lost"] == 0 and s["messages"] > 0
    assert {"arm_driver", "policy_sampler", "recorder"} <= set(s["memory"])
    assert all(m["start_mb"] and m["end_mb"] for m in s["memory"].values())
