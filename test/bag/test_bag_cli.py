"""`physreflect bag info` and `bag repair` on finalized, killed and truncated bags: no tracebacks."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from physreflect_ros.bag.reader import is_finalized
from physreflect_ros.bag.writer import BagWriter
from physreflect_ros.cli.main import main


def _bag(path: Path, n: int = 200) -> Path:
    with BagWriter(path, auto_flush=False) as w:
        for i in range(n):
            w.write_plain("/physreflect/guidance", "Guidance", {"step_id": i, "token": "slow_down"}, 100 + i)
            if i % 40 == 39:
                w.flush()
    return path


def test_info_on_finalized_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _bag(tmp_path / "ok")
    assert main(["bag", "info", str(bag), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["finalized"] is True and out["messages"] == 200
    assert out["topics"]["/physreflect/guidance"]["count"] == 200


def test_info_and_repair_on_truncated_bag(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _bag(tmp_path / "cut")
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 3])
    (bag / "metadata.yaml").unlink()
    assert main(["bag", "info", str(bag), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["finalized"] is False
    assert 0 < out["recoverable_messages"] < 200 and "truncated" in out["damage"]
    assert main(["bag", "repair", str(bag), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["recovered"] == out["recoverable_messages"]
    assert is_finalized(bag) and Path(rep["backup"]).exists()
    # repairing again is a no-op that says so
    assert main(["bag", "repair", str(bag)]) == 0
    assert "already finalized" in capsys.readouterr().out


def test_info_on_missing_path_is_a_clear_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bag", "info", str(tmp_path / "nope")]) == 1
    assert "no such bag" in capsys.readouterr().err
