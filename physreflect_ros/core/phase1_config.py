"""Phase1Config: the hyper-parameters of Phase I (Algorithm 1, stages a-c) and of its calibration.

Options that were measured and not adopted are retired to the experiment log (docs/experiments.md,
"2026-12-18: retired Phase I options") instead of living on as keys. A stored config (a checkpoint's,
a train_state.pt's, a YAML file) may still name a retired key at the value the code now always uses:
drop_retired removes it. At any other value it is refused by name, since this code can no longer
train what that config describes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from physreflect_ros.core.errors import ConfigError

# retired key -> the value the code now always uses (what the committed checkpoints were trained with)
RETIRED: dict[str, Any] = {
    "lr_decay": "none",  # per-step cosine lr schedule of stages (a) and (b)
    "policy_gripper_head": "gaussian",  # a Bernoulli open/closed gripper head instead of a Gaussian dim
    "policy_task_balance": "none",  # draw every task's policy segments equally often
    "policy_tasks": [],  # train the policy on the named tasks' segments only
}


def drop_retired(data: Mapping[str, Any], where: str = "Phase1Config") -> dict[str, Any]:
    """data without its retired keys; ConfigError naming a retired key that holds another value."""
    out = dict(data)
    for key, fixed in RETIRED.items():
        if key not in out:
            continue
        value = out.pop(key)
        if (list(value) if isinstance(value, tuple) else value) != fixed:
            msg = (
                f"{where}: Phase1Config.{key} = {value!r} was retired (docs/experiments.md, "
                f"2026-12-18: retired Phase I options); this code always trains as {key} = {fixed!r}"
            )
            raise ConfigError(msg)
    return out


END_PADDINGS = ("none", "hold", "repeat")  # Phase1Config.policy_end_padding


@dataclass
class Phase1Config:
    """Hyper-parameters of Phase I (Algorithm 1, stages a-c) and of the calibration that follows."""

    seed: int = 0
    horizon: int = 8
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    epochs_joint: int = 3
    epochs_refine: int = 2
    epochs_align: int = 1
    # learning rate of stage (c); None = lr. Alignment fine-tunes an already fitted policy, and at the
    # full lr its small batches undo much of stage (a)'s fit (held-out NLL rises)
    align_lr: float | None = None
    # decay of an exponential moving average of the policy's weights over stage (a)'s steps; the policy
    # leaves stage (a) with the average (0 = off: the last iterate). F and G are not averaged, and the
    # average draws no random numbers, so F, G and tau_E are the same with and without it
    policy_ema: float = 0.0
    # a checkpoint.pt whose policy, F, G and normalization the run starts from instead of a fresh
    # init (DAgger's aggregate-and-continue: fine-tune a trained policy on the data its own rollouts
    # added); its state layout and network shapes must match this config's. "" = train from scratch
    init_from: str = ""
    max_steps_per_epoch: int = 0  # 0 = one full pass over the transitions
    align_steps_per_epoch: int = 100
    align_batch_size: int = 32
    align_samples_per_component: int = 2  # the "K for alignment": samples per mixture component
    lambda_dyn: float = 1.0
    lambda_inv: float = 1.0
    lambda_cyc: float = 1.0  # 0 gives the -CT ablation (checkpoint variant "ct")
    # steps of L_cyc: 1 is eq. (8) exactly, ||a_t - G(s_t, F(s_t, a_t))|| on recorded transitions;
    # H > 1 also applies it along F's own H-step rollout of recorded segments, G(s^_h, F(s^_h, a_h)),
    # the predicted states E_feas scores (eqs. 2-5), where a one-step cycle never trains G
    cycle_horizon: int = 1
    lambda_feas: float = 0.01
    hidden: tuple[int, ...] = (256, 256)  # F and G
    policy_hidden: tuple[int, ...] = (256, 256)
    n_components: int = 5
    text_dim: int = 64
    # where stage (a) draws the policy's L_policy batches: "mix" (D_mix, like F/G) or "hq" (the training
    # split of D_hq: the policy imitates the expert only, F/G still see the whole D_mix)
    policy_data: str = "mix"
    # StateSpec field names hidden from the policy (PolicyConfig.ignored_inputs), e.g. the tcp velocity
    # and the last gripper command, which echo the previous action
    policy_ignored_fields: tuple[str, ...] = ()
    # StateSpec fields (relative positions, m) the policy also sees as tanh(x / policy_fine_scale)
    # (PolicyConfig.fine_inputs): millimetre alignment errors the global normalization makes invisible
    policy_fine_fields: tuple[str, ...] = ()
    policy_fine_scale: float = 0.02
    # the policy's segments near an episode's end (TransitionDataset.padded_label_segments): "none"
    # starts segments only where H recorded steps follow (the committed checkpoints before this key);
    # "hold" starts one at every step and pads past the last with a hold (zero motion, last gripper);
    # "repeat" pads with the last action itself (a task that ends mid-push keeps pushing)
    policy_end_padding: str = "none"
    # share of each L_policy batch (stages a and c) drawn from the guided corrections of `train phase1
    # --guided` (ignored without them): the recovery the policy should do while a token is in force
    guided_share: float = 0.1
    tau_e_quantile: float = 0.95
    tau_delta_quantile: float = 0.95
    # per-dim divisor of the discrepancy before tau_delta's norms: "delta_std" (the training data's
    # one-step state-delta std, so every dim is in normalized units) or "none" (raw state units)
    tau_delta_scale: str = "delta_std"
    holdout_fraction: float = 0.1
    energy_weights: tuple[float, ...] | None = None
    action_low: tuple[float, ...] = (-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0)
    action_high: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for name in ("hidden", "policy_hidden", "action_low", "action_high", "policy_ignored_fields",
                     "policy_fine_fields"):
            setattr(self, name, tuple(getattr(self, name)))
        if self.energy_weights is not None:
            self.energy_weights = tuple(float(w) for w in self.energy_weights)
        ints_pos = (
            "horizon",
            "batch_size",
            "align_batch_size",
            "align_samples_per_component",
            "n_components",
            "text_dim",
            "cycle_horizon",
        )
        for name in ints_pos:
            v = getattr(self, name)
            if int(v) != v or v < 1:
                msg = f"Phase1Config.{name} must be an integer >= 1, got {v!r}"
                raise ConfigError(msg)
        for name in ("epochs_joint", "epochs_refine", "epochs_align", "max_steps_per_epoch", "align_steps_per_epoch"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                msg = f"Phase1Config.{name} must be an integer >= 0, got {v!r}"
                raise ConfigError(msg)
        if self.align_lr is not None and not (self.align_lr > 0 and math.isfinite(self.align_lr)):
            msg = f"Phase1Config.align_lr must be > 0 or null, got {self.align_lr}"
            raise ConfigError(msg)
        if not (self.lr > 0 and math.isfinite(self.lr)):
            msg = f"Phase1Config.lr must be > 0, got {self.lr}"
            raise ConfigError(msg)
        for name in ("weight_decay", "grad_clip", "lambda_dyn", "lambda_inv", "lambda_cyc", "lambda_feas"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                msg = f"Phase1Config.{name} must be finite and >= 0, got {v}"
                raise ConfigError(msg)
        for name in ("tau_e_quantile", "tau_delta_quantile"):
            v = getattr(self, name)
            if not 0 < v <= 1:
                msg = f"Phase1Config.{name} must be in (0, 1], got {v}"
                raise ConfigError(msg)
        if self.policy_data not in ("mix", "hq"):
            msg = f"Phase1Config.policy_data must be 'mix' or 'hq', got {self.policy_data!r}"
            raise ConfigError(msg)
        if not 0 <= self.policy_ema < 1:
            msg = f"Phase1Config.policy_ema must be in [0, 1), got {self.policy_ema}"
            raise ConfigError(msg)
        if self.policy_end_padding not in END_PADDINGS:
            msg = f"Phase1Config.policy_end_padding must be one of {END_PADDINGS}, got {self.policy_end_padding!r}"
            raise ConfigError(msg)
        if self.tau_delta_scale not in ("delta_std", "none"):
            msg = f"Phase1Config.tau_delta_scale must be 'delta_std' or 'none', got {self.tau_delta_scale!r}"
            raise ConfigError(msg)
        if not 0 <= self.guided_share < 1:
            msg = f"Phase1Config.guided_share must be in [0, 1), got {self.guided_share}"
            raise ConfigError(msg)
        if not 0 <= self.holdout_fraction < 1:
            msg = f"Phase1Config.holdout_fraction must be in [0, 1), got {self.holdout_fraction}"
            raise ConfigError(msg)
        if not self.hidden or not self.policy_hidden or min(self.hidden + self.policy_hidden) < 1:
            msg = f"hidden sizes must be non-empty and positive, got {self.hidden} / {self.policy_hidden}"
            raise ConfigError(msg)

    @property
    def variant(self) -> str:
        """'ct' when trained without the cycle loss, else 'full'."""
        return "ct" if self.lambda_cyc == 0 else "full"

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (lists instead of tuples)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Phase1Config:
        """Build from a (YAML-loaded) mapping; unknown keys, and retired ones at another value, are refused by name."""
        data = drop_retired(data)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            msg = f"unknown Phase1Config keys {unknown}; known: {sorted(known)}"
            raise ConfigError(msg)
        return cls(**dict(data))

    @classmethod
    def from_yaml(cls, path: str | Path) -> Phase1Config:
        """Load from a YAML file (a mapping, optionally under a top-level 'phase1' key)."""
        import yaml

        data = yaml.safe_load(Path(path).read_text()) or {}
        if not isinstance(data, Mapping):
            msg = f"{path}: expected a YAML mapping, got {type(data).__name__}"
            raise ConfigError(msg)
        return cls.from_dict(drop_retired(data.get("phase1", data), str(path)))
