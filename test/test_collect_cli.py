"""`physreflect collect`: one tiny episode -> a bag whose transitions equal a direct run_episode call."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.bag.dataset import iter_transitions, load_bags
from physreflect_ros.bag.plain import plain_equal
from physreflect_ros.cli.collect import episode_seed, episode_source
from physreflect_ros.cli.main import main
from physreflect_ros.graph.episode import run_episode
from physreflect_ros.graph.records import comparable
from physreflect_ros.sim.perception import STATE_SPEC


def test_collect_one_episode_matches_the_runner(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "hq"
    rc = main(["collect", "--task", "part_assembly", "--kind", "hq", "--episodes", "1", "--out", str(out),
               "--seed", "4", "--no-progress", "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    s = summary["part_assembly"]
    assert s["episodes"] == 1 and s["success"] == 1 and s["by_source"] == {"expert": {"episodes": 1, "success": 1}}
    bag_recs = list(iter_transitions(out / "part_assembly"))
    assert len(bag_recs) == s["transitions"]
    direct: list[dict] = []
    run_episode("part_assembly", episode_seed(4, "part_assembly", 0, "hq"), source="expert",
                episode_id=4 * 100_000, sink=lambda t, n, p, st: direct.append(p))
    assert len(direct) == len(bag_recs)
    drop = ("header", "delta_norm", "tau_delta", "energy")  # NaN for expert steps (NaN != NaN)
    assert all(plain_equal(comparable(a, drop), comparable(b, drop)) for a, b in zip(direct, bag_recs, strict=True))
    assert all(np.isnan(r["energy"]) and np.isnan(r["delta_norm"]) for r in bag_recs)
    ds, rep = load_bags([out], STATE_SPEC)
    assert len(ds) == len(bag_recs) and rep.episodes[0].success
    # a second collect into the same folder is refused
    assert main(["collect", "--task", "part_assembly", "--episodes", "1", "--out", str(out), "--no-progress"]) == 1


def test_seeds_and_sources_are_deterministic_and_distinct() -> None:
    seeds = {episode_seed(0, t, e, k) for t in ("table_busy", "lid_open") for e in range(20) for k in ("hq", "mix")}
    assert len(seeds) == 80 and episode_seed(0, "lid_open", 3) == episode_seed(0, "lid_open", 3)
    assert episode_seed(1, "lid_open", 3) != episode_seed(0, "lid_open", 3)
    mix = [episode_source("mix", e, False) for e in range(6)]
    assert mix.count("expert") == 2 and mix.count("noisy_expert") == 4
    assert "policy" in [episode_source("mix", e, True) for e in range(3)]
    assert {episode_source("hq", e, True) for e in range(5)} == {"expert"}
    assert np.issubdtype(type(episode_seed(0, "lid_open", 0)), np.integer) or isinstance(episode_seed(0, "x", 0), int)
