"""`bag export --format lerobot`: a bag's episodes as a LeRobotDataset v3.0, read back with pyarrow and PyAV.

The bag: two expert episodes of the in-process runner (real Transitions), written with the
timing of the graph (reset, then per step the command, then the Transition) and a camera whose
images encode (episode, step) in their colour: one taken before each command (the image frame t
must show) and one after it (the outcome of action t: never shown for frame t), and one step with
no image before its command (its frame shows the newest one, taken after the previous command).
Nothing of LeRobot is imported here; the opt-in scripts/check_lerobot.sh loads such a dataset with
LeRobot's own class.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import av
import numpy as np
import pyarrow.parquet as pq
import pytest

from physreflect_ros.bag.lerobot import LeRobotConfig, LeRobotExportError, camera_key, export_lerobot
from physreflect_ros.bag.writer import BagWriter
from physreflect_ros.cli.main import main
from physreflect_ros.graph.episode import run_episode
from physreflect_ros.graph.records import header

STEPS = 10
EPISODES = (3, 4)  # episode ids in the bag
CAMERA = "/camera/overhead/image_raw"
SIZE = 32
NO_IMAGE_STEP = 4  # no image between step 3's command and this step's: the frame shows step 3's outcome
T0 = 1_700_000_000 * 10**9
MS = 1_000_000
STEP_NS = 100 * MS
REFERENCE = Path(__file__).resolve().parents[2] / "bags" / "reference"


def colour(episode: int, step: int, after: bool = False) -> np.ndarray:
    """The flat colour of the image of (episode, step) taken before (or `after`) the step's command."""
    if after:
        return np.array([250, 25 * step, 250 - 25 * step], np.uint8)
    return np.array([40 + 20 * step, 220 - 20 * step, 60 + 120 * (episode % 2)], np.uint8)


