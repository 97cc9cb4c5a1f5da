"""Corrective actions a_succ for teacher-labelled failures: D_ref = (s_t, a_fail, g, a_succ) (Algorithm 1, Phase II).

For each failure of D_fail that carries the simulator state before its step:

  1. restore that state (through a CorrectionSim, so this module stays simulator-free) and, as a
     check of the restore, re-execute a_fail: the re-observed s_{t+1} should equal the recorded one
     (`replay_error`, max abs difference in raw state units; NaN when D_fail has no s_{t+1});
  2. sample K' candidates from the policy conditioned on l (+) g, with the sampling adjustments the
     guidance token asks for (GuidanceState.sampling: K, H and temperature, as at deployment);
  3. score them with E_feas and roll the lowest-energy ones out, each from the restored state: open
     loop for `rollout_steps` control steps (the segment as sampled), then, when a Continuation is
     given, `continue_steps` more steps chosen by it (the plain feasibility-only controller), so a
     correction is judged by where it leads within the eval's recovery window, not by one segment;
  4. keep the first candidate that resolves the failure: the episode did not fail in the rollout and
       criterion 'discrepancy': the first step's delta stays within tau_delta (F now predicts the
                                  outcome: the physically inconsistent transition is gone),
       criterion 'progress':    a stage completes within the rollout (what eval counts as recovery),
       criterion 'any' (default): either of the two.
     Failures with no resolving candidate after `attempts` sampling rounds are reported, not kept.
     Under sensor noise (the mild and strong disturbance levels) the first criterion is rarely
     reachable: tau_delta is calibrated on noise-free steps and the object-position noise alone
     exceeds the obj0 tolerance, so there 'progress' is what finds corrections.

a_succ is the whole sampled segment (policy horizon H, commanded actions), the label the policy's
L_act is computed on. Everything is seeded from (config.seed, D_fail row, attempt), so a rerun
builds the same D_ref.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.errors import ConfigError, DatasetError
from physreflect_ros.core.guidance import TOKENS, GuidanceState, augment, lookup
from physreflect_ros.core.reflection import discrepancy
from physreflect_ros.core.state_spec import StateSpec

CRITERIA = ("any", "discrepancy", "progress")
D_REF_FORMAT = "physreflect.d_ref"


@dataclass(frozen=True)
class SimStep:
    """What one control step from a restored state did."""

    state: np.ndarray  # s_{t+1} (D,) abstract state after the step
    applied: np.ndarray  # (7,) action the arm executed after clamping
    stage_advanced: bool
    failed: bool  # irrecoverable task failure (ends the episode)
    done: bool
    success: bool
    diagnostics: Mapping[str, float] = field(default_factory=dict)


class CorrectionSim(Protocol):
    """A simulator that can be put back into a recorded state (sim.restore.SimRestorer)."""

    def restore(self, task: str, sim_state: np.ndarray, disturbances: str) -> np.ndarray: ...

    def step(self, action: np.ndarray) -> SimStep: ...


class Continuation(Protocol):
    """Who acts after the open-loop correction (ControllerContinuation: the feasibility-only loop)."""

    def start(self, instruction: str, seed: int) -> None: ...

    def act(self, state: np.ndarray, step: int) -> np.ndarray: ...


class ControllerContinuation:
    """Continuation by a Controller (Algorithm 2 without reflection: sample, score, select, execute)."""

    def __init__(self, controller: Any) -> None:
        self.controller = controller

    def start(self, instruction: str, seed: int) -> None:
        """Reset the controller for one rollout (its candidates are a function of the seed and step)."""
        self.controller.start_episode(seed, instruction)

    def act(self, state: np.ndarray, step: int) -> np.ndarray:
        """The first action of the selected segment."""
        return np.asarray(self.controller.decide(state, step).selection.segment[0], dtype=np.float32)


@dataclass
class CorrectionConfig:
    """How hard to look for a corrective action per failure."""

    k: int = 16  # candidates per round before the guidance's K scale
    horizon: int = 8  # H before the guidance's H scale (energies are computed over it)
    temperature: float = 1.0  # before the guidance's temperature scale
    max_k: int = 128
    attempts: int = 2  # sampling rounds per failure (fresh seed each)
    max_rollouts: int = 12  # candidates rolled out per round, lowest E_feas first
    rollout_steps: int = 8  # open-loop control steps of each rollout (0.1 s each)
    continue_steps: int = 12  # closed-loop steps after it when a Continuation is given (8 + 12 = eval's window)
    criterion: str = "any"
    seed: int = 0
    check_replay: bool = True  # re-execute a_fail first (restore fidelity)

    def __post_init__(self) -> None:
        checks = {
            "k": 1 <= self.k <= 1024, "horizon": 1 <= self.horizon <= 64, "temperature": 0 < self.temperature <= 10,
            "max_k": self.max_k >= 1, "attempts": 1 <= self.attempts <= 50, "max_rollouts": self.max_rollouts >= 1,
            "rollout_steps": 1 <= self.rollout_steps <= 64, "criterion": self.criterion in CRITERIA,
            "continue_steps": 0 <= self.continue_steps <= 500,
        }
        for name, ok in checks.items():
            if not ok:
                msg = f"CorrectionConfig.{name} is out of range: {getattr(self, name)!r}"
                raise ConfigError(msg)


@dataclass(frozen=True)
class FailureCase:
    """One D_fail row with what restoring it needs."""

    index: int  # row in D_fail
    s_t: np.ndarray  # (D,)
    a_fail: np.ndarray  # (7,) first executed action of the failing step
    delta: np.ndarray  # (D,) recorded delta_t
    instruction: str  # l, without guidance
    task: str
    sim_state: np.ndarray  # empty when the bag did not store it
    disturbances: str  # level the episode ran under: the restored rollouts run under the same
    group: str  # episode key (held-out splits keep whole episodes together)
    s_next: np.ndarray | None = None  # recorded s_{t+1}: the restore check compares the replayed one with it


@dataclass
class Correction:
    """Outcome of the search for one failure."""

    index: int
    token: str
    resolved: bool
    reason: str  # 'discrepancy', 'progress', 'discrepancy+progress', or why nothing was kept
    segment: np.ndarray | None = None  # a_succ (H,7)
    attempt: int = -1
    rollouts: int = 0
    first_delta_norm: float = math.nan
    energy: float = math.nan
    replay_error: float = math.nan


def _seed(*parts: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(p) & 0xFFFFFFFF for p in parts]))


def _rollout(sim: CorrectionSim, first: SimStep, segment: np.ndarray, continuation: Continuation | None,
             continue_steps: int) -> tuple[bool, bool]:
    """(stage advanced, task failed) over the rest of the segment, then the continuation's steps."""
    advanced, failed, done, state = first.stage_advanced, first.failed, first.done, first.state
    for a in segment:
        if done:
            break
        out = sim.step(a)
        advanced, failed, done, state = advanced or out.stage_advanced, failed or out.failed, out.done, out.state
    if continuation is not None:
        for j in range(continue_steps):
            if done or advanced:
                break
            out = sim.step(continuation.act(state, j))
            advanced, failed, done, state = out.stage_advanced, failed or out.failed, out.done, out.state
    return advanced, failed


