"""Scoring-latency benchmark of E_feas: python -m physreflect_ros.core.bench [--k 64 --horizon 8 ...]."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from typing import Any


def run_benchmark(
    *,
    k: int = 64,
    horizon: int = 8,
    state_dim: int = 48,
    hidden: int = 256,
    calls: int = 1000,
    threads: int = 1,
    bf16_hidden: bool = False,
    fast: bool = True,
    seed: int = 0,
    model: str | None = None,
) -> dict[str, Any]:
    """Median / p99 latency (ms) of FeasibilityScorer.score on random weights (or a checkpoint's) and inputs."""
    import numpy as np
    import torch

    from physreflect_ros.core.energy import FeasibilityScorer
    from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig
    from physreflect_ros.core.normalization import NormStats

    torch.set_num_threads(threads)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    stats = NormStats(
        rng.normal(size=state_dim),
        rng.uniform(0.5, 2, state_dim),
        rng.normal(size=7),
        rng.uniform(0.5, 2, 7),
        0.1 * rng.normal(size=state_dim),
        rng.uniform(0.1, 1, state_dim),
    )
    cfg = ModelConfig(state_dim, 7, (hidden, hidden))
    if model is not None:
        from pathlib import Path

        from physreflect_ros.core.checkpoint import load_checkpoint

        path = Path(model)
        bundle = load_checkpoint(path / "checkpoint.pt" if path.is_dir() else path)
        cfg = bundle.model_config
        stats = bundle.norm_stats
        state_dim = cfg.state_dim
        hidden = int(cfg.hidden[0])
        scorer = FeasibilityScorer(
            bundle.build_forward(), bundle.build_inverse(), bundle.energy_weights, fast=fast, bf16_hidden=bf16_hidden
        )
    else:
        scorer = FeasibilityScorer(
            ForwardModel(cfg, stats).eval(), InverseModel(cfg, stats).eval(), fast=fast, bf16_hidden=bf16_hidden
        )
    state = (stats.state_mean + stats.state_std * rng.normal(size=state_dim)).astype(np.float32)
    cands = rng.normal(size=(k, horizon, 7)).astype(np.float32)
    for _ in range(min(50, calls)):
        scorer.score(state, cands)
    times = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter()
        scorer.score(state, cands)
        times[i] = time.perf_counter() - t0
    ms = times * 1e3
    return {
        "k": k,
        "horizon": horizon,
        "state_dim": state_dim,
        "hidden": hidden,
        "layers": len(cfg.hidden),
        "model": model,
        "calls": calls,
        "threads": threads,
        "fast": scorer.fast,
        "bf16_hidden": bf16_hidden,
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_ms": float(ms.mean()),
        "min_ms": float(ms.min()),
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Benchmark options (shared with `physreflect train bench-energy`)."""
    p.add_argument("--k", type=int, default=64, help="candidates per call (default 64)")
    p.add_argument("--horizon", type=int, default=8, help="segment length H (default 8)")
    p.add_argument("--state-dim", type=int, default=48, help="state dimension D (default 48)")
    p.add_argument("--hidden", type=int, default=256, help="hidden width of F and G (default 256)")
    p.add_argument("--calls", type=int, default=1000, help="timed calls (default 1000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument("--bf16-hidden", action="store_true", help="bfloat16 hidden GEMMs")
    p.add_argument("--reference", action="store_true", help="time the unfused reference path")
    p.add_argument("--model", default=None, help="benchmark a checkpoint's F/G (model dir or .pt) instead")
    p.add_argument("--json", action="store_true", help="print one JSON line")


def run_from_args(args: argparse.Namespace) -> int:
    """Run and print the benchmark; returns 0."""
    res = run_benchmark(
        k=args.k,
        horizon=args.horizon,
        state_dim=args.state_dim,
        hidden=args.hidden,
        calls=args.calls,
        threads=args.threads,
        bf16_hidden=args.bf16_hidden,
        fast=not args.reference,
        model=args.model,
    )
    if args.json:
        print(json.dumps(res))
    else:
        print(
            f"E_feas scoring K={res['k']} H={res['horizon']} D={res['state_dim']} hidden={res['hidden']} "
            f"threads={res['threads']} fast={res['fast']} bf16={res['bf16_hidden']}: "
            f"median {res['median_ms']:.3f} ms, p99 {res['p99_ms']:.3f} ms over {res['calls']} calls"
        )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(prog="python -m physreflect_ros.core.bench", description=__doc__)
    add_arguments(p)
    return run_from_args(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
