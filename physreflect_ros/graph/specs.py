"""The node processes of one graph run: which nodes, which parameter files, which overrides."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from physreflect_ros.graph.launcher import NodeSpec
from physreflect_ros.graph.params import NODES, ParamsFileError, default_params_dir, read_node_params

__all__ = ["BRIDGE_MODES", "DECISION_NODES", "NODES", "default_params_dir", "graph_specs"]

DECISION_NODES = ("policy_sampler", "feasibility_scorer", "reflector")
# how the arm is reached: sim = the simulated arm_driver behind trajectory_bridge (the real-robot
# path, end to end in simulation); robot = trajectory_bridge alone, talking to a robot's own driver
BRIDGE_MODES = ("sim", "robot")


def _sampler_variant(files: Sequence[Path], overrides: Mapping[str, Mapping[str, Any]] | None) -> str:
    """The variant policy_sampler gets from these parameter files (as the nodes read them) and the
    overrides; '' when none names one."""
    try:
        read = read_node_params([f for f in files if Path(f).is_file()], ["policy_sampler"])
        found = read.values["policy_sampler"]
    except ParamsFileError:
        found = {}  # the nodes refuse a broken file themselves, by name
    return str((overrides or {}).get("policy_sampler", {}).get("variant", found.get("variant", "")))


PERCEPTION_SOURCES = ("privileged", "camera")
CAMERA_RECORD_STRIDE = 10  # 1 frame per second of robot time (0.1 s steps): ~5 MB a frame at 960x720
CAMERA_PARAMS: dict[str, dict[str, Any]] = {
    "arm_driver": {"rgbd": True},
    "perception_state": {"perception": "camera", "camera_qos": "reliable"},
    "recorder": {"image_stride": CAMERA_RECORD_STRIDE, "extra_topics": [
        "camera/overhead/color/image_raw=sensor_msgs/msg/Image",
        "camera/overhead/aligned_depth_to_color/image_raw=sensor_msgs/msg/Image",
        "camera/overhead/color/camera_info=sensor_msgs/msg/CameraInfo",
        "camera/overhead/pose=geometry_msgs/msg/PoseStamped@latched",
        "camera/overhead/tag_map=std_msgs/msg/String@latched",
    ]},
}


def graph_specs(
    *,
    task: str | None = None,
    variant: str | None = None,
    models_dir: str | Path | None = None,
    bag_path: str | Path | None = None,
    disturbances: str | None = None,
    extra_params_files: Sequence[Path] = (),
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    params_dir: Path | None = None,
    record: bool = True,
    bridge: str | bool | None = None,
    perception: str | None = None,
) -> list[NodeSpec]:
    """NodeSpecs for every node: params/<node>.yaml, then extra files, then these overrides.

    perception: None = as the params files say; "privileged"; "camera" = arm_driver renders the RGB-D
    camera with every observation, perception_state estimates the objects from it, and the recorder
    keeps every CAMERA_RECORD_STRIDE-th frame of it with the tag map and camera pose.

    bridge: None/False = arm_driver takes ActionSegments itself; "sim" (or True) = arm_driver with
    interface trajectory behind trajectory_bridge; "robot" = trajectory_bridge instead of arm_driver.
    """
    if perception is not None and perception not in PERCEPTION_SOURCES:
        msg = f"perception must be one of {list(PERCEPTION_SOURCES)}, got {perception!r}"
        raise ValueError(msg)
    mode = "sim" if bridge is True else (bridge or None)
    if mode is not None and mode not in BRIDGE_MODES:
        msg = f"bridge must be one of {list(BRIDGE_MODES)} (or True/None), got {bridge!r}"
        raise ValueError(msg)
    names: list[str] = list(NODES)
    if mode == "robot":
        names[names.index("arm_driver")] = "trajectory_bridge"
    elif mode == "sim":
        names.insert(names.index("arm_driver") + 1, "trajectory_bridge")
    pdir = params_dir or default_params_dir()
    # what the decision nodes will run, so the driver's EpisodeStatus can say it
    shown = variant or _sampler_variant([pdir / "policy_sampler.yaml", *extra_params_files], overrides)
    specs = []
    for name in names:
        if name == "recorder" and not record:
            continue
        files = [pdir / f"{name}.yaml"] if (pdir / f"{name}.yaml").is_file() else []
        files += list(extra_params_files)
        params: dict[str, Any] = {}
        if name in ("arm_driver", "trajectory_bridge") and shown:
            params["variant"] = shown
        if name == "arm_driver":
            if task:
                params["task"] = task
            if disturbances:
                params["disturbances"] = disturbances
            if mode == "sim":
                params["interface"] = "trajectory"
        if name == "trajectory_bridge":
            params["episode_manager"] = "external" if mode == "sim" else "bridge"
            if task and mode == "robot":
                params["task"] = task
        if name in DECISION_NODES:
            if variant:
                params["variant"] = variant
            if models_dir:
                params["models_dir"] = str(models_dir)
        if name == "recorder" and bag_path:
            params["bag_path"] = str(bag_path)
        if perception == "camera":
            params.update(CAMERA_PARAMS.get(name, {}))
        elif perception == "privileged" and name == "perception_state":
            params["perception"] = "privileged"
        params.update((overrides or {}).get(name, {}))
        specs.append(NodeSpec(name, f"physreflect_ros.nodes.{name}", files, params))
    return specs