def find_correction(
    case: FailureCase, token: str, *, policy: Any, scorer: Any, tau: TauDelta, spec: StateSpec, sim: CorrectionSim,
    config: CorrectionConfig, continuation: Continuation | None = None,
) -> Correction:
    """Search a resolving a_succ for one failure under guidance `token` (module docstring)."""
    lookup(token)
    if case.sim_state.size == 0 or not np.all(np.isfinite(case.sim_state)):
        return Correction(case.index, token, False, "no simulator state recorded")
    cfg = config
    replay_error = math.nan
    if cfg.check_replay and case.s_next is not None and np.all(np.isfinite(case.s_next)):
        sim.restore(case.task, case.sim_state, case.disturbances)
        again = sim.step(case.a_fail)
        replay_error = float(np.max(np.abs(again.state - case.s_next)))
    gs = GuidanceState()
    gs.apply(token)
    k, h, temp = gs.sampling(cfg.k, cfg.horizon, cfg.temperature, cfg.max_k)
    native = int(getattr(policy, "default_horizon", h))
    # the label is a whole native segment (L_act is the NLL of H actions), whatever H the guidance scores
    h_sample = max(h, native, cfg.rollout_steps)
    instruction = augment(case.instruction, token)
    rollouts = 0
    for attempt in range(cfg.attempts):
        rng = _seed(cfg.seed, case.index, attempt)
        cands = np.asarray(policy.sample(case.s_t, instruction, k=k, horizon=h_sample, temperature=temp, rng=rng),
                           dtype=np.float32)
        res = scorer.score(case.s_t, cands[:, :h])
        order = np.argsort(res.energies, kind="stable")[: cfg.max_rollouts]
        for i in order:
            rollouts += 1
            sim.restore(case.task, case.sim_state, case.disturbances)
            first = sim.step(cands[i, 0])
            d = discrepancy(first.state, res.predicted_states[i, 0], tau, spec)
            cont = None
            if continuation is not None and cfg.continue_steps:
                cont = continuation
                cont.start(case.instruction, int(_seed(cfg.seed, case.index, attempt, int(i)).integers(2**31)))
            advanced, failed = _rollout(sim, first, cands[i, 1: cfg.rollout_steps], cont, cfg.continue_steps)
            ok_disc, ok_prog = not d.exceeded, advanced
            ok = {"any": ok_disc or ok_prog, "discrepancy": ok_disc, "progress": ok_prog}[cfg.criterion]
            if ok and not failed:
                why = "+".join(n for n, v in (("discrepancy", ok_disc), ("progress", ok_prog)) if v)
                seg = cands[i, :native] if cands.shape[1] >= native else cands[i]
                return Correction(case.index, token, True, why, seg.copy(), attempt, rollouts, d.norm,
                                  float(res.energies[i]), replay_error)
    return Correction(case.index, token, False, f"none of {rollouts} rollouts resolved it", None, -1, rollouts,
                      replay_error=replay_error)


