"""Layout of the abstract state s_t = P(o_{1:t}, l): named fields grouped in blocks, and the layout in use.

StateSpec describes a layout; STATE_SPEC is the one the perception front-end P produces
(sim/perception.py, whose docstring lists the fields with their units; the perception_state node
runs the same P on a real arm): 49 dims, identical for all five tasks, so one forward/inverse model
serves every task. The layout travels with datasets, bags (AbstractState.field_names / block_*) and
checkpoints, so a model trained on one layout refuses to score states of another.

It sits on the lowest floor (docs/layout.md) and imports nothing of the package: the simulator,
the policy backends, the method, the bags and the nodes all read it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field


class StateSpecError(ValueError):
    """A state layout is malformed or does not match the one expected."""


@dataclass(frozen=True)
class StateSpec:
    """Ordered field names of the state vector, with named contiguous blocks (e.g. 'ee_pos')."""

    field_names: tuple[str, ...]
    # block name -> (start, stop) into the state vector; blocks are contiguous and cover every field
    blocks: Mapping[str, tuple[int, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = tuple(self.field_names)
        object.__setattr__(self, "field_names", names)
        if not names:
            msg = "StateSpec needs at least one field name, got none"
            raise StateSpecError(msg)
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            msg = f"StateSpec field names must be unique, duplicated: {dup}"
            raise StateSpecError(msg)
        blocks = dict(self.blocks) if self.blocks else {"state": (0, len(names))}
        covered = [0] * len(names)
        for name, (start, stop) in blocks.items():
            if not (0 <= start < stop <= len(names)):
                msg = f"StateSpec block {name!r} = ({start}, {stop}) is outside 0..{len(names)}"
                raise StateSpecError(msg)
            for i in range(start, stop):
                covered[i] += 1
        if any(c != 1 for c in covered):
            msg = f"StateSpec blocks must cover every field exactly once, coverage={covered}"
            raise StateSpecError(msg)
        object.__setattr__(self, "blocks", dict(sorted(blocks.items(), key=lambda kv: kv[1][0])))

    @property
    def dim(self) -> int:
        """Length of the state vector."""
        return len(self.field_names)

    @property
    def digest(self) -> str:
        """Short stable hash of names and blocks, used to refuse mismatched checkpoints."""
        text = ";".join(self.field_names) + "|" + ";".join(
            f"{k}:{a}:{b}" for k, (a, b) in self.blocks.items()
        )
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def block(self, name: str) -> slice:
        """Slice of the state vector for a named block."""
        try:
            start, stop = self.blocks[name]
        except KeyError:
            msg = f"unknown state block {name!r}; known: {list(self.blocks)}"
            raise StateSpecError(msg) from None
        return slice(start, stop)

    def to_dict(self) -> dict[str, object]:
        """Plain-data form for JSON, checkpoints and messages."""
        return {"field_names": list(self.field_names), "blocks": {k: list(v) for k, v in self.blocks.items()}}

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> StateSpec:
        """Inverse of to_dict."""
        names = data.get("field_names")
        blocks = data.get("blocks", {})
        if not isinstance(names, Sequence) or isinstance(names, str):
            msg = f"StateSpec.from_dict needs a list 'field_names', got {type(names).__name__}"
            raise StateSpecError(msg)
        if not isinstance(blocks, Mapping):
            msg = f"StateSpec.from_dict needs a mapping 'blocks', got {type(blocks).__name__}"
            raise StateSpecError(msg)
        return cls(tuple(str(n) for n in names), {str(k): (int(v[0]), int(v[1])) for k, v in blocks.items()})

    def check_same(self, other: StateSpec, what: str = "state") -> None:
        """Raise StateSpecError naming the first difference when two layouts differ."""
        if self.digest == other.digest:
            return
        if self.dim != other.dim:
            msg = f"{what} layout mismatch: expected {self.dim} fields, got {other.dim}"
            raise StateSpecError(msg)
        for i, (a, b) in enumerate(zip(self.field_names, other.field_names, strict=True)):
            if a != b:
                msg = f"{what} layout mismatch at field {i}: expected {a!r}, got {b!r}"
                raise StateSpecError(msg)
        msg = f"{what} layout mismatch in blocks: expected {dict(self.blocks)}, got {dict(other.blocks)}"
        raise StateSpecError(msg)


# the task one-hot block and the stage one-hot block are part of the layout
TASK_NAMES = ("table_busy", "drawer_cycle", "lid_open", "shelf_insert", "part_assembly")
MAX_STAGES = 6


def _names() -> tuple[tuple[str, ...], dict[str, tuple[int, int]]]:
    blocks: list[tuple[str, list[str]]] = [
        ("ee_pos", ["ee_pos.x", "ee_pos.y", "ee_pos.z"]),
        ("ee_rot6", [f"ee_rot6.{i}" for i in range(6)]),
        ("ee_vel", ["ee_vel.x", "ee_vel.y", "ee_vel.z"]),
        ("gripper", ["gripper.opening", "gripper.command"]),
    ]
    for k in range(2):
        blocks.append(
            (
                f"obj{k}",
                [
                    f"obj{k}.rel_ee.x",
                    f"obj{k}.rel_ee.y",
                    f"obj{k}.rel_ee.z",
                    f"obj{k}.rel_goal.x",
                    f"obj{k}.rel_goal.y",
                    f"obj{k}.rel_goal.z",
                    f"obj{k}.present",
                ],
            )
        )
    blocks += [
        ("articulation", ["articulation.value", "articulation.present"]),
        ("wrench", ["force.x", "force.y", "force.z", "torque.x", "torque.y", "torque.z"]),
        ("stage", ["stage.progress"] + [f"stage.onehot{i}" for i in range(MAX_STAGES)]),
        ("task", [f"task.{t}" for t in TASK_NAMES]),
        ("grasp", ["grasp.flag"]),
    ]
    names: list[str] = []
    spans: dict[str, tuple[int, int]] = {}
    for bname, fields in blocks:
        spans[bname] = (len(names), len(names) + len(fields))
        names += fields
    return tuple(names), spans


_N, _B = _names()
STATE_SPEC = StateSpec(_N, _B)
