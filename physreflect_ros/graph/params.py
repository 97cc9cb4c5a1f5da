"""ROS 2 parameter files, read without ROS: the decision parameters both execution modes apply.

The graph's decision nodes (policy_sampler, feasibility_scorer, reflector) declare DECISION_PARAMS
and read params/<node>.yaml, then any `--params FILE`. The in-process runner reads the same files
through `execution_params`, so a rule tried in one mode is the rule run in the other: the same
values, the same refusals (unknown keys, out-of-range values, decision nodes that disagree).

A file holds `<node>: ros__parameters: {...}` sections, as `--ros-args --params-file` takes them;
`/<node>` and the wildcard `/**` are accepted too. Later files override earlier ones key by key.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from physreflect_ros.core.errors import ConfigError

DECISION_NODES = ("policy_sampler", "feasibility_scorer", "reflector")
VARIANTS = ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")
REFLECTORS = ("rule", "learned")
SELECTION_RULES = ("argmin", "first_feasible")
FALLBACKS = ("relax", "hold", "policy")


class ParamsFileError(ConfigError):
    """A parameter file is unreadable, malformed, or sets a value the nodes would refuse."""


@dataclass(frozen=True)
class Param:
    """Declaration of one node parameter: default, description and allowed range or choices."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: Sequence[str] | None = None

    def problem(self, value: Any) -> str | None:
        """What is wrong with a value for this parameter (None when it is acceptable)."""
        d = self.default
        if isinstance(d, bool):
            ok_type = isinstance(value, bool)
        elif isinstance(d, int):
            ok_type = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(d, float):
            # ROS takes an integer literal for a double parameter only when it is written 1.0, but a
            # YAML file written by hand often says 2: refuse it, as rcl does
            ok_type = isinstance(value, float)
        elif isinstance(d, str):
            ok_type = isinstance(value, str)
        elif isinstance(d, list):
            ok_type = isinstance(value, list)
        else:
            ok_type = True
        if not ok_type:
            return f"must be of type {type(d).__name__} (like its default {d!r}), got {value!r}"
        if self.choices is not None and value not in self.choices:
            return f"must be one of {list(self.choices)}, got {value!r}"
        numeric = isinstance(value, int | float) and not isinstance(value, bool)
        if numeric and ((self.low is not None and value < self.low) or (self.high is not None and value > self.high)):
            return f"must be in [{self.low}, {self.high}], got {value!r}"
        return None


DECISION_PARAMS = (
    Param("models_dir", "models", "folder holding full/ and ct/ checkpoints (relative to the working directory)"),
    Param("variant", "full", "ablation variant of the loop", choices=VARIANTS),
    Param("k", 16, "candidates per sampling attempt (K)", low=1, high=1024),
    Param("horizon", 8, "actions per candidate segment (H)", low=1, high=64),
    Param("execute_steps", 1, "actions executed per decision (receding horizon)", low=1, high=64),
    Param("temperature", 1.0, "sampling temperature", low=0.01, high=10.0),
    Param("max_resamples", 2, "resampling attempts when min E > tau_E", low=0, high=20),
    Param("fallback", "policy", "what to execute when no attempt is feasible: relax (lowest energy seen), hold, "
          "or policy (the policy's own first candidate)", choices=FALLBACKS),
    Param("tau_e_scale", 1.0, "multiply the checkpoint's tau_E", low=0.01, high=100.0),
    Param("selection", "first_feasible", "which candidate under tau_E: argmin (Algorithm 2) or first_feasible "
          "(the first in the policy's sampling order)", choices=SELECTION_RULES),
    Param("reflector", "rule", "guidance from the rule reflector or the learned R_omega of `train phase2`",
          choices=REFLECTORS),
    Param("reflector_path", "models/reflector",
          "train phase2 output folder (reflector.pt, policy.pt) used when reflector is learned"),
    Param("autostart", True, "configure (load the models) and activate on start (no lifecycle manager needed)"),
)
DECISION_BY_NAME = {p.name: p for p in DECISION_PARAMS}
# what an episode's decisions depend on: the eval's own options set the rest (variant per job,
# --models, --reflector), exactly as graph_specs overrides them for the nodes
EXECUTION_KEYS = ("k", "horizon", "execute_steps", "temperature", "max_resamples", "fallback", "tau_e_scale",
                  "selection")


# the nodes of a graph run, in start order (graph.specs builds their processes)
NODES = ("recorder", "arm_driver", "perception_state", "policy_sampler", "feasibility_scorer", "reflector")


def default_params_dir() -> Path:
    """params/ of the source tree, or share/physreflect_ros/params of an install."""
    import sys

    here = Path(__file__).resolve().parents[2] / "params"
    if here.is_dir():
        return here
    return Path(sys.prefix) / "share" / "physreflect_ros" / "params"


def _load_yaml(path: Path) -> Mapping[str, Any]:
    import yaml

    try:
        text = Path(path).read_text(encoding="utf-8")
    except OSError as exc:
        msg = f"parameter file {path}: cannot read it ({exc.strerror or exc})"
        raise ParamsFileError(msg) from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        msg = f"parameter file {path} is not valid YAML: {exc}"
        raise ParamsFileError(msg) from None
    if data is None:
        return {}
    if not isinstance(data, Mapping):
        msg = f"parameter file {path}: expected a mapping of node names to 'ros__parameters', got {type(data).__name__}"
        raise ParamsFileError(msg)
    return data


