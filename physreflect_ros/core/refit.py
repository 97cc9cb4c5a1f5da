"""F and G refitted on the policy's own closed-loop transitions (Algorithm 1, stage a's D_mix).

The paper's D_mix holds "high-quality executions and policy-generated transitions"; ours held
expert, noisy-expert and DART data only, so on the states this policy visits F's predictions are
off and E_feas ranks the policy's candidates little better than chance. This fine-tunes a
checkpoint's F and G (their normalization, so tau scales stay comparable) on transitions the
policy generated, with the checkpoint's own loss weights: L_dyn + L_inv + lambda_cyc L_cyc, the
cycle term along F's rollout of recorded H-step segments when the checkpoint was trained that way.
-CT (lambda_cyc = 0) is refitted the same way without the cycle term, so it still differs from
full only in how F and G are trained. The policy is not touched. Whole episodes are held out to
report the one-step errors before and after.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from physreflect_ros.core.errors import ConfigError


@dataclass
class RefitConfig:
    """Fine-tuning of F and G on the policy's transitions."""

    epochs: int = 6
    lr: float = 3e-4
    batch_size: int = 256
    grad_clip: float = 1.0
    seed: int = 0
    holdout_every: int = 5  # every 5th episode is held out

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0 or self.holdout_every < 2:
            msg = (f"RefitConfig needs epochs >= 1, batch_size >= 1, lr > 0, holdout_every >= 2; got "
                   f"{self.epochs}, {self.batch_size}, {self.lr}, {self.holdout_every}")
            raise ConfigError(msg)


def _errors(fwd: Any, inv: Any, data: Any) -> dict[str, float]:
    from physreflect_ros.core.models import feasibility_losses

    with torch.inference_mode():
        s, a, sn = (torch.from_numpy(x) for x in (data.states, data.actions, data.next_states))
        dyn, inv_l, cyc = feasibility_losses(fwd, inv, s, a, sn)
    return {"forward_mse_normalized": float(dyn), "inverse_mse_normalized": float(inv_l),
            "cycle_mse_normalized": float(cyc)}


def refit_backbone(bundle: Any, data: Any, config: RefitConfig | None = None, *,
                   log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Fine-tune bundle's F and G on a TransitionDataset of the policy's steps; updates the bundle, returns metrics."""
    from physreflect_ros.core.energy import rollout_energy

    cfg = config or RefitConfig()
    say = log or (lambda _m: None)
    p1 = dict(bundle.config or {})
    lam_dyn, lam_inv = float(p1.get("lambda_dyn", 1.0)), float(p1.get("lambda_inv", 1.0))
    lam_cyc = float(p1.get("lambda_cyc", 1.0 if bundle.variant == "full" else 0.0))
    horizon = int(p1.get("cycle_horizon", 1))
    episodes = np.unique(data.episode_ids)
    held_eps = episodes[:: cfg.holdout_every]
    held = np.isin(data.episode_ids, held_eps)
    train, test = data.subset(~held), data.subset(held)
    if len(train) < cfg.batch_size or len(test) == 0:
        msg = f"too few transitions to refit: {len(train)} for training, {len(test)} held out"
        raise ConfigError(msg)
    fwd, inv = bundle.build_forward(), bundle.build_inverse()
    before = _errors(fwd, inv, test)
    params = list(fwd.parameters()) + list(inv.parameters())
    for m in (fwd, inv):
        m.train(True)
    optim = torch.optim.Adam(params, lr=cfg.lr)
    rollout_cyc = lam_cyc > 0 and horizon > 1
    cyc_starts = train.segment_starts(horizon) if rollout_cyc else np.zeros(0, dtype=np.int64)
    from physreflect_ros.core.models import feasibility_losses

    history = []
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        torch.manual_seed(cfg.seed * 1_000_003 + epoch)
        perm = rng.permutation(len(train))
        n_steps = max(1, len(train) // cfg.batch_size)
        total = 0.0
        for step in range(n_steps):
            rows = perm[step * cfg.batch_size:][: cfg.batch_size]
            s, a, sn = (torch.from_numpy(x[rows]) for x in (train.states, train.actions, train.next_states))
            dyn, inv_l, cyc = feasibility_losses(fwd, inv, s, a, sn)
            if rollout_cyc and cyc_starts.size:
                rows_c = cyc_starts[rng.integers(0, cyc_starts.size, size=max(1, cfg.batch_size // horizon))]
                s0c, segc, _ = train.segments(horizon, rows_c)
                _, _, resid = rollout_energy(fwd, inv, torch.from_numpy(s0c), torch.from_numpy(segc))
                cyc = resid.square().mean()
            loss = lam_dyn * dyn + lam_inv * inv_l + lam_cyc * cyc
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optim.step()
            total += float(loss.detach())
        fwd.eval()
        inv.eval()
        row = {"epoch": epoch + 1, "train_loss": total / n_steps, **_errors(fwd, inv, test)}
        fwd.train(True)
        inv.train(True)
        history.append(row)
        say(f"refit {bundle.variant} epoch {epoch + 1}/{cfg.epochs}: train {row['train_loss']:.4f}, held-out "
            f"forward {row['forward_mse_normalized']:.4f} (before {before['forward_mse_normalized']:.4f})")
    fwd.eval()
    inv.eval()
    bundle.forward_state = {k: v.detach().clone() for k, v in fwd.state_dict().items()}
    bundle.inverse_state = {k: v.detach().clone() for k, v in inv.state_dict().items()}
    return {"before": before, "after": history[-1], "history": history, "train_transitions": len(train),
            "held_out_transitions": len(test), "held_out_episodes": len(held_eps), "lambda_cyc": lam_cyc,
            "cycle_horizon": horizon, "config": cfg.__dict__}
