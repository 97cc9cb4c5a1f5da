"""The nodes of the graph, in start order, with their parameter declarations (for params/*.yaml)."""

from __future__ import annotations

import importlib
from typing import Any

# start order: the driver and perception first, the recorder before any episode starts
GRAPH_NODES: tuple[str, ...] = (
    "recorder",
    "arm_driver",
    "perception_state",
    "policy_sampler",
    "feasibility_scorer",
    "reflector",
)


def node_params(name: str) -> tuple[Any, ...]:
    """The Param declarations of a node module (module-level PARAMS, or DECISION_PARAMS)."""
    module = importlib.import_module(f"physreflect_ros.nodes.{name}")
    params = getattr(module, "PARAMS", None)
    if params is None:
        from physreflect_ros.nodes.decision_params import DECISION_PARAMS

        params = DECISION_PARAMS
    return tuple(params)


def params_yaml(name: str) -> str:
    """params/<name>.yaml text: every declared parameter with its default and description."""
    lines = [f"# Parameters of the {name} node (defaults as declared in physreflect_ros/nodes/{name}.py).", f"{name}:",
             "  ros__parameters:"]
    for p in node_params(name):
        rng = f" [{p.low}, {p.high}]" if p.low is not None else ""
        choices = f" (one of: {', '.join(p.choices)})" if p.choices else ""
        lines.append(f"    # {p.description}{rng}{choices}")
        lines.append(f"    {p.name}: {_yaml_value(p.default)}")
    return "\n".join(lines) + "\n"


def _yaml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, list):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    return repr(v)