@dataclass
class DRef:
    """Resolved failures: (s_t, a_fail, delta_t, l, g, a_succ) with their episode groups."""

    s_t: np.ndarray  # (N, D)
    a_fail: np.ndarray  # (N, 7)
    delta: np.ndarray  # (N, D)
    instructions: list[str]  # l (the policy is trained on augment(l, g))
    tokens: list[str]  # g
    a_succ: np.ndarray  # (N, H, 7)
    groups: np.ndarray  # (N,) episode keys
    rows: np.ndarray  # (N,) D_fail rows
    layout_digest: str = ""

    def __post_init__(self) -> None:
        n = len(self.tokens)
        lens = {len(self.s_t), len(self.a_fail), len(self.delta), len(self.instructions), len(self.a_succ),
                len(self.groups), len(self.rows)}
        if lens != {n}:
            msg = f"D_ref columns differ in length: {sorted(lens)} (tokens: {n})"
            raise DatasetError(msg)
        bad = [t for t in self.tokens if t not in TOKENS]
        if bad:
            msg = f"D_ref holds tokens outside the vocabulary: {sorted(set(bad))}"
            raise DatasetError(msg)

    def __len__(self) -> int:
        return len(self.tokens)

    def check_fits(self, spec: StateSpec, *, what: str = "D_ref", horizon: int | None = None,
                   a_dim: int | None = None, need_rows: bool = True) -> None:
        """DatasetError naming the mismatch when these rows do not fit a model's state layout (and segments)."""
        if need_rows and len(self) == 0:
            msg = f"{what} holds no rows"
            raise DatasetError(msg)
        dims = self.s_t.shape[1] if self.s_t.ndim == 2 else "-"
        if dims != spec.dim or (self.layout_digest and self.layout_digest != spec.digest):
            msg = (f"{what} has states of {dims} dims, layout {self.layout_digest[:12] or '-'}; "
                   f"the models' StateSpec has {spec.dim} dims, layout {spec.digest[:12]}")
            raise DatasetError(msg)
        steps, width = (self.a_succ.shape[1:3] if self.a_succ.ndim == 3 else ("-", "-"))
        if (horizon is not None and steps != horizon) or (a_dim is not None and width != a_dim):
            msg = (f"{what} segments are ({steps}, {width}) (steps, action dims); the policy's horizon is "
                   f"{horizon}: it trains {horizon}-step segments of {a_dim if a_dim is not None else width} dims")
            raise DatasetError(msg)

    def save_npz(self, path: str | Path) -> None:
        """Write D_ref (with its state layout digest) to one .npz."""
        np.savez_compressed(
            path, format=np.array(D_REF_FORMAT), s_t=self.s_t, a_fail=self.a_fail, delta=self.delta,
            instructions=np.array(self.instructions, dtype=str), tokens=np.array(self.tokens, dtype=str),
            a_succ=self.a_succ, groups=np.array(self.groups, dtype=str), rows=self.rows,
            layout_digest=np.array(self.layout_digest),
        )

    @classmethod
    def load_npz(cls, path: str | Path, spec: StateSpec | None = None) -> DRef:
        """Read a D_ref .npz; refuses another state layout than `spec`."""
        p = Path(path)
        try:
            z = np.load(p, allow_pickle=False)
        except (OSError, ValueError) as exc:
            msg = f"cannot read D_ref {p}: {exc}"
            raise DatasetError(msg) from exc
        with z:
            if "format" not in z or str(z["format"]) != D_REF_FORMAT:
                msg = f"{p} is not a D_ref file (written by `physreflect train phase2`)"
                raise DatasetError(msg)
            d = cls(z["s_t"], z["a_fail"], z["delta"], [str(x) for x in z["instructions"]],
                    [str(x) for x in z["tokens"]], z["a_succ"], z["groups"].astype(str), z["rows"],
                    str(z["layout_digest"]))
        if spec is not None:
            # a file without a digest is refused too: load_npz is where a layout is proven, not assumed
            d.check_fits(spec, what=f"refusing {p}:", need_rows=False)
            if not d.layout_digest:
                msg = f"refusing {p}: it records no state layout; the models' layout is {spec.digest[:12]}"
                raise DatasetError(msg)
        return d