WILDCARD = "**"


@dataclass
class NodeParams:
    """What parameter files set: each node's values (in file order, later files win, '/**' for every
    node) and the keys each node's own sections named (the wildcard's under '**')."""

    values: dict[str, dict[str, Any]]
    named: dict[str, set[str]]


def read_node_params(files: Sequence[Path], nodes: Sequence[str]) -> NodeParams:
    """Parse the files' `<node>: ros__parameters:` sections for the given nodes (others are skipped)."""
    out = NodeParams({n: {} for n in nodes}, {n: set() for n in (*nodes, WILDCARD)})
    for path in files:
        for key, section in _load_yaml(Path(path)).items():
            name = str(key).lstrip("/")
            if not isinstance(section, Mapping) or not isinstance(section.get("ros__parameters"), Mapping):
                msg = f"parameter file {path}: section {key!r} must hold a 'ros__parameters' mapping"
                raise ParamsFileError(msg)
            values = dict(section["ros__parameters"])
            if name in out.named:
                out.named[name].update(values)
            for n in (list(nodes) if name == WILDCARD else [name] if name in out.values else []):
                out.values[n].update(values)
    return out


def declared_names(node: str, params_dir: Path) -> set[str]:
    """The parameter names a node declares: the keys of its generated params/<node>.yaml (kept equal to
    the declarations by test_node_params), so this module needs no rclpy to know them."""
    return set(read_node_params([params_dir / f"{node}.yaml"], [node]).values[node])


def execution_params(
    extra_files: Sequence[Path] = (), *, params_dir: Path | None = None
) -> tuple[dict[str, Any], dict[str, Any]]:
    """(execution values, the rest of the decision values) in force for params/<node>.yaml + extra files.

    Refuses (ParamsFileError, naming the file's key) an unknown key of a decision node, a value a node
    would refuse, and decision nodes that disagree on a shared parameter (the graph's nodes must build
    one Controller). Sections for other nodes are checked for unknown keys only.
    """
    pdir = params_dir or default_params_dir()
    defaults = [pdir / f"{n}.yaml" for n in NODES if (pdir / f"{n}.yaml").is_file()]
    files = [*defaults, *map(Path, extra_files)]
    nodes = [n for n in (*NODES, "trajectory_bridge") if (pdir / f"{n}.yaml").is_file()]
    declared = {n: declared_names(n, pdir) for n in nodes}
    where = ", ".join(map(str, extra_files)) or str(pdir)
    # a node ignores a wildcard key it does not declare, as ROS does; its own sections must match it
    read = read_node_params(files, nodes)
    for node in nodes:
        unknown = sorted(read.named[node] - declared[node])
        if unknown:
            msg = f"{node}: unknown parameter(s) {unknown} in {where} (declared: see {pdir / (node + '.yaml')})"
            raise ParamsFileError(msg)
    nobody = sorted(read.named[WILDCARD] - set().union(*declared.values()))
    if nobody:
        msg = f"'/**': parameter(s) {nobody} in {where} are declared by no node"
        raise ParamsFileError(msg)
    every = {n: {k: v for k, v in vals.items() if k in declared[n]} for n, vals in read.values.items()}
    merged: dict[str, Any] = {}
    for p in DECISION_PARAMS:
        seen = {n: every[n].get(p.name, p.default) for n in DECISION_NODES}
        for n, v in seen.items():
            bad = p.problem(v)
            if bad:
                msg = f"{n}: parameter {p.name!r} {bad}"
                raise ParamsFileError(msg)
        if len({repr(v) for v in seen.values()}) > 1:
            msg = (f"decision nodes disagree on {p.name!r}: "
                   + ", ".join(f"{n}={v!r}" for n, v in seen.items()) + " (they must build one Controller)")
            raise ParamsFileError(msg)
        merged[p.name] = seen[DECISION_NODES[0]]
    execution = {k: merged[k] for k in EXECUTION_KEYS}
    rest = {k: v for k, v in merged.items() if k not in EXECUTION_KEYS}
    sampler = every["policy_sampler"]
    if sampler.get("policy_backend", "builtin") != "builtin":
        rest["policy_backend"] = sampler["policy_backend"]
    return execution, rest


CAMERA_TRACK_KEYS = ("occluded_max_s", "held_max_s")


def camera_track_params(extra_files: Sequence[Path] = (), *, params_dir: Path | None = None) -> dict[str, float]:
    """perception_state's track bounds in force for params/perception_state.yaml + extra files.

    The in-process runner's camera perception uses them as the node does, so a bound tried in one
    mode is the bound run in the other; a value the node would refuse is refused here, by name.
    """
    pdir = params_dir or default_params_dir()
    files = [f for f in (pdir / "perception_state.yaml",) if f.is_file()] + [Path(f) for f in extra_files]
    values = read_node_params(files, ["perception_state"]).values["perception_state"]
    out = {}
    for key, default, high in (("occluded_max_s", 30.0, 60.0), ("held_max_s", 10.0, 600.0)):
        v = values.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= float(v) <= high:
            msg = f"perception_state: parameter {key!r} must be a number in [0, {high}], got {v!r}"
            raise ParamsFileError(msg)
        out[key] = float(v)
    return out
