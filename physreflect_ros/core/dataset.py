"""The transition dataset D (D_mix, D_hq, D_fail rows): (s_t, a_t, s_{t+1}) with episode and step ids.

Read from bags by bag.dataset, trained on by core.training (Phase I), scored by core.evaluation;
it sits below both so that evaluation does not import training.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from physreflect_ros.core.errors import ConfigError, DatasetError
from physreflect_ros.core.state_spec import StateSpec


@dataclass
class TransitionDataset:
    """Transitions (s_t, a_t, s_{t+1}) with episode/step ids so H-step segments can be formed."""

    states: np.ndarray  # (N,D)
    actions: np.ndarray  # (N,A)
    next_states: np.ndarray  # (N,D)
    episode_ids: np.ndarray  # (N,) int
    step_ids: np.ndarray  # (N,) int, consecutive within an episode
    instruction_ids: np.ndarray | None = None  # (N,) index into instructions; None = all 0
    instructions: tuple[str, ...] = ("",)
    feasible: np.ndarray | None = None  # (N,) bool label, optional (evaluation only)
    # (N,A) the action the actor *commanded* at each step, the policy's imitation target; None = actions.
    # They differ for DART data, whose executed (applied) actions carry injected noise.
    labels: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.states = np.ascontiguousarray(self.states, dtype=np.float32)
        self.actions = np.ascontiguousarray(self.actions, dtype=np.float32)
        self.next_states = np.ascontiguousarray(self.next_states, dtype=np.float32)
        n = self.states.shape[0] if self.states.ndim == 2 else -1
        if self.states.ndim != 2 or self.next_states.shape != self.states.shape:
            msg = f"states and next_states must both be (N,D), got {self.states.shape} and {self.next_states.shape}"
            raise DatasetError(msg)
        if self.actions.ndim != 2 or self.actions.shape[0] != n:
            msg = f"actions must be ({n},A), got {self.actions.shape}"
            raise DatasetError(msg)
        self.episode_ids = np.asarray(self.episode_ids, dtype=np.int64).reshape(-1)
        self.step_ids = np.asarray(self.step_ids, dtype=np.int64).reshape(-1)
        if self.episode_ids.shape[0] != n or self.step_ids.shape[0] != n:
            msg = (
                f"episode_ids and step_ids must have {n} entries, "
                f"got {self.episode_ids.shape[0]} and {self.step_ids.shape[0]}"
            )
            raise DatasetError(msg)
        if self.instruction_ids is None:
            self.instruction_ids = np.zeros(n, dtype=np.int64)
        self.instruction_ids = np.asarray(self.instruction_ids, dtype=np.int64).reshape(-1)
        self.instructions = tuple(str(s) for s in self.instructions)
        if self.instruction_ids.shape[0] != n:
            msg = f"instruction_ids must have {n} entries, got {self.instruction_ids.shape[0]}"
            raise DatasetError(msg)
        if n and (self.instruction_ids.min() < 0 or self.instruction_ids.max() >= len(self.instructions)):
            msg = (
                f"instruction_ids must index {len(self.instructions)} instructions, "
                f"got range [{self.instruction_ids.min()}, {self.instruction_ids.max()}]"
            )
            raise DatasetError(msg)
        if self.feasible is not None:
            self.feasible = np.asarray(self.feasible, dtype=bool).reshape(-1)
            if self.feasible.shape[0] != n:
                msg = f"feasible must have {n} entries, got {self.feasible.shape[0]}"
                raise DatasetError(msg)
        if self.labels is not None:
            self.labels = np.ascontiguousarray(self.labels, dtype=np.float32)
            if self.labels.shape != self.actions.shape:
                msg = f"labels must have the shape of actions {self.actions.shape}, got {self.labels.shape}"
                raise DatasetError(msg)
        for name in ("states", "actions", "next_states", "labels"):
            if getattr(self, name) is not None and not np.all(np.isfinite(getattr(self, name))):
                msg = f"{name} contains NaN/inf"
                raise DatasetError(msg)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def state_dim(self) -> int:
        """D."""
        return int(self.states.shape[1])

    @property
    def action_dim(self) -> int:
        """A."""
        return int(self.actions.shape[1])

    def segment_starts(self, horizon: int) -> np.ndarray:
        """Rows i such that rows i..i+H-1 are consecutive steps of one episode."""
        n = len(self)
        if horizon < 1:
            msg = f"horizon must be >= 1, got {horizon}"
            raise DatasetError(msg)
        if n < horizon:
            return np.zeros(0, dtype=np.int64)
        m = n - horizon + 1
        ok = np.ones(m, dtype=bool)
        for h in range(1, horizon):
            ok &= self.episode_ids[h : h + m] == self.episode_ids[:m]
            ok &= self.step_ids[h : h + m] == self.step_ids[:m] + h
        return np.nonzero(ok)[0].astype(np.int64)

    def run_ends(self) -> np.ndarray:
        """(N,) row index of the last row of each row's run of consecutive steps of one episode."""
        n = len(self)
        # row i ends its run unless row i+1 is the same episode's next step
        cont = (self.episode_ids[1:] == self.episode_ids[:-1]) & (self.step_ids[1:] == self.step_ids[:-1] + 1)
        last_rows = np.append(np.nonzero(~cont)[0], n - 1) if n else np.zeros(0, dtype=np.int64)
        return last_rows[np.searchsorted(last_rows, np.arange(n))].astype(np.int64)

    def padded_starts(self, horizon: int, ends: np.ndarray | None = None) -> np.ndarray:
        """Rows a padded segment may start at: H steps follow, or only its episode's last steps do.

        A run that ends at a gap in the step ids (a lost Transition) is not padded: a hold there
        would teach a stop in mid-episode. Its last H-1 rows start no segment, as in segment_starts.
        ends: run_ends(), when the caller has it already.
        """
        n = len(self)
        ends = self.run_ends() if ends is None else np.asarray(ends, dtype=np.int64)
        rows = np.arange(n, dtype=np.int64)
        nxt = np.minimum(ends + 1, max(n - 1, 0))
        episode_last = (ends == n - 1) | (self.episode_ids[nxt] != self.episode_ids[ends])
        return rows[episode_last | (rows + horizon - 1 <= ends)]

    def padded_label_segments(
        self, horizon: int, starts: np.ndarray, keep_dims: Sequence[int] = (), ends: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Label segments from any row; steps past the run's last step repeat its keep_dims, others are 0.

        With delta actions and keep_dims = the gripper that is a hold, "stay where the episode
        ended"; with every dim the last action goes on (a task that ends mid-push keeps pushing).
        Without padding no segment starts in an episode's last H-1 steps, and the tasks that end on
        the gripper's release never train the policy to start one. ends: run_ends(), when the
        caller draws many batches from one dataset.
        """
        st = np.asarray(starts, dtype=np.int64)
        if horizon < 1:
            msg = f"horizon must be >= 1, got {horizon}"
            raise DatasetError(msg)
        if st.size and (st.min() < 0 or st.max() >= len(self)):
            msg = f"segment starts must index the {len(self)} rows, got range [{st.min()}, {st.max()}]"
            raise DatasetError(msg)
        bad = [d for d in keep_dims if not 0 <= d < self.action_dim]
        if bad:
            msg = f"keep_dims {bad} are outside the {self.action_dim} action dims"
            raise DatasetError(msg)
        labels = self.actions if self.labels is None else self.labels
        if ends is None:
            ends = self.run_ends()
        ends = np.asarray(ends, dtype=np.int64)
        if ends.shape != (len(self),):
            msg = f"ends must be run_ends() of these {len(self)} rows, got shape {ends.shape}"
            raise DatasetError(msg)
        end = ends[st]
        idx = st[:, None] + np.arange(horizon)[None]
        past = idx > end[:, None]
        segs = labels[np.minimum(idx, end[:, None])].copy()
        hold = np.zeros(self.action_dim, dtype=bool)
        hold[list(keep_dims)] = True
        segs[past[:, :, None] & ~hold[None, None, :]] = 0.0
        return self.states[st], segs, self.instruction_ids[st]  # type: ignore[index]

    def segments(self, horizon: int, starts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(start states (M,D), action segments (M,H,A), instruction ids (M,)) for segment starts."""
        st = self.segment_starts(horizon) if starts is None else np.asarray(starts, dtype=np.int64)
        idx = st[:, None] + np.arange(horizon)[None]
        return self.states[st], self.actions[idx], self.instruction_ids[st]  # type: ignore[index]

    def label_segments(
        self, horizon: int, starts: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Like segments, with the commanded actions (the policy's targets) instead of the executed ones."""
        s0, segs, iid = self.segments(horizon, starts)
        if self.labels is None:
            return s0, segs, iid
        st = self.segment_starts(horizon) if starts is None else np.asarray(starts, dtype=np.int64)
        return s0, self.labels[st[:, None] + np.arange(horizon)[None]], iid

    def instruction_strings(self, ids: np.ndarray) -> list[str]:
        """Instruction text of instruction ids."""
        return [self.instructions[int(i)] for i in ids]

    def subset(self, rows: np.ndarray) -> TransitionDataset:
        """Rows selected by a boolean mask or an index array (order kept)."""
        r = np.asarray(rows)
        if r.dtype == bool:
            r = np.nonzero(r)[0]
        ids = self.instruction_ids if self.instruction_ids is not None else np.zeros(len(self), dtype=np.int64)
        return TransitionDataset(
            self.states[r],
            self.actions[r],
            self.next_states[r],
            self.episode_ids[r],
            self.step_ids[r],
            ids[r],
            self.instructions,
            None if self.feasible is None else self.feasible[r],
            None if self.labels is None else self.labels[r],
        )

    def split_episodes(self, fraction: float, seed: int = 0) -> tuple[TransitionDataset, TransitionDataset]:
        """(kept, held-out) split by whole episodes; held-out gets ~fraction of the episodes."""
        if not 0.0 <= fraction < 1.0:
            msg = f"held-out fraction must be in [0, 1), got {fraction}"
            raise ConfigError(msg)
        eps = np.unique(self.episode_ids)
        rng = np.random.default_rng(seed)
        n_held = round(fraction * eps.size)
        held = set(rng.permutation(eps)[:n_held].tolist())
        mask = np.isin(self.episode_ids, list(held))
        return self.subset(~mask), self.subset(mask)

    def save_npz(self, path: str | Path, spec: StateSpec | None = None) -> None:
        """Write the dataset (and optionally its StateSpec as JSON) to an .npz file."""
        arrays: dict[str, Any] = {
            "states": self.states,
            "actions": self.actions,
            "next_states": self.next_states,
            "episode_ids": self.episode_ids,
            "step_ids": self.step_ids,
            "instruction_ids": self.instruction_ids,
            "instructions": np.asarray(self.instructions, dtype=np.str_),
        }
        if self.feasible is not None:
            arrays["feasible"] = self.feasible
        if self.labels is not None:
            arrays["labels"] = self.labels
        if spec is not None:
            arrays["state_spec_json"] = np.asarray(json.dumps(spec.to_dict()))
        np.savez_compressed(path, **arrays)

    @classmethod
    def load_npz(cls, path: str | Path) -> tuple[TransitionDataset, StateSpec | None]:
        """Read a dataset written by save_npz (or by the bag exporter) and its StateSpec if present."""
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ("states", "actions", "next_states", "episode_ids", "step_ids") if k not in z]
            if missing:
                msg = f"{path}: missing arrays {missing}, has {sorted(z.files)}"
                raise DatasetError(msg)
            spec = StateSpec.from_dict(json.loads(str(z["state_spec_json"]))) if "state_spec_json" in z else None
            ds = cls(
                z["states"],
                z["actions"],
                z["next_states"],
                z["episode_ids"],
                z["step_ids"],
                z.get("instruction_ids"),
                tuple(z["instructions"].tolist()) if "instructions" in z else ("",),
                z.get("feasible"),
                z.get("labels"),
            )
        return ds, spec


def concat(parts: Sequence[TransitionDataset]) -> TransitionDataset:
    """Concatenate datasets: episode ids offset so they stay distinct, instructions merged."""
    if len(parts) == 1:
        return parts[0]
    instr: dict[str, int] = {}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("s", "a", "sn", "ep", "st", "ii", "lab")}
    offset = 0
    for p in parts:
        remap = np.asarray([instr.setdefault(t, len(instr)) for t in p.instructions], dtype=np.int64)
        ids = p.instruction_ids if p.instruction_ids is not None else np.zeros(len(p), dtype=np.int64)
        _, ep = np.unique(p.episode_ids, return_inverse=True)
        cols["s"].append(p.states)
        cols["a"].append(p.actions)
        cols["lab"].append(p.labels if p.labels is not None else p.actions)
        cols["sn"].append(p.next_states)
        cols["ep"].append(ep.reshape(-1) + offset)
        cols["st"].append(p.step_ids)
        cols["ii"].append(remap[ids])
        offset += int(ep.max()) + 1 if len(p) else 0
    return TransitionDataset(
        np.concatenate(cols["s"]),
        np.concatenate(cols["a"]),
        np.concatenate(cols["sn"]),
        np.concatenate(cols["ep"]),
        np.concatenate(cols["st"]),
        np.concatenate(cols["ii"]),
        tuple(instr),
        labels=np.concatenate(cols["lab"]),
    )
