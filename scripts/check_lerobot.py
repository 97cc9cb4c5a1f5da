"""Check an exported LeRobotDataset against its bag with LeRobot's own loader (run by check_lerobot.sh).

Two steps in two venvs, because lerobot's wheels pin a torch older than ours:

  reference BAG OUT.npz      (the project's venv) what the dataset must hold, read from the bag with
                             the bag reader alone, not the exporter: per frame s_t and the applied
                             action of the Transition, and the image the camera took last at or
                             before the step's command (ActionSegment stamp), within its episode
  load DATASET REF.npz       (the lerobot venv) LeRobotDataset(repo_id, root=DATASET) with each video
                             backend that works here; every frame compared with the reference
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

CAMERA = "/camera/overhead/image_raw"
KEY = "observation.images.overhead"
IMAGE_TOLERANCE = 0.04  # mean |decoded - bag| per frame in [0, 1]: lossy AV1/H.264 at crf 30 on 64x64 frames


def reference(bag: Path, out: Path) -> int:
    """Write OUT.npz: the frames the dataset must hold, from the bag alone."""
    from physreflect_ros.bag.reader import iter_messages
    from physreflect_ros.bag.typestore import store_for
    from physreflect_ros.policies.remote.images import image_from_buffer

    steps: dict[int, dict[int, Any]] = {}
    commands: dict[tuple[int, int], int] = {}
    starts: dict[int, int] = {}
    images: list[tuple[int, np.ndarray]] = []
    instructions: dict[int, str] = {}
    for m in iter_messages(bag):
        if not m.typename.endswith(("/Transition", "/ActionSegment", "/EpisodeStatus", "/Image")):
            continue
        msg: Any = store_for(m).deserialize_cdr(m.data, m.typename)
        stamp = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
        if m.typename.endswith("/Image"):
            if m.topic == CAMERA:
                images.append((stamp, image_from_buffer(msg.data, msg.height, msg.width, msg.encoding, msg.step)))
        elif m.typename.endswith("/Transition"):
            steps.setdefault(int(msg.episode_id), {}).setdefault(int(msg.step_id), msg)
        elif m.typename.endswith("/ActionSegment"):
            commands.setdefault((int(msg.episode_id), int(msg.step_id)), stamp)
        elif int(msg.event) == 0:
            starts.setdefault(int(msg.episode_id), stamp)
            instructions.setdefault(int(msg.episode_id), str(msg.instruction))
    images.sort(key=lambda x: x[0])
    stamps = np.array([s for s, _ in images], dtype=np.int64)
    rows: dict[str, list[Any]] = {"state": [], "action": [], "episode_index": [], "frame_index": [], "image": [],
                                  "image_ordinal": []}
    tasks = []
    for e, eid in enumerate(steps):  # episodes in the order the bag has them
        tasks.append(instructions.get(eid, ""))
        for t, step in enumerate(sorted(steps[eid])):
            msg = steps[eid][step]
            cmd = commands[(eid, step)]
            inside = np.flatnonzero((stamps >= starts[eid]) & (stamps <= cmd))
            k = inside[-1] if inside.size else np.flatnonzero(stamps >= starts[eid])[0]
            rows["state"].append(np.asarray(msg.s_t, np.float32))
            rows["action"].append(np.asarray(msg.actions, np.float32))
            rows["episode_index"].append(e)
            rows["frame_index"].append(t)
            rows["image"].append(images[k][1])
            rows["image_ordinal"].append(k)
    np.savez_compressed(out, **{k: np.stack(v) for k, v in rows.items()}, tasks=np.array(tasks),
                        all_images=np.stack([img for _, img in images]))
    print(f"reference: {len(rows['state'])} frames of {len(steps)} episodes, {len(images)} camera images in {bag}")
    return 0


def load(dataset: Path, ref_path: Path) -> int:
    """Load DATASET with LeRobotDataset and compare every frame with REF.npz; 0 when all match."""
    import importlib.metadata

    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ref = np.load(ref_path)
    print(f"lerobot {importlib.metadata.version('lerobot')}, torch {torch.__version__}, "
          f"datasets {importlib.metadata.version('datasets')}, av {importlib.metadata.version('av')}")
    failures = 0
    backends = ["pyav"]
    try:
        import torchcodec.decoders  # noqa: F401  (needs the system's FFmpeg libraries)

        backends.insert(0, "torchcodec")
    except Exception as exc:
        print(f"torchcodec: not usable here ({type(exc).__name__}: {str(exc).splitlines()[0][:160]}); pyav only")
    for backend in backends:
        try:
            ds = LeRobotDataset("physreflect/check", root=dataset, video_backend=backend)
        except Exception as exc:
            print(f"[{backend}] LeRobotDataset failed: {type(exc).__name__}: {exc}")
            failures += 1
            continue
        failures += _compare(ds, ref, backend)
    # what a training loop does: batches of action chunks (delta_timestamps) through a DataLoader
    ds = LeRobotDataset("physreflect/check", root=dataset, video_backend=backends[0],
                        delta_timestamps={"action": [0.0, 0.1, 0.2]})
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=0)))
    shapes = {k: tuple(v.shape) for k, v in batch.items() if hasattr(v, "shape")}
    print(f"[{backends[0]}] DataLoader batch with delta_timestamps action [0, 0.1, 0.2]: "
          f"action {shapes['action']}, {KEY} {shapes.get(KEY)}, observation.state {shapes['observation.state']}")
    print("RESULT: " + ("ALL FRAMES MATCH" if failures == 0 else f"{failures} MISMATCHES"))
    return 0 if failures == 0 else 1


def _compare(ds: Any, ref: Any, backend: str) -> int:
    import torch

    n = len(ref["state"])
    bad: list[str] = []
    if len(ds) != n or ds.num_episodes != int(ref["episode_index"].max()) + 1:
        bad.append(f"{len(ds)} frames in {ds.num_episodes} episodes, the bag has {n} in "
                   f"{int(ref['episode_index'].max()) + 1}")
    errors = []
    every = torch.from_numpy(ref["all_images"]).permute(0, 3, 1, 2).float() / 255.0  # all the camera's images
    for i in range(min(n, len(ds))):
        item = ds[i]
        ep, fr = int(item["episode_index"]), int(item["frame_index"])
        if (ep, fr) != (int(ref["episode_index"][i]), int(ref["frame_index"][i])):
            bad.append(f"frame {i}: episode {ep} frame {fr}, expected "
                       f"{ref['episode_index'][i]} {ref['frame_index'][i]}")
        if not torch.equal(item["observation.state"], torch.from_numpy(ref["state"][i])):
            bad.append(f"frame {i}: observation.state differs from the bag's s_t")
        if not torch.equal(item["action"], torch.from_numpy(ref["action"][i])):
            bad.append(f"frame {i}: action differs from the bag's applied action")
        if abs(float(item["timestamp"]) - fr / ds.fps) > 1e-6:
            bad.append(f"frame {i}: timestamp {float(item['timestamp'])} is not frame_index / fps")
        if item["task"] != str(ref["tasks"][ep]):
            bad.append(f"frame {i}: task {item['task']!r}, the episode's instruction is {str(ref['tasks'][ep])!r}")
        img = item[KEY]  # (C, H, W) float in [0, 1]
        want = torch.from_numpy(ref["image"][i]).permute(2, 0, 1).float() / 255.0
        if img.shape != want.shape:
            bad.append(f"frame {i}: image {tuple(img.shape)}, the bag's is {tuple(want.shape)}")
            continue
        err = float((img - want).abs().mean())
        errors.append(err)
        if err > IMAGE_TOLERANCE:
            bad.append(f"frame {i}: image differs from the bag's by {err:.3f} on average")
        # and of all the camera's images, the one it should show is the nearest (ties: identical scenes)
        dist = (every - img).abs().mean(dim=(1, 2, 3))
        k = int(ref["image_ordinal"][i])
        if float(dist[k]) > float(dist.min()) + 0.002:
            bad.append(f"frame {i}: nearest bag image is #{int(dist.argmin())}, it should show #{k}")
    keys = [k for k in ds.features if not k.startswith("observation.images")]
    print(f"[{backend}] {len(ds)} frames, {ds.num_episodes} episodes, fps {ds.fps}, features: {', '.join(keys)}, {KEY}")
    if errors:
        print(f"[{backend}] images vs the bag's: mean |error| median {np.median(errors):.4f}, max {max(errors):.4f} "
              f"(tolerance {IMAGE_TOLERANCE})")
    item = ds[min(5, len(ds) - 1)]
    print(f"[{backend}] frame 5: " + json.dumps({
        "episode_index": int(item["episode_index"]), "frame_index": int(item["frame_index"]),
        "timestamp": round(float(item["timestamp"]), 4), "task": item["task"][:50],
        "action": [round(float(x), 4) for x in item["action"]],
        "guidance_token": item.get("guidance_token"), "discrepancy": bool(item["discrepancy"]),
        "delta_norm": round(float(item["delta_norm"]), 4), KEY: list(item[KEY].shape)}))
    for line in bad[:20]:
        print(f"[{backend}] MISMATCH {line}")
    print(f"[{backend}] states, actions, timestamps, tasks and images of {n} frames: "
          + ("match the bag" if not bad else f"{len(bad)} mismatches"))
    return len(bad)


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments and run one step."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="step", required=True)
    r = sub.add_parser("reference", help="what the dataset must hold, from the bag (project venv)")
    r.add_argument("bag", type=Path)
    r.add_argument("out", type=Path)
    lo = sub.add_parser("load", help="load with LeRobotDataset and compare (lerobot venv)")
    lo.add_argument("dataset", type=Path)
    lo.add_argument("reference", type=Path)
    args = p.parse_args(argv)
    return reference(args.bag, args.out) if args.step == "reference" else load(args.dataset, args.reference)


if __name__ == "__main__":
    sys.exit(main())
