"""`physreflect train recovery`: the guided policy taught to recover, from the re-planning expert (Phase II's L_act).

The deployed loop (full: selection, the discrepancy test and the reflector of `--reflector`) runs
closed loop under pushes on training seeds. At each step whose delta_t exceeds tau_delta, the
reflector names a guidance token g; for the steps that g stays in force the re-planning scripted
expert acts instead of the policy, and each state of that window becomes a correction of D_ref:
(s, l (+) g) -> a_succ = the expert's next H actions (eval.recovery.collect_corrections). The
policy is then fine-tuned on those corrections with L_act, while L_keep holds its unguided
behaviour to the original's samples at the states the policy visited without guidance
(core.phase2_training.train_guided_policy); the reflector is not retrained.

OUT gets reflector.pt (a copy of the one whose tokens were learned), policy.pt (when an epoch beat
the original on held-out episodes), d_ref.npz, episodes.jsonl, metrics.json and loss_curves.png.
`eval --reflector OUT` runs every variant with this policy (base and no_reflection with no
guidance, so they differ from full only in what is ablated), and the nodes' `reflector:=learned
reflector_path:=OUT` do the same in the graph.

Only tasks with a re-planning expert (drawer_cycle, lid_open) can be labelled: the others keep
the original's guided behaviour only as far as the fine-tune leaves it (measure it with eval).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from physreflect_ros.cli.levels import LEVEL_NAMES


def add_parsers(sub: Any) -> None:
    """Add `recovery` under `train`."""
    p = sub.add_parser(
        "recovery", help="Phase II policy from the re-planning expert's recoveries after the reflector's flags",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--models", type=Path, default=Path("models"), help="folder with full/ (default models)")
    p.add_argument("--reflector", type=Path, default=Path("models/reflector"),
                   help="`train phase2` folder whose learned reflector names the tokens (default models/reflector)")
    p.add_argument("--out", type=Path, default=Path("models/recovery"), help="output folder (default models/recovery)")
    p.add_argument("--tasks", default="drawer_cycle,lid_open",
                   help="comma list of tasks with a re-planning expert (default drawer_cycle,lid_open)")
    p.add_argument("--seeds", default="0", help="base seed(s) of the training scenes, comma list (default 0)")
    p.add_argument("--episodes", type=int, default=40, help="episodes per task and seed (default 40)")
    p.add_argument("--disturb", choices=LEVEL_NAMES, default="push", help="disturbance level (default push)")
    p.add_argument("--window", type=int, default=0,
                   help="steps the expert labels after a flag (0 = as long as the token stays in force, default)")
    p.add_argument("--max-steps", type=int, default=0, help="step cap per episode (0 = the task's own)")
    p.add_argument("--workers", type=int, default=1, help="worker processes for the collection (default 1)")
    p.add_argument("--params", type=Path, action="append", default=[], metavar="FILE",
                   help="parameter file read after params/<node>.yaml, as eval does")
    p.add_argument("--d-ref", type=Path, default=None,
                   help="reuse a D_ref .npz (and its keep_states.npz beside it) instead of collecting")
    p.add_argument("--epochs", type=int, default=30, help="training epochs (default 30)")
    p.add_argument("--seed", type=int, default=0, help="seed of the split and the training (default 0)")
    p.add_argument("--holdout", type=float, default=0.2, help="fraction of episodes held out (default 0.2)")
    p.add_argument("--lambda-act", type=float, default=1.0, help="weight of L_act (default 1)")
    p.add_argument("--lambda-keep", type=float, default=1.0, help="weight of L_keep (default 1)")
    p.add_argument("--no-anchor-corrections", action="store_true",
                   help="leave the corrections' states out of L_keep (then the policy may learn them without the "
                        "token too)")
    p.add_argument("--policy-lr", type=float, default=1e-4, help="policy learning rate (default 1e-4)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the training (default 1)")
    p.add_argument("--json", action="store_true", help="print the final metrics as JSON")
    p.set_defaults(func=run_recovery)


def _collect(args: argparse.Namespace, out: Path, horizon: int) -> tuple[Any, tuple[Any, list[str]], dict[str, Any]]:
    """Run the collection episodes (labels of the policy's horizon; progress on stderr); write d_ref.npz,
    keep_states.npz, episodes.jsonl."""
    import numpy as np
    from tqdm import tqdm

    from physreflect_ros.eval.records import TASKS
    from physreflect_ros.eval.recovery import CorrectionsConfig, collect_corrections
    from physreflect_ros.eval.runner import parse_names, parse_seeds
    from physreflect_ros.graph.params import execution_params

    tasks = parse_names(args.tasks, TASKS, "task")
    seeds = parse_seeds(args.seeds)
    execution, _ = execution_params(args.params)
    cfg = CorrectionsConfig(tasks, seeds, args.episodes, args.disturb, horizon, args.window, args.max_steps,
                            args.workers, str(args.models), str(args.reflector), tuple(sorted(execution.items())))
    bar = tqdm(total=len(cfg.jobs()), desc="train recovery: collect", unit="ep", file=sys.stderr, dynamic_ncols=True)
    n_rows = 0

    def tick(rec: dict[str, Any]) -> None:
        nonlocal n_rows
        n_rows += len(rec["rows"])
        bar.set_postfix_str(f"{rec['task']} rows {n_rows}", refresh=False)
        bar.update(1)

    t0 = time.perf_counter()
    try:
        d_ref, keep, eps = collect_corrections(cfg, tick)
    finally:
        bar.close()
    out.mkdir(parents=True, exist_ok=True)
    d_ref.save_npz(out / "d_ref.npz")
    np.savez_compressed(out / "keep_states.npz", states=keep[0], instructions=np.array(keep[1], dtype=str))
    with (out / "episodes.jsonl").open("w", encoding="utf-8") as f:
        for r in eps:
            f.write(json.dumps(r) + "\n")
    info = {"episodes": len(eps), "episodes_succeeded": sum(r["success"] for r in eps),
            "takeovers": sum(r["takeovers"] for r in eps), "rows": len(d_ref), "keep_states": len(keep[1]),
            "tasks": list(tasks), "seeds": list(seeds), "disturb": args.disturb, "window": args.window,
            "reflector": str(args.reflector), "execution": execution,
            "collect_wall_s": round(time.perf_counter() - t0, 1)}
    return d_ref, keep, info


def run_recovery(args: argparse.Namespace) -> int:
    """Collect (or reuse) the expert's corrections, fine-tune the policy, print the held-out figures."""
    import numpy as np
    import torch

    from physreflect_ros.core.corrective import DRef
    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.phase2 import Phase2Config
    from physreflect_ros.core.phase2_training import REFLECTOR_FILE, train_guided_policy
    from physreflect_ros.eval.errors import EvalConfigError
    from physreflect_ros.graph.factory import load_bundle

    out: Path = args.out
    src = args.reflector / REFLECTOR_FILE
    try:
        if not src.is_file():
            msg = f"no learned reflector at {src} (train one with `physreflect train phase2 --out {args.reflector}`)"
            raise CoreError(msg)
        if out.resolve() == args.reflector.resolve():
            msg = f"--out {out} is the reflector's own folder; write the recovery policy to another one"
            raise CoreError(msg)
        bundle = load_bundle(args.models, "full")
        spec = bundle.state_spec
        policy = bundle.build_policy()
        if args.d_ref is not None:
            d_ref = DRef.load_npz(args.d_ref, spec)
            with np.load(args.d_ref.with_name("keep_states.npz"), allow_pickle=False) as z:
                keep = (z["states"], [str(x) for x in z["instructions"]])
            info: dict[str, Any] = {"d_ref": str(args.d_ref)}
            out.mkdir(parents=True, exist_ok=True)
            if args.d_ref.resolve() != (out / "d_ref.npz").resolve():
                shutil.copyfile(args.d_ref, out / "d_ref.npz")
                shutil.copyfile(args.d_ref.with_name("keep_states.npz"), out / "keep_states.npz")
        else:
            d_ref, keep, info = _collect(args, out, int(policy.default_horizon))
        print(f"D_ref: {len(d_ref)} corrections from {len(set(d_ref.groups.tolist()))} episodes; "
              f"{len(keep[1])} keep states", file=sys.stderr)
        torch.set_num_threads(max(1, args.threads))
        cfg = Phase2Config(seed=args.seed, epochs=args.epochs, holdout_fraction=args.holdout, lambda_text=0.0,
                           lambda_act=args.lambda_act, lambda_keep=args.lambda_keep, policy_lr=args.policy_lr)
        outcome = train_guided_policy(d_ref, policy, keep, spec=spec, config=cfg, out=out,
                                      anchor_corrections=not args.no_anchor_corrections,
                                      extra_metrics={"collection": info, "reflector_source": str(src)},
                                      log=lambda m: print(m, file=sys.stderr))
        shutil.copyfile(src, out / REFLECTOR_FILE)  # the reflector whose tokens the policy learned to follow
    except (CoreError, EvalConfigError, OSError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    pol = outcome.metrics["policy"]
    if args.json:
        print(json.dumps(outcome.metrics, indent=2, default=float))
    else:
        print(f"held-out NLL of the expert's corrections under guidance: {pol['heldout_nll_guided_before']:.4f} -> "
              f"{pol['heldout_nll_guided_after']:.4f} (plain instruction {pol['heldout_nll_plain_before']:.4f} -> "
              f"{pol['heldout_nll_plain_after']:.4f}); unguided anchor {pol['heldout_keep_nll_before']:.4f} -> "
              f"{pol['heldout_keep_nll_after']:.4f}")
        print(f"policy: {'policy.pt written' if outcome.policy_path else 'no epoch beat the original; no policy.pt'}"
              f" (epoch {pol['selected_epoch']}); {out}")
    return 0