@dataclass
class DRefReport:
    """How the corrective search went."""

    attempted: int = 0
    resolved: int = 0
    no_sim_state: int = 0
    by_reason: dict[str, int] = field(default_factory=dict)
    by_token: dict[str, dict[str, int]] = field(default_factory=dict)  # token -> attempted / resolved
    by_task: dict[str, dict[str, int]] = field(default_factory=dict)
    rollouts: int = 0
    replay_error_max: float = math.nan
    replay_error_median: float = math.nan
    wall_s: float = 0.0

    @property
    def resolve_rate(self) -> float:
        """Resolved share of the failures that could be restored."""
        n = self.attempted - self.no_sim_state
        return self.resolved / n if n else math.nan

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"attempted": self.attempted, "resolved": self.resolved, "no_sim_state": self.no_sim_state,
                "resolve_rate": self.resolve_rate, "by_reason": self.by_reason, "by_token": self.by_token,
                "by_task": self.by_task, "rollouts": self.rollouts, "replay_error_max": self.replay_error_max,
                "replay_error_median": self.replay_error_median, "wall_s": round(self.wall_s, 2)}


def build_d_ref(
    cases: Sequence[FailureCase], tokens: Sequence[str], *, policy: Any, scorer: Any, tau: TauDelta, spec: StateSpec,
    sim: CorrectionSim, config: CorrectionConfig, on_case: Callable[[Correction], None] | None = None,
    continuation: Continuation | None = None,
) -> tuple[DRef, DRefReport, list[Correction]]:
    """Search a correction for every case (labelled with tokens[i]); D_ref holds the resolved ones."""
    if len(cases) != len(tokens):
        msg = f"{len(cases)} failure cases but {len(tokens)} guidance labels"
        raise DatasetError(msg)
    t0 = time.perf_counter()
    rep = DRefReport()
    found: list[Correction] = []
    keep: list[tuple[FailureCase, Correction]] = []
    replay: list[float] = []
    for case, token in zip(cases, tokens, strict=True):
        c = find_correction(case, token, policy=policy, scorer=scorer, tau=tau, spec=spec, sim=sim, config=config,
                            continuation=continuation)
        found.append(c)
        rep.attempted += 1
        rep.rollouts += c.rollouts
        if not math.isnan(c.replay_error):
            replay.append(c.replay_error)
        no_state = c.reason == "no simulator state recorded"
        rep.no_sim_state += int(no_state)
        why = c.reason if c.resolved or no_state else "unresolved"
        rep.by_reason[why] = rep.by_reason.get(why, 0) + 1
        for table, key in ((rep.by_token, token), (rep.by_task, case.task)):
            cell = table.setdefault(key, {"attempted": 0, "resolved": 0})
            cell["attempted"] += int(not no_state)
            cell["resolved"] += int(c.resolved)
        if c.resolved:
            rep.resolved += 1
            keep.append((case, c))
        if on_case is not None:
            on_case(c)
    if replay:
        rep.replay_error_max = float(np.max(replay))
        rep.replay_error_median = float(np.median(replay))
    rep.wall_s = time.perf_counter() - t0
    dim = spec.dim
    h = max((c.segment.shape[0] for _, c in keep if c.segment is not None), default=1)
    d_ref = DRef(
        np.array([k.s_t for k, _ in keep], dtype=np.float32).reshape(-1, dim),
        np.array([k.a_fail for k, _ in keep], dtype=np.float32).reshape(-1, 7),
        np.array([k.delta for k, _ in keep], dtype=np.float32).reshape(-1, dim),
        [k.instruction for k, _ in keep], [c.token for _, c in keep],
        np.array([c.segment for _, c in keep], dtype=np.float32).reshape(-1, h, 7),
        np.array([k.group for k, _ in keep], dtype=str), np.array([k.index for k, _ in keep], dtype=np.int64),
        spec.digest,
    )
    return d_ref, rep, found
