"""Bags -> TransitionDataset: an expert episode written by the in-process runner streams back row for row."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.bag.dataset import LoadReport, find_bags, iter_transitions, load_bags, load_dataset
from physreflect_ros.bag.writer import BagWriter
from physreflect_ros.core.errors import DatasetError
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.graph.episode import run_episode
from physreflect_ros.sim.perception import STATE_SPEC


def _write_episode(bag: Path, task: str = "table_busy", seed: int = 3, episode_id: int = 7, steps: int = 25,
                   chunked: bool = False) -> list[dict]:
    recs: list[dict] = []
    with BagWriter(bag, auto_flush=False) as w:

        def sink(topic: str, typename: str, plain: dict, stamp: int) -> None:
            recs.append(plain)
            w.write_plain(topic, typename, plain, stamp)
            if chunked and len(recs) % 5 == 0:
                w.flush()

        run_episode(task, seed, source="expert", episode_id=episode_id, max_steps=steps, sink=sink)
    return recs


@pytest.fixture(scope="module")
def one_bag(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[dict]]:
    bag = tmp_path_factory.mktemp("bags") / "ep"
    return bag, _write_episode(bag)


def test_expert_episode_bag_to_dataset_counts_shapes_spec(one_bag: tuple[Path, list[dict]]) -> None:
    bag, recs = one_bag
    report = LoadReport()
    ds, rep = load_bags([bag], STATE_SPEC, report=report)
    assert rep is report and len(ds) == len(recs) == 25
    assert ds.states.shape == (25, STATE_SPEC.dim) and ds.actions.shape == (25, 7)
    assert ds.next_states.shape == ds.states.shape
    np.testing.assert_array_equal(ds.states, np.stack([r["s_t"] for r in recs]))
    np.testing.assert_array_equal(ds.actions, np.stack([r["actions"][:7] for r in recs]))
    np.testing.assert_array_equal(ds.next_states, np.stack([r["s_next"] for r in recs]))
    # consecutive steps of one episode: s_next of step t is s_t of step t+1
    np.testing.assert_array_equal(ds.next_states[:-1], ds.states[1:])
    assert ds.step_ids.tolist() == list(range(25)) and set(ds.episode_ids.tolist()) == {0}
    assert ds.instructions == (recs[0]["instruction"],)
    assert ds.segment_starts(8).size == 25 - 8 + 1
    assert rep.episodes[0].source_episode_id == 7 and rep.episodes[0].task == "table_busy"
    assert rep.bags[0].ok and rep.rows == 25
    assert all(r["layout_digest"] == STATE_SPEC.digest for r in iter_transitions(bag))


def test_other_layout_is_refused_not_mixed(one_bag: tuple[Path, list[dict]]) -> None:
    bag, _ = one_bag
    names = (*STATE_SPEC.field_names[:-1], "grasp.renamed")
    other = StateSpec(names, dict(STATE_SPEC.blocks))
    with pytest.raises(DatasetError, match="no usable transitions"):
        load_bags([bag], other)
    rep = LoadReport()
    with pytest.raises(DatasetError):
        load_bags([bag], other, report=rep)
    assert rep.bags[0].skipped_layout == 25


def test_several_bags_folder_of_bags_filters_and_npz(tmp_path: Path, one_bag: tuple[Path, list[dict]]) -> None:
    bag, _ = one_bag
    root = tmp_path / "root"
    _write_episode(root / "a", "shelf_insert", seed=1, episode_id=7, steps=12)
    _write_episode(root / "b", "part_assembly", seed=2, episode_id=7, steps=10)
    assert [p.name for p in find_bags([root])] == ["a", "b"]
    ds, _ = load_bags([root, bag], STATE_SPEC)
    # same source episode id in three bags -> three distinct episodes
    assert len(ds) == 12 + 10 + 25 and np.unique(ds.episode_ids).tolist() == [0, 1, 2]
    ds2, _ = load_bags([root], STATE_SPEC, tasks=["shelf_insert"])
    assert len(ds2) == 12
    # successful_only drops the (cut short, unsuccessful) episodes
    with pytest.raises(DatasetError):
        load_bags([root], STATE_SPEC, successful_only=True)
    ds2.save_npz(tmp_path / "x.npz", STATE_SPEC)
    both, spec = load_dataset([tmp_path / "x.npz", root / "b"], None)
    assert spec is not None and spec.digest == STATE_SPEC.digest
    assert len(both) == 22 and np.unique(both.episode_ids).size == 2


def test_truncated_bag_is_reported_and_skipped_not_fatal(tmp_path: Path, one_bag: tuple[Path, list[dict]]) -> None:
    good, _ = one_bag
    bad = tmp_path / "bad"
    _write_episode(bad, steps=30, chunked=True)
    mcap = next(bad.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    (bad / "metadata.yaml").unlink()
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "broken_0.mcap").write_bytes(b"not an mcap file at all")
    ds, rep = load_bags([good, bad, broken], STATE_SPEC)
    by = {Path(b.path).name: b for b in rep.bags}
    assert by["ep"].ok and not by["bad"].ok and not by["broken"].ok
    assert 0 < by["bad"].rows < 30 and by["broken"].rows == 0
    assert len(ds) == 25 + by["bad"].rows
    assert any("DAMAGED" in line for line in rep.lines())
