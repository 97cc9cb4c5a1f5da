"""The committed Foxglove layout is the generated one, and every topic it names is one the graph publishes."""

from __future__ import annotations

import json
import re
from pathlib import Path

from physreflect_ros.monitor.foxglove_bridge import SUMMARY_TOPIC
from physreflect_ros.monitor.layout import layout_json
from physreflect_ros.nodes.recorder import GRAPH_TOPICS

LAYOUT = Path(__file__).resolve().parents[2] / "foxglove" / "physreflect_layout.json"


def test_committed_layout_is_up_to_date() -> None:
    assert LAYOUT.read_text() == layout_json(), "regenerate: python -m physreflect_ros.monitor.layout > " + str(LAYOUT)


def test_layout_names_only_our_topics_and_fields() -> None:
    text = LAYOUT.read_text()
    json.loads(text)
    known = {"/" + t for t in GRAPH_TOPICS} | {SUMMARY_TOPIC}
    paths = set(re.findall(r'"(/physreflect/[a-z_/]+)(?:\.[a-z_]+)?"', text))
    assert paths and paths <= known, paths - known
    msg_dir = Path(__file__).resolve().parents[2] / "msg_defs" / "msg"
    fields = {"energy": "EnergyReport", "transition": "Transition", "guidance": "Guidance",
              "candidates": "CandidateSet"}
    for topic, field in re.findall(r'"/physreflect/([a-z_]+)\.([a-z_]+)"', text):
        definition = (msg_dir / f"{fields[topic]}.msg").read_text()
        assert re.search(rf"^\S+ {field}\b", definition, re.M), (topic, field)


def test_our_bags_carry_what_foxglove_decodes_and_what_the_layout_plots() -> None:
    from mcap.reader import make_reader

    mcap = next((LAYOUT.parents[1] / "bags" / "reference").glob("*.mcap"))
    with mcap.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    channels = {c.topic: c for c in summary.channels.values()}
    assert all(c.message_encoding == "cdr" for c in channels.values())
    assert all(summary.schemas[c.schema_id].encoding == "ros2msg" for c in channels.values())
    plotted = set(re.findall(r'"(/physreflect/[a-z_]+)\.[a-z_]+"', LAYOUT.read_text()))
    assert plotted <= set(channels), plotted - set(channels)
