"""The labelled segment sets of a training run: the E_feas eval set and the policy candidate set.

Both start from the held-out split of the run's D_hq (the split train_phase1 makes), re-read from
its bags with every row's saved simulator state; each segment is executed from that state and
labelled by its physical outcome (sim.infeasible). They need the bags, the method's EvalSet and the
simulator, so they live here, above all three: the simulator does not read bags.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from physreflect_ros.sim.infeasible import CandidateSet, OutcomeThresholds, build_infeasible_set, execute_and_label


def _heldout_with_sim_states(hq_paths: Sequence[Any], spec: Any, config: Any) -> tuple[Any, np.ndarray, list, Any]:
    """train_phase1's held-out D_hq split re-read from the bags: (held-out dataset, their rows in the
    full read, every row's saved sim state, the load report)."""
    from physreflect_ros.bag.dataset import load_bags_with_sim_states

    ds, rep, sims = load_bags_with_sim_states(list(hq_paths), spec, successful_only=True)
    _, held = ds.split_episodes(config.holdout_fraction, config.seed)
    held_rows = np.nonzero(np.isin(ds.episode_ids, np.unique(held.episode_ids)))[0]
    if held_rows.size == 0:
        msg = "the held-out split of D_hq is empty (holdout_fraction too small for the episode count)"
        raise ValueError(msg)
    return held, held_rows, sims, rep


def build_eval_set(
    hq_paths: Sequence[Any],
    spec: Any,
    config: Any,
    *,
    stride: int = 2,
    seed: int = 0,
    thresholds: OutcomeThresholds | None = None,
    progress: bool = False,
) -> Any:
    """EvalSet of the held-out D_hq episodes of a training run (same split as train_phase1).

    D_hq is re-read from the bags with each row's saved simulator state; every `stride`-th segment
    start of the held-out episodes seeds one perturbed segment (kinds in rotation), executed from
    that saved state and labelled by its outcome.
    """
    from physreflect_ros.core.evaluation import EvalSet

    held, held_rows, sims, rep = _heldout_with_sim_states(hq_paths, spec, config)
    h = int(config.horizon)
    starts = held.segment_starts(h)
    pos_s, pos_g, _ = held.segments(h, starts)
    ep_task = {e.episode: e.task for e in rep.episodes}
    chosen = starts[::stride]
    items = [
        (ep_task[int(held.episode_ids[i])], sims[int(held_rows[i])], held.states[i], held.actions[i : i + h])
        for i in chosen
    ]
    if progress:
        print(f"eval set: executing {len(items)} perturbed segments from saved sim states ...", flush=True)
    inf = build_infeasible_set(items, seed=seed, thresholds=thresholds)
    y = inf.infeasible
    th = thresholds or OutcomeThresholds()
    meta = {
        "hq": [str(p) for p in hq_paths],
        "holdout_fraction": config.holdout_fraction,
        "split_seed": config.seed,
        "stride": stride,
        "perturb_seed": seed,
        "thresholds": {"penetration_m": th.penetration_m, "force_n": th.force_n, "slip_mps": th.slip_mps,
                       "clamp_reasons": list(th.clamp_reasons)},
        "kinds": inf.counts(),
        "reasons": inf.reason_counts(),
        "heldout_episodes": int(np.unique(held.episode_ids).size),
    }
    return EvalSet(
        held, h, pos_s, pos_g, inf.states[y], inf.segments[y], inf.kinds[y], inf.reasons[y], inf.tasks[y],
        inf.states[~y], inf.segments[~y], meta,
    )


def build_candidate_set(
    hq_paths: Sequence[Any],
    spec: Any,
    config: Any,
    policy: Any,
    *,
    k: int = 8,
    stride: int = 8,
    temperature: float = 1.0,
    seed: int = 0,
    thresholds: OutcomeThresholds | None = None,
    progress: bool = False,
) -> CandidateSet:
    """K policy candidates at every `stride`-th held-out D_hq segment start (train_phase1's split),
    each executed from the saved simulator state and labelled like the eval set's segments."""
    from physreflect_ros.sim.env import make_env

    held, held_rows, sims, rep = _heldout_with_sim_states(hq_paths, spec, config)
    h = int(config.horizon)
    chosen = held.segment_starts(h)[::stride]
    ep_task = {e.episode: e.task for e in rep.episodes}
    rng = np.random.default_rng(seed)
    envs: dict[str, Any] = {}
    rows: dict[str, list[Any]] = {k_: [] for k_ in ("s", "g", "y", "r", "t")}
    for n, i in enumerate(chosen):
        task = ep_task[int(held.episode_ids[i])]
        env = envs.get(task)
        if env is None:
            env = envs[task] = make_env(task, 0)
        instr = held.instructions[int(held.instruction_ids[i])]
        cands = policy.sample(held.states[i], instr, k=k, horizon=h, temperature=temperature, rng=rng)
        for c in np.asarray(cands, dtype=np.float32):
            env.set_sim_state(np.asarray(sims[int(held_rows[i])], dtype=np.float64))
            out = execute_and_label(env, c, thresholds)
            rows["s"].append(np.asarray(held.states[i], dtype=np.float32))
            rows["g"].append(c)
            rows["y"].append(out.infeasible)
            rows["r"].append("+".join(out.reasons))
            rows["t"].append(task)
        if progress and (n + 1) % 50 == 0:
            print(f"candidate set: {n + 1}/{len(chosen)} states", flush=True)
    if not rows["s"]:
        msg = "no held-out segment starts to sample candidates from"
        raise ValueError(msg)
    th = thresholds or OutcomeThresholds()
    y = np.asarray(rows["y"], dtype=bool)
    meta = {"hq": [str(p) for p in hq_paths], "k": k, "stride": stride, "temperature": temperature, "seed": seed,
            "holdout_fraction": config.holdout_fraction, "split_seed": config.seed, "states": len(chosen),
            "infeasible": int(y.sum()), "candidates": int(y.size),
            "thresholds": {"penetration_m": th.penetration_m, "force_n": th.force_n, "slip_mps": th.slip_mps}}
    return CandidateSet(np.stack(rows["s"]), np.stack(rows["g"]), y, np.asarray(rows["r"], dtype=np.str_),
                        np.asarray(rows["t"], dtype=np.str_), meta)
