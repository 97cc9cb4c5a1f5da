"""`physreflect bag plot`, `bag export` and `bag info` on the committed reference bag and on a truncated copy."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.image as mpimg
import pytest

from physreflect_ros.bag.reader import ReadReport, iter_messages
from physreflect_ros.cli.main import main

REFERENCE = Path(__file__).resolve().parents[2] / "bags" / "reference"
ENERGY = "/physreflect/energy"
TRANSITION = "/physreflect/transition"


def _counts(path: Path) -> dict[str, int]:
    rep = ReadReport(path)
    for _ in iter_messages(path, report=rep):
        pass
    return rep.per_topic


def _truncated(tmp_path: Path, fraction: float = 0.6) -> Path:
    bag = tmp_path / "cut"
    shutil.copytree(REFERENCE, bag)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * fraction)])
    (bag / "metadata.yaml").unlink()
    return bag


def test_reference_bag_is_small_finalized_and_has_stage_changes(capsys: pytest.CaptureFixture[str]) -> None:
    size = sum(f.stat().st_size for f in REFERENCE.iterdir())
    assert size < 2_000_000
    assert main(["bag", "info", str(REFERENCE), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["finalized"] and info["damage"] is None
    assert [e["episode_id"] for e in info["episodes"]] == [1] and info["episodes"][0]["steps"] == 60
    assert all(v.get("lost") == 0 for v in info["topics"].values())


def test_plot_writes_a_png_with_one_column_per_episode(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "plot.png"
    assert main(["bag", "plot", str(REFERENCE), "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    img = mpimg.imread(out)
    assert img.shape[0] > 600 and img.shape[1] > 1000  # a readable size
    assert img[..., :3].std() > 0.05  # not blank
    ep = res["per_episode"]["1"]
    assert ep["steps"] == 60 and ep["guidance"] > 0 and ep["stages"] >= 2
    # a chosen episode, and an unknown one is a clear error
    assert main(["bag", "plot", str(REFERENCE), "--out", str(tmp_path / "one.svg"), "--episode", "1"]) == 0
    assert (tmp_path / "one.svg").read_text().startswith("<?xml")
    capsys.readouterr()
    assert main(["bag", "plot", str(REFERENCE), "--out", str(tmp_path / "x.png"), "--episode", "7"]) == 1
    assert "the bag has: 1" in capsys.readouterr().err


def test_plot_of_a_truncated_bag_plots_what_is_recoverable(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _truncated(tmp_path)
    assert main(["bag", "plot", str(bag), "--out", str(tmp_path / "cut.png"), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["damage"] and 0 < res["per_episode"]["1"]["steps"] < 60


def test_info_on_a_truncated_bag_says_not_finalized_and_how_much_is_recoverable(tmp_path: Path) -> None:
    bag = _truncated(tmp_path)
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run([str(exe), "bag", "info", str(bag)], capture_output=True, text=True, timeout=60, check=False)
    assert proc.returncode == 0 and "Traceback" not in proc.stderr + proc.stdout
    assert "NOT finalized" in proc.stdout and "recoverable:" in proc.stdout and "bag repair" in proc.stdout
    js = json.loads(subprocess.run([str(exe), "bag", "info", str(bag), "--json"], capture_output=True, text=True,
                                   timeout=60, check=True).stdout)
    assert js["finalized"] is False and "truncated" in js["damage"]
    assert 0 < js["recoverable_messages"] < sum(_counts(REFERENCE).values())
    assert 0 < js["recoverable_bytes"] < js["bytes"]


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_export_one_topic(tmp_path: Path, fmt: str, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / f"energy.{fmt}"
    assert main(["bag", "export", str(REFERENCE), "--topic", ENERGY, "--format", fmt, "--out", str(out),
                 "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    n = _counts(REFERENCE)[ENERGY]
    assert res["rows"] == n
    if fmt == "csv":
        with out.open() as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == n and {"log_time_ns", "header.stamp.sec", "min_energy", "energies"} <= set(rows[0])
        energies = json.loads(rows[0]["energies"])
        assert min(energies) == pytest.approx(float(rows[0]["min_energy"]), rel=1e-6)
    else:
        import pyarrow.parquet as pq

        table = pq.read_table(out)
        assert table.num_rows == n
        col = table.column("energies").to_pylist()
        mins = table.column("min_energy").to_pylist()
        assert all(min(e) == pytest.approx(m, rel=1e-6) for e, m in zip(col, mins, strict=True))


def test_export_default_name_relative_topic_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = tmp_path / "ref"
    shutil.copytree(REFERENCE, bag)
    assert main(["bag", "export", str(bag), "--topic", "physreflect/transition"]) == 0
    assert "60 rows" in capsys.readouterr().out
    assert (tmp_path / "ref_physreflect_transition.csv").is_file()
    assert main(["bag", "export", str(bag), "--topic", "/nope"]) == 1
    assert "no topic /nope" in capsys.readouterr().err


def test_info_and_repair_still_work_on_the_reference_copy(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _truncated(tmp_path, 0.5)
    assert main(["bag", "repair", str(bag), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["recovered"] > 0
    assert main(["bag", "info", str(bag), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["finalized"] is True


def test_plot_has_one_column_per_episode_and_picks_one(tmp_path: Path) -> None:
    import numpy as np

    from physreflect_ros.bag.plot import plot_bag
    from physreflect_ros.bag.writer import BagWriter

    bag = tmp_path / "two"
    t = 1_000
    with BagWriter(bag, auto_flush=False) as w:
        for ep in (1, 2):
            w.write_plain("/physreflect/episode_status", "EpisodeStatus",
                          {"episode_id": ep, "event": 0, "task": "lid_open", "variant": "full",
                           "stage_names": ["grasp", "open"], "stages_done": np.zeros(2, bool)}, t)
            for step in range(12):
                t += 1000
                e = np.asarray([0.2 + 0.1 * step, 1.0, 2.0], np.float32)
                w.write_plain(ENERGY, "EnergyReport", {"episode_id": ep, "step_id": step, "energies": e,
                                                       "min_energy": float(e.min()), "tau_e": 1.0,
                                                       "chosen_index": 0}, t)
                w.write_plain(TRANSITION, "Transition", {
                    "episode_id": ep, "step_id": step, "delta_norm": 2.0 if step == 5 else 0.3, "tau_delta": 1.0,
                    "stage_index": int(step >= 7), "stage_name": "open" if step >= 7 else "grasp",
                    "done": step == 11, "success": ep == 2 and step == 11}, t + 10)
                if step == 5:
                    w.write_plain("/physreflect/guidance", "Guidance",
                                  {"episode_id": ep, "step_id": step, "token": "slow_down"}, t + 20)
    res = plot_bag(bag, tmp_path / "two.png")
    assert res["episodes"] == [1, 2]
    assert all(v["steps"] == 12 and v["guidance"] == 1 and v["stages"] == 2 for v in res["per_episode"].values())
    assert res["per_episode"][2]["success"] is True and res["per_episode"][1]["success"] is False
    assert mpimg.imread(tmp_path / "two.png").shape[1] > 1100  # two columns
    assert plot_bag(bag, tmp_path / "one.png", episodes=[2])["episodes"] == [2]