def _image(stamp: int, rgb: np.ndarray) -> dict[str, Any]:
    px = np.broadcast_to(rgb, (SIZE, SIZE, 3)).copy()
    px[: SIZE // 4, : SIZE // 4] = 0  # a corner to see orientation by
    return {"header": header(stamp, "overhead_camera"), "height": SIZE, "width": SIZE, "encoding": "rgb8",
            "step": SIZE * 3, "data": px.reshape(-1)}


def expected_image(episode: int, step: int) -> np.ndarray:
    """What frame `step` of `episode` must show."""
    rgb = colour(episode, step - 1, after=True) if step == NO_IMAGE_STEP else colour(episode, step)
    px = np.broadcast_to(rgb, (SIZE, SIZE, 3)).copy()
    px[: SIZE // 4, : SIZE // 4] = 0
    return px


def write_bag(path: Path, images: bool = True, bad_images: bool = False) -> dict[int, list[dict[str, Any]]]:
    """The test bag (`bad_images`: a malformed image right before each command too); its Transitions by episode."""
    recs: dict[int, list[dict[str, Any]]] = {}
    for k, eid in enumerate(EPISODES):
        got: list[dict[str, Any]] = []
        run_episode("table_busy", 11 + k, source="expert", episode_id=eid, max_steps=STEPS,
                    sink=lambda _t, _ty, plain, _s, got=got: got.append(plain), record_sim_state=False)
        recs[eid] = got
    with BagWriter(path, auto_flush=False) as w:
        for k, eid in enumerate(EPISODES):
            start = T0 + k * (STEPS + 5) * STEP_NS
            instruction = recs[eid][0]["instruction"]
            w.write_plain("/physreflect/episode_status", "EpisodeStatus",
                          {"header": header(start), "episode_id": eid, "event": 0, "seed": 11 + k,
                           "task": "table_busy", "variant": "base", "instruction": instruction}, start)
            for rec in recs[eid]:
                t = int(rec["step_id"])
                base = start + (t + 1) * STEP_NS
                if images and t != NO_IMAGE_STEP:
                    w.write_plain(CAMERA, "sensor_msgs/msg/Image", _image(base + 5 * MS, colour(eid, t)), base + 5 * MS)
                if bad_images:
                    bad = _image(base + 7 * MS, colour(eid, t, after=True)) | {"encoding": "mono16"}
                    w.write_plain(CAMERA, "sensor_msgs/msg/Image", bad, base + 7 * MS)
                w.write_plain("/physreflect/action_segment", "ActionSegment",
                              {"header": header(base + 10 * MS), "episode_id": eid, "step_id": t}, base + 10 * MS)
                if images:
                    w.write_plain(CAMERA, "sensor_msgs/msg/Image", _image(base + 30 * MS, colour(eid, t, after=True)),
                                  base + 30 * MS)
                rec["header"] = header(base + 50 * MS)
                w.write_plain("/physreflect/transition", "Transition", rec, base + 50 * MS)
            w.flush()
    return recs


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, dict[int, list[dict[str, Any]]], Any]:
    root = tmp_path_factory.mktemp("lerobot")
    bag = root / "bag"
    recs = write_bag(bag)
    out = root / "ds"
    rep = export_lerobot([bag], out, LeRobotConfig(vcodec="libsvtav1"))
    return bag, out, recs, rep


def _data(out: Path) -> dict[str, list[Any]]:
    files = sorted((out / "data").glob("chunk-*/file-*.parquet"))
    tables = [pq.read_table(f) for f in files]
    return {c: [v for t in tables for v in t.column(c).to_pylist()] for c in tables[0].column_names}


def _episodes(out: Path) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for f in sorted((out / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
        rows.extend(pq.read_table(f).to_pylist())
    return rows


def _decode(path: Path) -> tuple[list[float], list[np.ndarray]]:
    with av.open(str(path)) as c:
        frames = [(float(f.pts * f.time_base), f.to_ndarray(format="rgb24")) for f in c.decode(video=0)]
    return [t for t, _ in frames], [img for _, img in frames]


def test_layout_and_info_totals(exported: tuple[Path, Path, dict[int, list[dict[str, Any]]], Any]) -> None:
    _, out, recs, rep = exported
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["total_episodes"] == len(EPISODES) == rep.episodes
    assert info["total_frames"] == sum(len(r) for r in recs.values()) == rep.frames == 2 * STEPS
    instructions = list(dict.fromkeys(recs[eid][0]["instruction"] for eid in EPISODES))  # l of each episode
    assert info["total_tasks"] == len(instructions) and info["splits"] == {"train": "0:2"}
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    feats = info["features"]
    key = camera_key(CAMERA)
    assert key == "observation.images.overhead"
    assert feats[key]["dtype"] == "video" and feats[key]["shape"] == [SIZE, SIZE, 3]
    assert feats[key]["info"]["video.codec"] == "av1" and feats[key]["info"]["video.pix_fmt"] == "yuv420p"
    assert feats["observation.state"]["shape"] == [len(recs[EPISODES[0]][0]["s_t"])]
    assert feats["observation.state"]["names"][0] == "ee_pos.x"  # the StateSpec's names
    assert feats["action"]["names"] == ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
    # every column of the data files is a feature, and every non-video feature a column
    data = _data(out)
    assert set(data) == {k for k, f in feats.items() if f["dtype"] != "video"}
    # no feature other than the state, the action and the images is a policy input for LeRobot
    assert {k for k in feats if k.startswith(("observation", "action"))} == {"observation.state", "action", key}
    tasks = pq.read_table(out / "meta" / "tasks.parquet").to_pylist()
    assert tasks == [{"task_index": i, "task": t} for i, t in enumerate(instructions)]
    meta = json.loads(pq.read_table(out / "meta" / "tasks.parquet").schema.metadata[b"pandas"])
    assert meta["index_columns"] == ["task"]  # pandas (LeRobot's reader) gets the task text as the index
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats["action"]["count"] == [2 * STEPS] and len(stats["action"]["mean"]) == 7
    assert np.asarray(stats[key]["mean"]).shape == (3, 1, 1) and 0 <= np.min(stats[key]["min"]) <= 1
    assert {"q01", "q50", "q99", "std"} <= set(stats["observation.state"])


def test_frames_equal_the_bags_transitions(exported: tuple[Path, Path, dict[int, list[dict[str, Any]]], Any]) -> None:
    _, out, recs, _ = exported
    data = _data(out)
    eps = _episodes(out)
    assert [e["episode_index"] for e in eps] == [0, 1]
    assert [e["physreflect/episode_id"] for e in eps] == list(EPISODES)
    assert data["index"] == list(range(2 * STEPS))
    for e, eid in zip(eps, EPISODES, strict=True):
        lo, hi = e["dataset_from_index"], e["dataset_to_index"]
        assert hi - lo == e["length"] == len(recs[eid])
        rows = range(lo, hi)
        assert all(data["episode_index"][i] == e["episode_index"] for i in rows)
        assert [data["frame_index"][i] for i in rows] == list(range(len(recs[eid])))
        ts = np.array([data["timestamp"][i] for i in rows])
        np.testing.assert_allclose(ts, np.arange(len(rows)) / 10.0, atol=1e-6)
        assert ts[0] == 0 and np.all(np.diff(ts) > 0)
        for i, rec in zip(rows, recs[eid], strict=True):
            np.testing.assert_array_equal(np.asarray(data["observation.state"][i], np.float32), rec["s_t"])
            np.testing.assert_array_equal(np.asarray(data["action"][i], np.float32), rec["actions"])
            np.testing.assert_array_equal(np.asarray(data["commanded_action"][i], np.float32),
                                          rec["commanded_actions"])
            assert data["next.done"][i] == rec["done"] and data["next.success"][i] == rec["success"]
            assert data["discrepancy"][i] == rec["discrepancy"] and data["step_id"][i] == rec["step_id"]
            assert data["guidance_token"][i] == rec["guidance_token"]
            assert data["new_guidance_token"][i] == rec["new_guidance_token"]
            assert data["instruction"][i] == rec["instruction"]
            dn = data["delta_norm"][i]
            assert (np.isnan(dn) and np.isnan(rec["delta_norm"])) or dn == pytest.approx(rec["delta_norm"])
        tasks = [t["task"] for t in pq.read_table(out / "meta" / "tasks.parquet").to_pylist()]
        assert e["tasks"] == [recs[eid][0]["instruction"]] == [tasks[data["task_index"][lo]]]
        # s_{t+1} of one frame is s_t of the next: the frames are the episode's steps in order
        states = np.array([data["observation.state"][i] for i in rows])
        np.testing.assert_array_equal(states[1:], np.stack([r["s_next"] for r in recs[eid][:-1]]))


def test_video_frames_are_the_images_before_each_command(
    exported: tuple[Path, Path, dict[int, list[dict[str, Any]]], Any],
) -> None:
    _, out, _, rep = exported
    key = camera_key(CAMERA)
    eps = _episodes(out)
    video = out / "videos" / key / "chunk-000" / "file-000.mp4"
    times, imgs = _decode(video)
    assert len(imgs) == 2 * STEPS
    np.testing.assert_allclose(times, np.arange(2 * STEPS) / 10.0, atol=1e-6)
    data = _data(out)
    for e, eid in zip(eps, EPISODES, strict=True):
        assert e[f"videos/{key}/chunk_index"] == 0 and e[f"videos/{key}/file_index"] == 0
        start, stop = e[f"videos/{key}/from_timestamp"], e[f"videos/{key}/to_timestamp"]
        assert stop - start == pytest.approx(e["length"] / 10.0)
        for t in range(e["length"]):
            # the frame LeRobot decodes for frame t: from_timestamp + timestamp
            k = int(np.argmin(np.abs(np.asarray(times) - (start + data["timestamp"][e["dataset_from_index"] + t]))))
            got = imgs[k].astype(int)
            want = expected_image(eid, t).astype(int)
            assert np.abs(got - want).mean() < 6, f"episode {eid} frame {t}: mean error {np.abs(got - want).mean()}"
            # never the image taken after the command (the action's own outcome)
            wrong = np.broadcast_to(colour(eid, t, after=True), got.shape).astype(int)
            assert np.abs(got - wrong).mean() > 3 * np.abs(got - want).mean() + 10
            age = data["images.overhead.age_s"][e["dataset_from_index"] + t]
            assert age == pytest.approx(0.080 if t == NO_IMAGE_STEP else 0.005, abs=1e-6)
    cam = rep.cameras[key]
    assert cam["frames"] == 2 * STEPS and cam["black_frames"] == 0 and cam["distinct_images"] == 2 * STEPS


def test_h264_and_a_bag_without_images(tmp_path: Path) -> None:
    bag = tmp_path / "noimg"
    recs = write_bag(bag, images=False)
    rep = export_lerobot([bag], tmp_path / "ds", LeRobotConfig(vcodec="h264"))
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert info["video_path"] is None and not any(f["dtype"] == "video" for f in info["features"].values())
    assert rep.cameras == {} and info["total_frames"] == sum(len(r) for r in recs.values())
    assert not (tmp_path / "ds" / "videos").exists()
    # and with images in h264, malformed ones among them: the same frames, another codec, the bad ones counted
    bag2 = tmp_path / "img"
    write_bag(bag2, bad_images=True)
    rep = export_lerobot([bag2], tmp_path / "ds264", LeRobotConfig(vcodec="h264"))
    assert rep.skipped == {f"image on {CAMERA}: encoding 'mono16' (not one of rgb8, bgr8, rgba8, bgra8)": 2 * STEPS}
    info = json.loads((tmp_path / "ds264" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.overhead"]["info"]["video.codec"] == "h264"
    _, imgs = _decode(tmp_path / "ds264" / "videos" / "observation.images.overhead" / "chunk-000" / "file-000.mp4")
    assert len(imgs) == 2 * STEPS
    for k in range(2 * STEPS):
        want = expected_image(EPISODES[k // STEPS], k % STEPS).astype(int)
        assert np.abs(imgs[k].astype(int) - want).mean() < 6, f"frame {k}"


def test_reference_bag_through_the_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "ref"
    assert main(["bag", "export", str(REFERENCE), "--format", "lerobot", "--out", str(out), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["episodes"] == 1 and res["frames"] == 60 and res["damage"] == [] and res["cameras"] == {}
    data = _data(out)
    assert data["frame_index"] == list(range(60))
    # the reference run issued guidance: it is kept per frame, in force from the step after it was issued
    issued = [i for i, g in enumerate(data["new_guidance_token"]) if g]
    assert issued and all(data["guidance_token"][i + 1] for i in issued if i + 1 < 60)
    # an existing output is never overwritten; csv and parquet still need a topic
    assert main(["bag", "export", str(REFERENCE), "--format", "lerobot", "--out", str(out)]) == 1
    assert "exists already" in capsys.readouterr().err
    assert main(["bag", "export", str(REFERENCE), "--format", "parquet"]) == 2
    assert "pass --topic" in capsys.readouterr().err


def test_truncated_bag_exports_what_is_readable(tmp_path: Path) -> None:
    bag = tmp_path / "cut"
    shutil.copytree(REFERENCE, bag)
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(len(data) * 0.6)])
    (bag / "metadata.yaml").unlink()
    exe = Path(sys.executable).with_name("physreflect")
    proc = subprocess.run([str(exe), "bag", "export", str(bag), "--format", "lerobot", "--out", str(tmp_path / "ds")],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0 and "Traceback" not in proc.stdout + proc.stderr
    assert "bag damaged, exported up to the damage" in proc.stdout and "stopped at byte" in proc.stdout
    info = json.loads((tmp_path / "ds" / "meta" / "info.json").read_text())
    assert 0 < info["total_frames"] < 60
    assert _episodes(tmp_path / "ds")[0]["physreflect/cut_short"] is True
    # a bag with nothing to export is a clear error, not a traceback, and leaves no folder behind
    mcap.write_bytes(data[:2000])
    proc = subprocess.run([str(exe), "bag", "export", str(bag), "--format", "lerobot", "--out", str(tmp_path / "d2")],
                          capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr and "no episodes to export" in proc.stderr
    assert not (tmp_path / "d2").exists()


@pytest.mark.parametrize(("kwargs", "says"), [
    ({"fps": 0}, "fps must be an integer"),
    ({"vcodec": "mpeg4"}, "vcodec must be one of"),
    ({"crf": 99}, "crf must be an integer"),
])
def test_bad_settings_are_named(kwargs: dict[str, Any], says: str) -> None:
    with pytest.raises(LeRobotExportError, match=says):
        LeRobotConfig(**kwargs)


@pytest.mark.parametrize(("topic", "key"), [
    ("/camera/overhead/image_raw", "observation.images.overhead"),
    ("/wrist/color/image_rect_color", "observation.images.wrist"),
    ("front", "observation.images.front"),
])
def test_camera_keys(topic: str, key: str) -> None:
    assert camera_key(topic) == key


def test_a_folder_of_bags_with_files_rolling_over(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import physreflect_ros.bag.lerobot as lr

    recs = {}
    for name in ("a", "b"):
        recs[name] = write_bag(tmp_path / "bags" / name)
    monkeypatch.setattr(lr, "MB", 100)  # "1 MB" = 100 bytes: one episode fills a file
    out = tmp_path / "ds"
    rep = export_lerobot([tmp_path / "bags"], out, LeRobotConfig(vcodec="h264", chunks_size=2,
                                                                 data_files_size_in_mb=1, video_files_size_in_mb=1))
    assert rep.episodes == 4 and rep.frames == 4 * STEPS
    eps = _episodes(out)
    assert [e["episode_index"] for e in eps] == [0, 1, 2, 3]
    assert [Path(e["physreflect/bag"]).name for e in eps] == ["a", "a", "b", "b"]
    # chunks of 2 files: file-000, file-001, then chunk-001/file-000 ...
    assert [(e["data/chunk_index"], e["data/file_index"]) for e in eps] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    data = _data(out)
    assert data["index"] == list(range(4 * STEPS)) and data["episode_index"] == sorted(data["episode_index"])
    key = camera_key(CAMERA)
    files = {(e[f"videos/{key}/chunk_index"], e[f"videos/{key}/file_index"]) for e in eps}
    assert len(files) > 1  # the videos rolled over too
    for e, eid in zip(eps, [*EPISODES, *EPISODES], strict=True):
        rows = pq.read_table(out / "data" / f"chunk-{e['data/chunk_index']:03d}" /
                             f"file-{e['data/file_index']:03d}.parquet").to_pydict()
        mine = [i for i, x in enumerate(rows["episode_index"]) if x == e["episode_index"]]
        assert len(mine) == e["length"] == STEPS  # the episode's rows are in the file its row names
        video = out / "videos" / key / f"chunk-{e[f'videos/{key}/chunk_index']:03d}" / \
            f"file-{e[f'videos/{key}/file_index']:03d}.mp4"
        times, imgs = _decode(video)
        for t in range(STEPS):
            k = int(np.argmin(np.abs(np.asarray(times) - (e[f"videos/{key}/from_timestamp"] + t / 10.0))))
            assert np.abs(imgs[k].astype(int) - expected_image(eid, t).astype(int)).mean() < 6
