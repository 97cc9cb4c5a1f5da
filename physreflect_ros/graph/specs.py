"""The node processes of one graph run: which nodes, which parameter files, which overrides."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from physreflect_ros.graph.launcher import NodeSpec

NODES = ("recorder", "arm_driver", "perception_state", "policy_sampler", "feasibility_scorer", "reflector")
DECISION_NODES = ("policy_sampler", "feasibility_scorer", "reflector")


def default_params_dir() -> Path:
    """params/ of the source tree, or share/physreflect_ros/params of an install."""
    import sys

    here = Path(__file__).resolve().parents[2] / "params"
    if here.is_dir():
        return here
    return Path(sys.prefix) / "share" / "physreflect_ros" / "params"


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
) -> list[NodeSpec]:
    """NodeSpecs for every node: params/<node>.yaml, then extra files, then these overrides."""
    pdir = params_dir or default_params_dir()
    specs = []
    for name in NODES:
        if name == "recorder" and not record:
            continue
        files = [pdir / f"{name}.yaml"] if (pdir / f"{name}.yaml").is_file() else []
        files += list(extra_params_files)
        params: dict[str, Any] = {}
        if name == "arm_driver":
            if task:
                params["task"] = task
            if disturbances:
                params["disturbances"] = disturbances
        if name in DECISION_NODES:
            if variant:
                params["variant"] = variant
            if models_dir:
                params["models_dir"] = str(models_dir)
        if name == "recorder" and bag_path:
            params["bag_path"] = str(bag_path)
        params.update((overrides or {}).get(name, {}))
        specs.append(NodeSpec(name, f"physreflect_ros.nodes.{name}", files, params))
    return specs
