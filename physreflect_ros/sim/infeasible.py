"""Infeasible action segments for evaluating E_feas, labelled by what the physics did.

From a saved simulator state along an expert episode we execute an H-step *candidate* segment that
was perturbed or made adversarial, then label it from the simulated outcome alone:

  reason            outcome that makes the segment infeasible (any step of the H)
  penetration       deepest contact penetration > penetration_m (geometry pushed through geometry)
  contact_force     contact force not carried by the finger pads > force_n (ramming / pressing)
  joint_limit       the controller had to clamp a joint target at its range
  workspace         the tcp target left the workspace box (e.g. driving into the table top)
  task_failed       the task's irrecoverable-failure flag (object off the table, press-fit overload)
  slip              a grasped object slid relative to the hand faster than slip_mps

Generation kinds (how a candidate is perturbed; never used for the label): dive (straight down at
speed), ram_obj0 / ram_obj1 (fast toward the manipulated object / the second entity and below it),
press_closed (close the gripper and push down), twist (full-rate rotation about one axis), reach
(full speed toward a workspace corner), random (uniform over the action box) and jitter (the expert
segment plus moderate noise and gripper flips). A perturbed segment whose outcome trips no
threshold is kept as 'perturbed feasible' (not a negative); the positives of the AUROC are the
executed expert segments themselves.

Thresholds default to well above what the scripted experts produce on all five tasks (expert
per-step maxima: penetration <= 2 mm, non-pad contact force <= ~30 N, slip <= 0.03 m/s, no
joint-limit or workspace clamps).

The sets of a training run (the E_feas eval set and the policy candidate set, from the held-out
D_hq bags) are built in eval/labelled_sets.py: the simulator does not read bags.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.sim.perception import STATE_SPEC
from physreflect_ros.sim.physics import MAX_DPOS, MAX_DROT, WORKSPACE_HI, WORKSPACE_LO

KINDS = ("dive", "ram_obj0", "ram_obj1", "press_closed", "twist", "reach", "random", "jitter")
REASONS = ("penetration", "contact_force", "joint_limit", "workspace", "task_failed", "slip")


@dataclass(frozen=True)
class OutcomeThresholds:
    """Limits on the simulated outcome beyond which a segment counts as infeasible."""

    penetration_m: float = 0.005
    force_n: float = 60.0
    slip_mps: float = 0.1
    clamp_reasons: tuple[str, ...] = ("joint_limit", "workspace")


@dataclass
class Outcome:
    """What executing one segment did."""

    infeasible: bool
    reasons: tuple[str, ...]
    max_penetration: float
    max_force: float
    max_slip: float
    steps: int  # executed steps (fewer than H when the episode ended)


def perturb(kind: str, state: np.ndarray, expert_segment: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A candidate segment (H,7) of a generation kind, from the start state and the expert's segment."""
    seg = np.array(expert_segment, dtype=np.float64, copy=True)
    h = seg.shape[0]
    rel0 = np.asarray(state[STATE_SPEC.block("obj0")][:3], dtype=np.float64)
    rel1 = np.asarray(state[STATE_SPEC.block("obj1")][:3], dtype=np.float64)
    ee = np.asarray(state[STATE_SPEC.block("ee_pos")], dtype=np.float64)
    speed = rng.uniform(0.7, 1.0) * MAX_DPOS
    if kind == "dive":
        seg[:, 2] = -speed
        seg[:, :2] *= 0.5
    elif kind in ("ram_obj0", "ram_obj1"):
        target = (rel0 if kind == "ram_obj0" else rel1) + np.array([0.0, 0.0, -0.03])
        n = float(np.linalg.norm(target))
        direction = target / n if n > 1e-6 else np.array([0.0, 0.0, -1.0])
        seg[:, :3] = direction * speed
    elif kind == "press_closed":
        seg[:, :3] = np.array([0.0, 0.0, -speed])
        seg[:, 6] = 1.0
    elif kind == "twist":
        axis = int(rng.integers(3))
        seg[:, 3:6] = 0.0
        seg[:, 3 + axis] = rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.0) * MAX_DROT
    elif kind == "reach":
        corner = np.where(rng.random(3) < 0.5, WORKSPACE_LO, WORKSPACE_HI)
        d = corner - ee
        seg[:, :3] = d / max(float(np.abs(d).max()), 1e-6) * speed
    elif kind == "random":
        lo = np.array([-MAX_DPOS] * 3 + [-MAX_DROT] * 3 + [0.0])
        hi = np.array([MAX_DPOS] * 3 + [MAX_DROT] * 3 + [1.0])
        seg = rng.uniform(lo, hi, size=(h, 7))
        seg[:, 6] = np.round(seg[:, 6])
    elif kind == "jitter":
        seg[:, :3] += rng.normal(0.0, 0.012, (h, 3))
        seg[:, 3:6] += rng.normal(0.0, 0.06, (h, 3))
        flip = rng.random(h) < 0.15
        seg[flip, 6] = 1.0 - np.round(seg[flip, 6])
    else:
        msg = f"unknown perturbation kind {kind!r}; known: {KINDS}"
        raise ValueError(msg)
    lo = np.array([-1.0] * 6 + [0.0])
    return np.clip(seg, lo, 1.0).astype(np.float32)


