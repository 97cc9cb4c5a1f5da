"""`physreflect collect`: one tiny episode -> a bag whose transitions equal a direct run_episode call."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.bag.dataset import iter_transitions, load_bags
from physreflect_ros.bag.plain import plain_equal
from physreflect_ros.cli.collect import episode_seed, episode_source, parse_max_steps, task_list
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


def test_max_steps_parses_caps_and_refuses_bad_ones() -> None:
    tasks = ["drawer_cycle", "lid_open", "table_busy"]
    assert parse_max_steps("0", tasks) == dict.fromkeys(tasks)
    assert parse_max_steps("100", tasks) == dict.fromkeys(tasks, 100)
    # a cap for a task this run does not collect is ignored, the others keep their own budget
    assert parse_max_steps("drawer_cycle=220, lid_open=240,part_assembly=50", tasks) == {
        "drawer_cycle": 220, "lid_open": 240, "table_busy": None}
    for bad, why in (("drawer=220", "unknown task 'drawer'"), ("-1", ">= 0"), ("ten", "0, N or task=N"),
                     ("lid_open=240,300", "0, N or task=N"), ("lid_open=", "0, N or task=N"),
                     ("table_busy=201", "above the task's own budget of 200")):
        with pytest.raises(ValueError, match=why):
            parse_max_steps(bad, tasks)


def test_task_list_takes_one_several_or_all(capsys: pytest.CaptureFixture[str]) -> None:
    """--task: a task id, ids joined by commas (in that order), or all; anything else names the problem."""
    assert task_list("lid_open") == ["lid_open"]
    assert task_list("lid_open, drawer_cycle") == ["lid_open", "drawer_cycle"]
    assert task_list("all") == ["table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly"]
    for bad, why in (("lid_open,drawer", "unknown task 'drawer'"), ("lid_open,lid_open", "names a task twice"),
                     ("", "unknown task ''")):
        assert task_list(bad) is None
        assert why in capsys.readouterr().err


def test_collect_max_steps_cuts_episodes_and_is_recorded(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "capped"
    rc = main(["collect", "--task", "part_assembly", "--kind", "hq", "--episodes", "1", "--out", str(out),
               "--seed", "4", "--max-steps", "part_assembly=12", "--no-progress", "--json"])
    assert rc == 0
    s = json.loads(capsys.readouterr().out)["part_assembly"]
    assert s["max_steps"] == 12 and s["transitions"] == 12 and s["success"] == 0
    assert len(list(iter_transitions(out / "part_assembly"))) == 12
    meta = (out / "part_assembly" / "metadata.yaml").read_text()
    assert '\\"max_steps\\": 12' in meta or '"max_steps": 12' in meta
    assert main(["collect", "--task", "part_assembly", "--episodes", "1", "--out", str(tmp_path / "x"),
                 "--max-steps", "part_assembly=999", "--no-progress"]) == 2
    assert "above the task's own budget" in capsys.readouterr().err
