"""`physreflect compare`: two eval folders paired episode by episode."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from physreflect_ros.cli.main import main
from physreflect_ros.eval.compare import compare
from physreflect_ros.eval.errors import EvalConfigError


def _write(folder: Path, successes: dict[tuple[str, str, int], bool], tail: str = "") -> Path:
    folder.mkdir()
    lines = [json.dumps({"task": t, "variant": v, "seed": 556, "episode": e, "success": s})
             for (t, v, e), s in successes.items()]
    (folder / "episodes.jsonl").write_text("\n".join(lines) + "\n" + tail)
    return folder


def test_pairs_by_episode_and_reports_the_difference(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    keys = [(t, "base", e) for t in ("lid_open", "table_busy") for e in range(4)]
    a = _write(tmp_path / "a", {k: True for k in keys} | {("lid_open", "full", 0): True},
               tail='{"task": "lid_open", "varia')  # a cut last line (a killed run) is skipped
    b = _write(tmp_path / "b", {k: k[2] < 2 for k in keys})
    res = compare(a, b, n_resamples=2000)
    assert (res["pairs"], res["only_a"], res["only_b"]) == (8, 1, 0)
    avg = next(r for r in res["rows"] if r["variant"] == "base" and r["task"] == "average")
    assert (avg["a"], avg["b"], avg["diff"]) == (1.0, 0.5, 0.5)
    assert 0 < avg["lo"] <= avg["diff"] <= avg["hi"] <= 1.0
    assert main(["compare", str(a), str(b), "--bootstrap", "500"]) == 0
    assert "base               average" in capsys.readouterr().out


def test_refuses_folders_without_shared_episodes_or_records(tmp_path: Path) -> None:
    a = _write(tmp_path / "a", {("lid_open", "base", 0): True})
    b = _write(tmp_path / "b", {("lid_open", "base", 1): True})
    with pytest.raises(EvalConfigError, match="share no episode"):
        compare(a, b)
    with pytest.raises(EvalConfigError, match="not found"):
        compare(a, tmp_path / "nowhere")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "episodes.jsonl").write_text("not json\n" + (a / "episodes.jsonl").read_text())
    with pytest.raises(EvalConfigError, match=r"episodes\.jsonl:1 is not an episode record"):
        compare(tmp_path / "c", a)
    assert main(["compare", str(a), str(tmp_path / "nowhere")]) == 2
