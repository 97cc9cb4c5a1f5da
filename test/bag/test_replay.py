"""Replay -> D_fail: exactly the transitions whose recorded ||delta|| exceeds tau_delta, streamed."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.bag.writer import BagWriter
from physreflect_ros.cli.main import main


@pytest.fixture(scope="module")
def failure_bags(tiny_models: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two feasibility-only (no_reflection) bags of short disturbed episodes."""
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.graph.factory import load_controller

    root = tmp_path_factory.mktemp("failbags")
    ctrl = load_controller(tiny_models, ExecutionConfig(variant="no_reflection"))
    for i, task in enumerate(("drawer_cycle", "part_assembly")):
        with BagWriter(root / task) as w:
            for e in range(2):
                run_episode(task, 100 + e, controller=ctrl, disturbances="strong", episode_id=10 * i + e,
                            max_steps=30, sink=w.write_plain)
    return root


def _independent_failures(root: Path, tau: float | None = None) -> set[tuple[str, int, int]]:
    """The same question answered with rosbags' own Reader, not our reader."""
    from rosbags.rosbag2 import Reader

    from physreflect_ros.bag.typestore import typestore

    store = typestore()
    out = set()
    for bag in sorted(p for p in root.iterdir() if p.is_dir()):
        with Reader(bag) as r:
            conns = [c for c in r.connections if c.msgtype == "physreflect_msgs/msg/Transition"]
            for _c, _t, raw in r.messages(connections=conns):
                m = store.deserialize_cdr(raw, "physreflect_msgs/msg/Transition")
                limit = m.tau_delta if tau is None else tau
                if len(m.delta) and not math.isnan(m.delta_norm) and m.delta_norm > limit:
                    out.add((str(bag), m.episode_id, m.step_id))
    return out


def _count(root: Path) -> int:
    from rosbags.rosbag2 import Reader

    n = 0
    for bag in sorted(p for p in root.iterdir() if p.is_dir()):
        with Reader(bag) as r:
            n += sum(c.msgcount for c in r.connections if c.msgtype == "physreflect_msgs/msg/Transition")
    return n


def _replayed(out: Path) -> set[tuple[str, int, int]]:
    rows = [json.loads(line) for line in (out / "index.jsonl").read_text().splitlines()]
    return {(r["bag"], r["episode_id"], r["step_id"]) for r in rows}


def test_replay_yields_exactly_the_failures(failure_bags: Path, tmp_path: Path) -> None:
    out = tmp_path / "d_fail"
    assert main(["replay", str(failure_bags), "--out", str(out), "--no-progress", "--shard-size", "7"]) == 0
    expected = _independent_failures(failure_bags)
    assert expected, "the disturbed episodes produced no discrepancy at all"
    assert _replayed(out) == expected
    report = json.loads((out / "report.json").read_text())
    assert report["failures"] == len(expected) and report["transitions"] == _count(failure_bags)
    shards = sorted(out.glob("part_*.npz"))
    assert len(shards) == math.ceil(len(expected) / 7)
    total = 0
    for s in shards:
        with np.load(s) as z:
            assert z["s_t"].shape[1] == 49 and z["a_fail"].shape[1] == 7 and z["delta"].shape[1] == 49
            assert np.all(z["delta_norm"] > z["tau_delta"])
            assert z["sim_state"].shape[1] > 5  # the simulator state travels for replay
            total += len(z["s_t"])
    assert total == len(expected)


def test_replay_with_an_explicit_tolerance(failure_bags: Path, tmp_path: Path) -> None:
    out = tmp_path / "d_fail_tau"
    assert main(["replay", str(failure_bags), "--out", str(out), "--tau-delta", "5.0", "--no-progress"]) == 0
    assert _replayed(out) == _independent_failures(failure_bags, tau=5.0)


def test_replay_is_deterministic(failure_bags: Path, tmp_path: Path) -> None:
    for name in ("a", "b"):
        assert main(["replay", str(failure_bags), "--out", str(tmp_path / name), "--no-progress"]) == 0
    assert (tmp_path / "a" / "index.jsonl").read_text() == (tmp_path / "b" / "index.jsonl").read_text()


def test_truncated_bag_is_reported_not_fatal(failure_bags: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    import shutil

    bags = tmp_path / "bags"
    shutil.copytree(failure_bags, bags)
    cut = bags / "part_assembly"
    mcap = next(cut.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    (cut / "metadata.yaml").unlink()
    out = tmp_path / "d_fail_cut"
    assert main(["replay", str(bags), "--out", str(out), "--no-progress", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    damaged = next(b for b in report["bags"] if b["bag"].endswith("part_assembly"))
    assert damaged["error"] and "truncated" in damaged["error"]
    intact = next(b for b in report["bags"] if b["bag"].endswith("drawer_cycle"))
    assert intact["error"] is None and intact["transitions"] > 0
