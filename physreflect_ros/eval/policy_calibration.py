"""tau_delta and tau_E fitted to the policy they judge, from its own closed-loop episodes.

Training calibrates both thresholds on expert segments: tau_E then accepts a quarter of this
policy's candidates and tau_delta flags half the steps of its *successful* episodes, so a flag
says little. Here the policy runs closed loop on development scenes (the first candidate of each
K-set is executed, as base does; every candidate is scored), and:

  tau_delta  per-dim scale = the std of delta_t = s_{t+1} - F(s_t, a_t) over the steps of
             successful episodes; dims that never move there (task one-hot, constant flags) are
             left out of every norm (scale 1e9) and blocks made only of them are not tested; then
             the global and per-block tolerances at the Bonferroni-corrected quantile
             (calibration.calibrate_tau_delta). A flag is a step that a successful run of this
             policy does not show.
  tau_E      the quantile of E_feas over all K candidates drawn at the states of successful
             episodes (conformal-style: what this policy's candidates look like when it succeeds).

Episodes alternate between a calibration half (even index) and a held-out half (odd index) on which
the flagged shares are reported: in successful and in failed episodes, and how often a flag is
followed by no stage completion within `window` steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

EXCLUDED_SCALE = 1e9  # a dim divided by this contributes nothing to a norm
MIN_STD = 1e-6


@dataclass
class PolicySteps:
    """Every executed step of the policy's episodes, with the energies of the K-set it came from."""

    states: list[np.ndarray] = field(default_factory=list)
    actions: list[np.ndarray] = field(default_factory=list)  # commanded (what F predicts from, online)
    applied: list[np.ndarray] = field(default_factory=list)  # after the arm's clamps (what F and G fit)
    step: list[int] = field(default_factory=list)
    next_states: list[np.ndarray] = field(default_factory=list)
    candidates: list[np.ndarray] = field(default_factory=list)  # (K,H,A) per step
    episode: list[int] = field(default_factory=list)
    stage_advanced: list[bool] = field(default_factory=list)
    episodes: list[dict[str, Any]] = field(default_factory=list)  # task, sim_seed, success, failed, steps

    def arrays(self) -> dict[str, np.ndarray]:
        """Stacked arrays."""
        return {"states": np.stack(self.states), "actions": np.stack(self.actions),
                "applied": np.stack(self.applied), "step": np.asarray(self.step),
                "next_states": np.stack(self.next_states), "episode": np.asarray(self.episode),
                "stage_advanced": np.asarray(self.stage_advanced, dtype=bool)}


def collect_policy_steps(controller: Any, tasks: Sequence[str], seed: int | Sequence[int], episodes: int, *,
                         max_steps: int = 0, progress: Callable[[dict[str, Any]], None] | None = None) -> PolicySteps:
    """Run the controller's policy closed loop (first candidate of each K-set executed) and keep every step."""
    from physreflect_ros.graph.episode import episode_seed
    from physreflect_ros.sim.env import make_env

    out = PolicySteps()
    cfg = controller.config
    seeds = [seed] if isinstance(seed, int) else list(seed)
    # one episode of each (task, base seed, index)
    for task, base_seed, e in ((t, b, e) for t in tasks for b in seeds for e in range(episodes)):
        sim_seed = episode_seed(base_seed, task, e)
        env = make_env(task, sim_seed, None)
        env.reset()
        controller.start_episode(sim_seed, env.instruction)
        limit = env.max_steps if not max_steps else min(max_steps, env.max_steps)
        eid = len(out.episodes)
        step, res = 0, None
        while env.step_count < limit:
            s = env.abstract_state()
            cands = controller.sample(s, controller.sample_request(step, 0))
            a = cands[0, 0]
            before = env.completed
            res = env.step(np.asarray(a, dtype=np.float64))
            out.states.append(s)
            out.actions.append(np.asarray(a, dtype=np.float32))
            out.applied.append(np.asarray(res.info["action_applied"], dtype=np.float32))
            out.step.append(step)
            out.next_states.append(env.abstract_state())
            out.candidates.append(cands[:, : cfg.horizon])
            out.episode.append(eid)
            out.stage_advanced.append(env.completed > before)
            step += 1
            if res.done:
                break
        rec = {"task": task, "seed": base_seed, "sim_seed": sim_seed, "episode": e,
               "success": bool(res and res.success), "failed": bool(res and res.info.get("failed", False)),
               "steps": step}
        out.episodes.append(rec)
        env.close()
        if progress is not None:
            progress(rec)
    return out


