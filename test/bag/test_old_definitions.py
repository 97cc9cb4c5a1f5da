"""A bag recorded before a message grew a field stays readable: each message decodes with the
definition its bag recorded (bags/reference predates EpisodeStatus.run_token and EpisodeCommand.preempt)."""

from __future__ import annotations

from pathlib import Path

import pytest

from physreflect_ros.bag.plain import from_rosbags
from physreflect_ros.bag.reader import iter_messages
from physreflect_ros.bag.typestore import store_for, typestore

REFERENCE = Path(__file__).resolve().parents[2] / "bags" / "reference"
STATUS = "physreflect_msgs/msg/EpisodeStatus"
COMMAND = "physreflect_msgs/msg/EpisodeCommand"


def test_messages_of_an_older_definition_decode_as_recorded() -> None:
    msgs = [m for m in iter_messages(REFERENCE) if m.typename in (STATUS, COMMAND)]
    assert {m.typename for m in msgs} == {STATUS, COMMAND}
    ours = typestore()
    assert "run_token" in [f[0] for f in ours.fielddefs[STATUS][1]]
    for m in msgs:
        st = store_for(m)
        assert st is not ours  # the bag's own definitions, which lack run_token
        plain = from_rosbags(st.deserialize_cdr(m.data, m.typename), st)
        assert "run_token" not in plain and plain["episode_id"] >= 0
    with pytest.raises(Exception):  # noqa: B017  (what reading them with today's definition did)
        for m in msgs:
            ours.deserialize_cdr(m.data, m.typename)


def test_messages_of_todays_definition_use_ours() -> None:
    m = next(m for m in iter_messages(REFERENCE) if m.typename == "physreflect_msgs/msg/Transition")
    assert store_for(m) is typestore()


def test_export_of_an_old_bag_keeps_its_episode_statuses(tmp_path: Path) -> None:
    import csv

    from physreflect_ros.cli.main import main

    out = tmp_path / "status.csv"
    assert main(["bag", "export", str(REFERENCE), "--topic", "/physreflect/episode_status", "--out", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 6 and "run_token" not in rows[0] and rows[-1]["termination_reason"] != ""
