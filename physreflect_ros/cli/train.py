"""`physreflect train ...`: Phase I training, toy datasets and the E_feas latency benchmark.

Heavy imports (torch, the core package) happen inside each command so `physreflect --help` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any


def register(subparsers: Any) -> None:
    """Add the `train` parser and its nested subcommands."""
    p = subparsers.add_parser(
        "train",
        help="train the feasibility backbone and policy (Algorithm 1, Phase I)",
        description="Training, dataset and benchmark tools of the PhysReflect core.",
    )
    sub = p.add_subparsers(dest="train_command", metavar="SUBCOMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    ph = sub.add_parser(
        "phase1",
        help="run joint pretraining, evaluator refinement and policy alignment",
        description="Phase I of Algorithm 1 on .npz transition datasets; resumable in --out.",
    )
    ph.add_argument("--mix", required=True, type=Path, help="D_mix dataset (.npz, TransitionDataset.save_npz format)")
    ph.add_argument("--hq", type=Path, default=None, help="D_hq dataset (.npz); defaults to D_mix")
    ph.add_argument("--config", type=Path, default=None, help="YAML with Phase1Config keys (optionally under 'phase1')")
    ph.add_argument(
        "--out", required=True, type=Path, help="output directory (checkpoint.pt, metrics.json, loss_curves.png)"
    )
    ph.add_argument("--state-spec", type=Path, default=None, help="StateSpec JSON if the dataset does not carry one")
    ph.add_argument("--ct", action="store_true", help="train the -CT ablation (lambda_cyc = 0)")
    ph.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    ph.add_argument("--no-progress", action="store_true", help="disable progress bars")
    ph.set_defaults(func=_phase1)

    toy = sub.add_parser(
        "toy-data",
        help="write toy point-mass D_mix / D_hq datasets for smoke tests",
        description="Toy world with actuator saturation and a table contact (core.toy).",
    )
    toy.add_argument("--out", required=True, type=Path, help="directory for mix.npz and hq.npz")
    toy.add_argument("--episodes", type=int, default=400, help="episodes in D_mix (D_hq gets half)")
    toy.add_argument("--random-fraction", type=float, default=0.4, help="fraction of random-action episodes in D_mix")
    toy.add_argument("--seed", type=int, default=0)
    toy.set_defaults(func=_toy)

    from physreflect_ros.core import bench

    b = sub.add_parser(
        "bench-energy", help="benchmark E_feas scoring latency (K candidates x H steps)", description=bench.__doc__
    )
    bench.add_arguments(b)
    b.set_defaults(func=bench.run_from_args)


def _phase1(args: argparse.Namespace) -> int:
    import torch

    from physreflect_ros.core.errors import CoreError
    from physreflect_ros.core.state_spec import StateSpec, StateSpecError
    from physreflect_ros.core.training import Phase1Config, TransitionDataset, train_phase1

    torch.set_num_threads(max(1, args.threads))
    try:
        cfg = Phase1Config.from_yaml(args.config) if args.config else Phase1Config()
        if args.ct:
            cfg = Phase1Config.from_dict({**cfg.to_dict(), "lambda_cyc": 0.0})
        mix, spec = TransitionDataset.load_npz(args.mix)
        hq = None
        if args.hq is not None:
            hq, hq_spec = TransitionDataset.load_npz(args.hq)
            if spec is not None and hq_spec is not None:
                spec.check_same(hq_spec, "D_hq")
        if args.state_spec is not None:
            given = StateSpec.from_dict(json.loads(args.state_spec.read_text()))
            if spec is not None:
                given.check_same(spec, "dataset")
            spec = given
        if spec is None:
            print("error: the dataset carries no StateSpec; pass --state-spec", file=sys.stderr)
            return 2
        res = train_phase1(cfg, mix, hq, spec, args.out, progress=not args.no_progress, log=print)
    except (CoreError, StateSpecError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    final = res.metrics["final"]
    print(
        f"checkpoint: {res.checkpoint_path}  variant={final['variant']}  tau_E={res.tau_e:.4g}  "
        f"forward_mse={final['forward_mse']:.4g}  inverse_mse={final['inverse_mse']:.4g}  "
        f"cycle_error={final['cycle_error']:.4g}"
    )
    return 0


def _toy(args: argparse.Namespace) -> int:
    import numpy as np

    from physreflect_ros.core.toy import ToyConfig, make_toy_dataset, toy_state_spec

    cfg = ToyConfig()
    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)
    spec = toy_state_spec(cfg.n_extra)
    make_toy_dataset(args.episodes, cfg, rng, random_fraction=args.random_fraction).save_npz(args.out / "mix.npz", spec)
    make_toy_dataset(max(1, args.episodes // 2), cfg, rng).save_npz(args.out / "hq.npz", spec)
    print(f"wrote {args.out / 'mix.npz'} and {args.out / 'hq.npz'}")
    return 0