def policy_scale(deltas: np.ndarray, changes: np.ndarray | None = None) -> np.ndarray:
    """Per-dim std of successful deltas; dims whose state never changes (s_{t+1} - s_t, or the deltas
    themselves when not given) are excluded (EXCLUDED_SCALE): there F's error is all a flag could see."""
    d = np.asarray(deltas, dtype=np.float64)
    moving = np.asarray(d if changes is None else changes, dtype=np.float64).std(axis=0) > MIN_STD
    sd = d.std(axis=0)
    return np.where(moving & (sd > MIN_STD), sd, EXCLUDED_SCALE)


def fit_tau_delta(deltas_success: np.ndarray, spec: Any, quantile: float, changes: np.ndarray | None = None) -> Any:
    """TauDelta from the policy's successful deltas (see the module docstring)."""
    from physreflect_ros.core.calibration import calibrate_tau_delta

    scale = policy_scale(deltas_success, changes)
    tau = calibrate_tau_delta(deltas_success, spec, quantile, scale)
    live = {k: v for k, v in tau.per_block.items() if np.any(scale[spec.block(k)] < EXCLUDED_SCALE)}
    tau.per_block = live
    return tau


def flag_report(hit: np.ndarray, episode: np.ndarray, stage_advanced: np.ndarray, episodes: Sequence[dict[str, Any]],
                *, keep: np.ndarray, window: int = 20) -> dict[str, Any]:
    """Flagged share of the steps of successful and failed episodes among `keep` episodes, and how often a
    flag is followed by no stage completion within `window` steps."""
    out: dict[str, Any] = {}
    succ = np.array([bool(episodes[int(e)]["success"]) for e in episode])
    for name, sel in (("successful", succ), ("failed", ~succ)):
        m = keep & sel
        n = int(m.sum())
        flagged = hit & m
        # a flag "precedes a lost stage" when no stage completes in the next `window` steps of its episode
        lost = 0
        for i in (int(x) for x in np.nonzero(flagged)[0]):
            j = i + 1
            stop = min(len(episode), i + 1 + int(window))
            while j < stop and episode[j] == episode[i] and not stage_advanced[j]:
                j += 1
            lost += int(not (j < stop and episode[j] == episode[i]))
        out[name] = {"steps": n, "flagged_share": float(flagged.sum() / n) if n else math.nan,
                     "flags": int(flagged.sum()),
                     "flag_then_no_stage_share": float(lost / flagged.sum()) if flagged.sum() else math.nan}
    return out


def fit_thresholds(data: PolicySteps, bundle: Any, *, quantile: float = 0.95, tau_e_quantile: float = 0.95,
                   window: int = 20) -> dict[str, Any]:
    """New tau_delta and tau_E for a checkpoint from the policy's steps, with the held-out flag report."""
    from physreflect_ros.core.calibration import flagged, one_step_discrepancies

    arr = data.arrays()
    spec = bundle.state_spec
    deltas = one_step_discrepancies(bundle.build_forward(), arr["states"], arr["actions"], arr["next_states"])
    ep = arr["episode"]
    calib_ep = np.array([data.episodes[int(e)]["episode"] % 2 == 0 for e in ep])
    succ = np.array([bool(data.episodes[int(e)]["success"]) for e in ep])
    fit_rows = calib_ep & succ
    if fit_rows.sum() < 20:
        from physreflect_ros.core.errors import ConfigError

        msg = f"only {int(fit_rows.sum())} steps of successful calibration episodes: run more episodes"
        raise ConfigError(msg)
    changes = arr["next_states"] - arr["states"]
    tau = fit_tau_delta(deltas[fit_rows], spec, quantile, changes[fit_rows])
    scorer = bundle.build_scorer()
    energies = np.stack([scorer.score(s, c).energies for s, c in zip(data.states, data.candidates, strict=True)])
    tau_e = float(np.quantile(energies[fit_rows].reshape(-1), tau_e_quantile))
    old = bundle.tau_delta
    report = {
        "tau_delta": tau.to_dict(), "tau_e": tau_e, "tau_e_quantile": tau_e_quantile,
        "steps": len(ep), "episodes": len(data.episodes), "calibration_steps": int(fit_rows.sum()),
        "held_out": flag_report(flagged(tau, spec, deltas), ep, arr["stage_advanced"], data.episodes, keep=~calib_ep,
                                window=window),
        "held_out_previous": (flag_report(flagged(old, spec, deltas), ep, arr["stage_advanced"], data.episodes,
                                          keep=~calib_ep, window=window) if old is not None else None),
        "candidates_accepted_held_out_successful": float((energies[~calib_ep & succ] <= tau_e).mean())
        if np.any(~calib_ep & succ) else math.nan,
        "candidates_accepted_previous": float((energies[~calib_ep & succ] <= bundle.tau_e).mean())
        if np.any(~calib_ep & succ) else math.nan,
        "excluded_dims": [spec.field_names[i] for i in np.nonzero(np.asarray(tau.scale) >= EXCLUDED_SCALE)[0]],
    }
    return {"tau_delta": tau, "tau_e": tau_e, "report": report}