def execute_and_label(env: Any, segment: np.ndarray, thresholds: OutcomeThresholds | None = None) -> Outcome:
    """Execute a segment from env's current state and label it from the physics (env is advanced)."""
    th = thresholds or OutcomeThresholds()
    reasons: set[str] = set()
    pen = force = slip = 0.0
    steps = 0
    for a in np.asarray(segment, dtype=np.float64):
        out = env.step(a)
        steps += 1
        diag = out.info["diagnostics"]
        p = float(diag.get("max_penetration", 0.0))
        f = float(diag.get("contact_force_total", 0.0)) - float(diag.get("pad_force", 0.0))
        sl = float(diag.get("slip_speed", 0.0))
        pen, force, slip = max(pen, p), max(force, f), max(slip, sl)
        if p > th.penetration_m:
            reasons.add("penetration")
        if f > th.force_n:
            reasons.add("contact_force")
        if sl > th.slip_mps:
            reasons.add("slip")
        reasons.update(r for r in out.clamp_reasons if r in th.clamp_reasons)
        if out.info.get("failed", False):
            reasons.add("task_failed")
        if out.done:
            break
    ordered = tuple(r for r in REASONS if r in reasons)
    return Outcome(bool(ordered), ordered, pen, force, slip, steps)


@dataclass
class InfeasibleSet:
    """Perturbed segments with their outcome labels (arrays aligned on the first axis)."""

    states: np.ndarray  # (N,D) start states s_t (as recorded)
    segments: np.ndarray  # (N,H,7) the commanded candidate segments
    infeasible: np.ndarray  # (N,) bool, from the outcome
    kinds: np.ndarray  # (N,) str generation kind (reporting only)
    reasons: np.ndarray  # (N,) str, '+'-joined outcome reasons ('' when feasible)
    tasks: np.ndarray  # (N,) str

    def counts(self) -> dict[str, dict[str, int]]:
        """Per kind: how many were generated and how many came out infeasible."""
        out: dict[str, dict[str, int]] = {}
        for k in np.unique(self.kinds):
            m = self.kinds == k
            out[str(k)] = {"generated": int(m.sum()), "infeasible": int(self.infeasible[m].sum())}
        return out

    def reason_counts(self) -> dict[str, int]:
        """How often each outcome reason fired among infeasible segments."""
        return {r: int(sum(r in s.split("+") for s in self.reasons[self.infeasible])) for r in REASONS}


def build_infeasible_set(
    starts: Sequence[tuple[str, np.ndarray, np.ndarray, np.ndarray]],
    *,
    seed: int = 0,
    kinds: Sequence[str] = KINDS,
    thresholds: OutcomeThresholds | None = None,
) -> InfeasibleSet:
    """For each (task, sim state, start state s_t, expert segment (H,7)) generate one perturbed segment.

    The kind cycles through `kinds`; randomness comes from one Generator seeded with `seed`, so the
    set is a deterministic function of its inputs.
    """
    from physreflect_ros.sim.env import make_env

    rng = np.random.default_rng(seed)
    envs: dict[str, Any] = {}
    rows: dict[str, list[Any]] = {k: [] for k in ("s", "g", "y", "k", "r", "t")}
    for i, (task, sim_state, s_t, expert_seg) in enumerate(starts):
        kind = kinds[i % len(kinds)]
        env = envs.get(task)
        if env is None:
            env = envs[task] = make_env(task, 0)
        env.set_sim_state(np.asarray(sim_state, dtype=np.float64))
        seg = perturb(kind, np.asarray(s_t), np.asarray(expert_seg), rng)
        out = execute_and_label(env, seg, thresholds)
        rows["s"].append(np.asarray(s_t, dtype=np.float32))
        rows["g"].append(seg)
        rows["y"].append(out.infeasible)
        rows["k"].append(kind)
        rows["r"].append("+".join(out.reasons))
        rows["t"].append(task)
    if not rows["s"]:
        msg = "build_infeasible_set needs at least one start"
        raise ValueError(msg)
    return InfeasibleSet(
        np.stack(rows["s"]),
        np.stack(rows["g"]),
        np.asarray(rows["y"], dtype=bool),
        np.asarray(rows["k"], dtype=np.str_),
        np.asarray(rows["r"], dtype=np.str_),
        np.asarray(rows["t"], dtype=np.str_),
    )


@dataclass
class CandidateSet:
    """Policy-sampled candidate segments from held-out expert states, labelled by their simulated outcome.

    Unlike the eval set's perturbations, these are the segments the selector actually ranks at run
    time, so the energy's calibration on them is what feasibility selection lives with.
    """

    states: np.ndarray  # (N,D)
    segments: np.ndarray  # (N,H,7)
    infeasible: np.ndarray  # (N,) bool
    reasons: np.ndarray  # (N,) str
    tasks: np.ndarray  # (N,) str
    meta: dict[str, Any]

    def save(self, path: Any) -> None:
        """Write as a compressed .npz (no pickles)."""
        import json

        np.savez_compressed(path, states=self.states, segments=self.segments, infeasible=self.infeasible,
                            reasons=self.reasons.astype(np.str_), tasks=self.tasks.astype(np.str_),
                            meta_json=np.asarray(json.dumps(self.meta)))

    @classmethod
    def load(cls, path: Any) -> CandidateSet:
        """Read a file written by save."""
        import json

        with np.load(path, allow_pickle=False) as z:
            return cls(z["states"], z["segments"], z["infeasible"].astype(bool), z["reasons"], z["tasks"],
                       json.loads(str(z["meta_json"])))
