"""Small, quickly trained checkpoints (full and ct) on a few expert episodes, for graph tests.

The tests exercise the mechanics of the loop (messages, selection, reflection, recording), not the
quality of the models, so a seconds-long training run on real simulator transitions suffices.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def build_tiny_models(out: Path) -> Path:
    """Train models/full and models/ct under `out` from 6 expert/noisy episodes; returns `out`."""
    import torch

    from physreflect_ros.core.training import Phase1Config, TransitionDataset, train_phase1
    from physreflect_ros.graph.episode import run_episode
    from physreflect_ros.sim.perception import STATE_SPEC

    torch.set_num_threads(1)
    cols: dict[str, list] = {"s": [], "a": [], "n": [], "e": [], "t": []}
    episode = 0
    for task in ("drawer_cycle", "part_assembly"):
        for seed in range(3):
            recs: list[dict] = []
            run_episode(task, seed, source="expert" if seed % 2 == 0 else "noisy_expert",
                        sink=lambda _t, _ty, p, _s, r=recs: r.append(p), record_sim_state=False)
            for r in recs:
                cols["s"].append(r["s_t"])
                cols["a"].append(r["actions"][:7])
                cols["n"].append(r["s_next"])
                cols["e"].append(episode)
                cols["t"].append(r["step_id"])
            episode += 1
    ds = TransitionDataset(np.array(cols["s"]), np.array(cols["a"]), np.array(cols["n"]), np.array(cols["e"]),
                           np.array(cols["t"]))
    for kind, cyc in (("full", 1.0), ("ct", 0.0)):
        cfg = Phase1Config(epochs_joint=1, epochs_refine=1, epochs_align=1, align_steps_per_epoch=5,
                           hidden=(64, 64), policy_hidden=(64, 64), lambda_cyc=cyc)
        train_phase1(cfg, ds, ds, STATE_SPEC, out / kind, progress=False)
    return out
