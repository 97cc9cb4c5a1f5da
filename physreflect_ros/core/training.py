"""Phase I of Algorithm 1 on in-memory datasets: joint pretraining, evaluator refinement, policy alignment.

Losses are computed in normalized units (NormStats fitted on D_mix): L_dyn on the normalized
state residual F predicts, L_inv and L_cyc on normalized actions; L_policy is the segment NLL divided
by H*A (a per-dimension NLL, so the lambdas weigh it against per-dimension MSEs).
Stage (c) uses reparameterized samples of every mixture component weighted by the mixture
probabilities (BuiltinPolicy.rsample_components), so E[E_feas] is differentiable in all policy
outputs. The -CT ablation is lambda_cyc = 0 (variant "ct").

Resumption: after every epoch the full training state goes to <out>/train_state.pt; a rerun with
the same config continues after the last completed epoch. Each epoch's randomness is seeded from
(seed, stage, epoch), so a resumed run repeats the batches of an uninterrupted one.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch

from physreflect_ros.core.dataset import TransitionDataset, concat
from physreflect_ros.core.errors import ConfigError, DatasetError
from physreflect_ros.core.models import feasibility_losses
from physreflect_ros.core.state_spec import StateSpec

# ---------------------------------------------------------------------------------------- config

END_PADDINGS = ("none", "hold", "repeat")  # Phase1Config.policy_end_padding
TASK_BALANCES = ("none", "task")  # Phase1Config.policy_task_balance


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
    # per-step learning-rate schedule of stages (a) and (b): "none" (constant lr) or "cosine" (lr * 0.5 *
    # (1 + cos(pi * t / T)) over the stage's T steps; a function of the step index, so resuming is exact)
    lr_decay: str = "none"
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
    # the policy's gripper model (PolicyConfig.gripper_head): "gaussian" (one more Gaussian dim, the
    # default and the committed checkpoints) or "bernoulli" (an open/closed event per step; measured
    # and not adopted, models/README.md)
    policy_gripper_head: str = "gaussian"
    # the policy's segments near an episode's end (TransitionDataset.padded_label_segments): "none"
    # starts segments only where H recorded steps follow (the committed checkpoints before this key);
    # "hold" starts one at every step and pads past the last with a hold (zero motion, last gripper);
    # "repeat" pads with the last action itself (a task that ends mid-push keeps pushing)
    policy_end_padding: str = "none"
    # how the policy's segment starts are drawn (stages a and c): "none", uniformly over all of them
    # (each task weighs as much as its share of the data; the committed checkpoints before this key);
    # "task", each task of the StateSpec's one-hot block 'task' equally often, so that adding data
    # for some tasks (DAgger on two of five) does not thin out the others' share of the updates
    # (measured: it fits every task, but the two long tasks fail closed-loop; models/README.md)
    policy_task_balance: str = "none"
    # the tasks (names of the StateSpec's 'task' block) whose segments the policy trains on in stages
    # (a) and (c); F and G still see all of D_mix. Meant for a DAgger fine-tune (init_from) on the tasks
    # the new labels cover; the other tasks still move through the shared weights (measured: table_busy
    # rose to 88-92% whether its own segments were trained on or not; models/README.md). () = every task
    policy_tasks: tuple[str, ...] = ()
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
                     "policy_fine_fields", "policy_tasks"):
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
        from physreflect_ros.policies.builtin import GRIPPER_HEADS  # lazy, as in train_phase1

        if self.policy_gripper_head not in GRIPPER_HEADS:
            msg = f"Phase1Config.policy_gripper_head must be one of {GRIPPER_HEADS}, got {self.policy_gripper_head!r}"
            raise ConfigError(msg)
        if self.policy_end_padding not in END_PADDINGS:
            msg = f"Phase1Config.policy_end_padding must be one of {END_PADDINGS}, got {self.policy_end_padding!r}"
            raise ConfigError(msg)
        if self.policy_task_balance not in TASK_BALANCES:
            msg = f"Phase1Config.policy_task_balance must be one of {TASK_BALANCES}, got {self.policy_task_balance!r}"
            raise ConfigError(msg)
        if self.lr_decay not in ("none", "cosine"):
            msg = f"Phase1Config.lr_decay must be 'none' or 'cosine', got {self.lr_decay!r}"
            raise ConfigError(msg)
        if self.tau_delta_scale not in ("delta_std", "none"):
            msg = f"Phase1Config.tau_delta_scale must be 'delta_std' or 'none', got {self.tau_delta_scale!r}"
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
        """Build from a (YAML-loaded) mapping; unknown keys are refused by name."""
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
        return cls.from_dict(data.get("phase1", data))


# -------------------------------------------------------------------------------------- training


@dataclass
class Phase1Result:
    """Trained models, calibrated thresholds, metrics and where the checkpoint went."""

    policy: Any  # BuiltinPolicy
    forward_model: Any  # ForwardModel
    inverse_model: Any  # InverseModel
    tau_e: float
    tau_delta: Any  # TauDelta
    metrics: dict[str, Any]
    checkpoint_path: Path | None


STAGES = ("joint", "refine", "align")


class _Progress:
    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)

    def update(self, **post: float) -> None:
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix({k: f"{v:.3g}" for k, v in post.items()}, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def task_balanced_cdf(states: np.ndarray, spec: StateSpec) -> np.ndarray:
    """Cumulative draw probabilities over rows that draw every task (StateSpec block 'task') equally often."""
    if "task" not in spec.blocks:
        msg = "policy_task_balance: task needs a StateSpec block 'task' (one flag per task)"
        raise ConfigError(msg)
    flags = states[:, spec.block("task")]
    # rows without a task flag (a layout with a task block but an untagged recording) are a group of their own
    task = np.where(flags.max(axis=1) > 0.5, flags.argmax(axis=1), -1)
    _, group, counts = np.unique(task, return_inverse=True, return_counts=True)
    cdf = np.cumsum(1.0 / counts[group.reshape(-1)])
    return cdf / cdf[-1]


def task_rows(data: TransitionDataset, spec: StateSpec, tasks: Sequence[str]) -> TransitionDataset:
    """The rows of `data` whose task flag (StateSpec block 'task') is one of `tasks`."""
    names = [f"task.{t}" for t in tasks]
    unknown = [n for n in names if n not in spec.field_names]
    if unknown:
        known = [f.removeprefix("task.") for f in spec.field_names if f.startswith("task.")]
        bad = [n.removeprefix("task.") for n in unknown]
        msg = f"policy_tasks {bad} are not tasks of the StateSpec (it has {known})"
        raise ConfigError(msg)
    cols = [spec.field_names.index(n) for n in names]
    keep = np.flatnonzero(data.states[:, cols].max(axis=1) > 0.5)
    if keep.size == 0:
        msg = f"policy_tasks {list(tasks)}: the policy's data has no rows of these tasks"
        raise DatasetError(msg)
    return data.subset(keep)


def train_phase1(
    config: Phase1Config,
    d_mix: TransitionDataset,
    d_hq: TransitionDataset | None,
    spec: StateSpec,
    out_dir: str | Path | None = None,
    *,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
    d_dart: TransitionDataset | None = None,
) -> Phase1Result:
    """Run stages (a) joint, (b) refine, (c) align, then calibrate tau_E / tau_delta and save a checkpoint."""
    from physreflect_ros.core.calibration import calibrate_tau_delta, calibrate_tau_e, one_step_discrepancies
    from physreflect_ros.core.checkpoint import CheckpointBundle, save_checkpoint
    from physreflect_ros.core.energy import FeasibilityScorer, energy_weights, rollout_energy
    from physreflect_ros.core.evaluation import evaluate_backbone
    from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig
    from physreflect_ros.core.normalization import NormStats
    from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig

    say = log or (lambda m: None)
    if d_mix.state_dim != spec.dim:
        msg = f"D_mix has state dim {d_mix.state_dim}, StateSpec has {spec.dim}"
        raise DatasetError(msg)
    hq_all = d_hq if d_hq is not None else d_mix
    if hq_all.state_dim != spec.dim or hq_all.action_dim != d_mix.action_dim:
        msg = (
            f"D_hq dims ({hq_all.state_dim},{hq_all.action_dim}) differ from "
            f"D_mix ({d_mix.state_dim},{d_mix.action_dim})"
        )
        raise DatasetError(msg)
    hq_train, hq_held = hq_all.split_episodes(config.holdout_fraction, config.seed)
    if len(hq_held) == 0 or hq_held.segment_starts(config.horizon).size == 0:
        say("warning: held-out split of D_hq is empty; calibrating on the training data")
        hq_held = hq_all
    if len(hq_train) == 0:
        hq_train = hq_all
    mix_starts = d_mix.segment_starts(config.horizon)
    if mix_starts.size == 0:
        msg = f"D_mix has no {config.horizon}-step segments (episodes shorter than the horizon?)"
        raise DatasetError(msg)

    names = list(spec.field_names)
    for key in ("policy_ignored_fields", "policy_fine_fields"):
        unknown = [f for f in getattr(config, key) if f not in names]
        if unknown:
            msg = f"{key} {unknown} are not StateSpec fields"
            raise ConfigError(msg)
    ignored = tuple(names.index(f) for f in config.policy_ignored_fields)
    fine = tuple(names.index(f) for f in config.policy_fine_fields)
    pol_data = hq_train if config.policy_data == "hq" else d_mix
    if d_dart is not None:
        if d_dart.state_dim != spec.dim or d_dart.action_dim != d_mix.action_dim:
            msg = f"D_dart dims ({d_dart.state_dim},{d_dart.action_dim}) differ from the StateSpec/D_mix"
            raise DatasetError(msg)
        # DART episodes add the expert's corrections of noisy executions to the policy's data
        pol_data = concat([pol_data, d_dart])
    pad_end = config.policy_end_padding != "none"
    # the dims the padding keeps from the episode's last step: all of them (repeat), or the gripper
    # (index 6 of the 7-dim action) with zero motion (hold)
    if config.policy_end_padding == "repeat":
        hold_keep: tuple[int, ...] = tuple(range(d_mix.action_dim))
    else:
        hold_keep = (6,) if d_mix.action_dim == 7 else ()
    # padding assumes an episode ends where its task ended: D_hq holds the expert's successful
    # episodes and `train phase1 --dart` loads only the successful DART ones (with policy_data:
    # mix, the noisy episodes that time out are padded too)
    # the policy's (data, segment starts, run ends) in the stages that train it, (a) and (c), computed
    # once: every batch of a stage draws from the same rows
    policy_rows: dict[str, tuple[TransitionDataset, np.ndarray, np.ndarray | None]] = {}
    # with policy_task_balance: task, the cumulative draw probability of each stage's segment starts
    policy_cdf: dict[str, np.ndarray] = {}
    for stage_name, stage_data in (("joint", pol_data), ("align", hq_train)):
        d = task_rows(stage_data, spec, config.policy_tasks) if config.policy_tasks else stage_data
        ends = d.run_ends() if pad_end else None
        starts_d = d.padded_starts(config.horizon, ends) if pad_end else d.segment_starts(config.horizon)
        policy_rows[stage_name] = (d, starts_d, ends)
        if config.policy_task_balance == "task" and starts_d.size:
            policy_cdf[stage_name] = task_balanced_cdf(d.states[starts_d], spec)
    pol_starts = policy_rows["joint"][1]
    if pol_starts.size == 0:
        msg = f"the policy's data ({config.policy_data}) has no {config.horizon}-step segments"
        raise DatasetError(msg)

    a_dim = d_mix.action_dim
    init = None
    if config.init_from:
        from physreflect_ros.core.checkpoint import CheckpointError, load_checkpoint

        try:
            init = load_checkpoint(config.init_from, spec)
        except CheckpointError as exc:
            msg = f"Phase1Config.init_from: {exc}"
            raise ConfigError(msg) from exc
    # a warm start keeps the normalization its weights were trained against
    stats = (
        init.norm_stats
        if init is not None
        else NormStats.fit(d_mix.states, d_mix.actions, d_mix.next_states, gripper_index=6 if a_dim == 7 else None)
    )
    mcfg = ModelConfig(spec.dim, a_dim, config.hidden)
    pcfg = PolicyConfig(
        spec.dim,
        a_dim,
        config.horizon,
        config.n_components,
        config.policy_hidden,
        config.text_dim,
        action_low=config.action_low,
        action_high=config.action_high,
        ignored_inputs=ignored,
        fine_inputs=fine,
        fine_scale=config.policy_fine_scale,
        gripper_head=config.policy_gripper_head,
    )
    # one seed for all three (the committed checkpoints were trained so): a policy with another
    # head size therefore also starts F and G from other initial weights
    torch.manual_seed(config.seed)
    policy = BuiltinPolicy(pcfg, stats)
    fwd = ForwardModel(mcfg, stats)
    inv = InverseModel(mcfg, stats)
    if init is not None:
        for what, mine, theirs in (("F/G", mcfg, init.model_config), ("policy", pcfg, init.policy_config)):
            if theirs is None or mine.to_dict() != theirs.to_dict():
                msg = (
                    f"Phase1Config.init_from {config.init_from}: its {what} network "
                    f"({None if theirs is None else theirs.to_dict()}) differs from this config's ({mine.to_dict()})"
                )
                raise ConfigError(msg)
        if init.policy_state is None:
            msg = f"Phase1Config.init_from {config.init_from}: the checkpoint has no policy weights"
            raise ConfigError(msg)
        policy.load_state_dict(init.policy_state)
        fwd.load_state_dict(init.forward_state)
        inv.load_state_dict(init.inverse_state)
    w_a = torch.as_tensor(energy_weights(a_dim, config.energy_weights))

    out = Path(out_dir) if out_dir is not None else None
    state_path = out / "train_state.pt" if out is not None else None
    history: list[dict[str, Any]] = []
    done = {s: 0 for s in STAGES}
    # the running average of the policy's floating-point weights during stage (a) (Phase1Config.policy_ema)
    ema: dict[str, torch.Tensor] | None = None
    if config.policy_ema > 0 and config.epochs_joint > 0:
        ema = {k: v.detach().clone() for k, v in policy.state_dict().items() if v.is_floating_point()}
    optim_state: dict[str, Any] | None = None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if state_path is not None and state_path.exists():
        saved = torch.load(state_path, weights_only=True)
        if saved.get("config") != config.to_dict():
            msg = f"{state_path} was written with a different config; use a fresh --out directory or delete it"
            raise ConfigError(msg)
        policy.load_state_dict(saved["policy"])
        fwd.load_state_dict(saved["forward"])
        inv.load_state_dict(saved["inverse"])
        history = list(saved["history"])
        done = {str(k): int(v) for k, v in saved["done"].items()}
        optim_state = saved.get("optim")
        if ema is not None:
            # after stage (a) the saved policy already is the average
            ema = dict(saved["policy_ema"]) if done["joint"] < config.epochs_joint else None
        say(f"resuming from {state_path}: {done}")

    def save_state(optim: torch.optim.Optimizer) -> None:
        if state_path is None:
            return
        tmp = state_path.with_suffix(".tmp")
        torch.save(
            {
                "config": config.to_dict(),
                "policy": policy.state_dict(),
                "forward": fwd.state_dict(),
                "inverse": inv.state_dict(),
                "history": history,
                "done": done,
                "optim": optim.state_dict(),
                **({"policy_ema": ema} if ema is not None else {}),
            },
            tmp,
        )
        tmp.replace(state_path)  # atomic: a kill mid-write never leaves a truncated state file

    def to_t(x: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(x)

    epochs = {"joint": config.epochs_joint, "refine": config.epochs_refine, "align": config.epochs_align}
    for si, stage in enumerate(STAGES):
        if done[stage] >= epochs[stage]:
            continue
        data = d_mix if stage == "joint" else hq_train
        if stage == "align":
            params = list(policy.parameters())
        elif stage == "refine":
            params = list(fwd.parameters()) + list(inv.parameters())
        else:
            params = list(policy.parameters()) + list(fwd.parameters()) + list(inv.parameters())
        for mod, trainable in ((policy, stage != "refine"), (fwd, stage != "align"), (inv, stage != "align")):
            mod.train(trainable)
            for p in mod.parameters():
                p.requires_grad_(trainable)
        lr = config.align_lr if stage == "align" and config.align_lr is not None else config.lr
        optim = torch.optim.Adam(params, lr=lr, weight_decay=config.weight_decay)
        if optim_state is not None and done[stage] > 0:
            optim.load_state_dict(optim_state)
        optim_state = None
        starts = data.segment_starts(config.horizon)
        # -CT draws nothing extra, so its batches (and checkpoint) do not depend on cycle_horizon
        rollout_cyc = stage != "align" and config.lambda_cyc > 0 and config.cycle_horizon > 1
        cyc_starts = data.segment_starts(config.cycle_horizon) if rollout_cyc else starts
        if stage == "align" and policy_rows["align"][1].size == 0:
            msg = f"D_hq has no {config.horizon}-step segments for policy alignment"
            raise DatasetError(msg)
        for epoch in range(done[stage], epochs[stage]):
            rng = np.random.default_rng([config.seed, si, epoch])
            torch.manual_seed(config.seed * 1_000_003 + si * 1000 + epoch)
            if stage == "align":
                n_steps = config.align_steps_per_epoch
                bs = config.align_batch_size
            else:
                bs = config.batch_size
                n_steps = max(1, len(data) // bs)
                if config.max_steps_per_epoch:
                    n_steps = min(n_steps, config.max_steps_per_epoch)
            perm = rng.permutation(len(data))
            sums: dict[str, float] = {}
            bar = _Progress(n_steps, f"{stage} {epoch + 1}/{epochs[stage]}", progress)
            t0 = time.perf_counter()
            for step in range(n_steps):
                if config.lr_decay == "cosine" and stage != "align":
                    frac = (epoch * n_steps + step) / max(1, epochs[stage] * n_steps)
                    for group in optim.param_groups:
                        group["lr"] = lr * 0.5 * (1.0 + math.cos(math.pi * frac))
                terms: dict[str, torch.Tensor] = {}
                if stage != "align":
                    rows = perm[(step * bs) % len(data) :][:bs]
                    s, a, sn = to_t(data.states[rows]), to_t(data.actions[rows]), to_t(data.next_states[rows])
                    terms["dyn"], terms["inv"], terms["cyc"] = feasibility_losses(fwd, inv, s, a, sn)
                    if rollout_cyc and cyc_starts.size:
                        # as many cycle terms as the transition batch: bs / H segments of H steps
                        rows_c = cyc_starts[rng.integers(0, cyc_starts.size, size=max(1, bs // config.cycle_horizon))]
                        s0c, segc, _ = data.segments(config.cycle_horizon, rows_c)
                        _, _, resid = rollout_energy(fwd, inv, to_t(s0c), to_t(segc))
                        terms["cyc"] = resid.square().mean()
                    loss = config.lambda_dyn * terms["dyn"] if stage == "joint" else terms["dyn"]
                    loss = loss + config.lambda_inv * terms["inv"] + config.lambda_cyc * terms["cyc"]
                if stage != "refine":
                    pdata, pstarts, pends = policy_rows[stage]
                    if stage in policy_cdf:
                        pick = np.searchsorted(policy_cdf[stage], rng.random(bs), side="right")
                        seg_rows = pstarts[np.minimum(pick, pstarts.size - 1)]
                    else:
                        seg_rows = pstarts[rng.integers(0, pstarts.size, size=bs)]
                    if pends is not None:
                        s0, segs, iid = pdata.padded_label_segments(config.horizon, seg_rows, hold_keep, pends)
                    else:
                        s0, segs, iid = pdata.label_segments(config.horizon, seg_rows)
                    instr = pdata.instruction_strings(iid)
                    st0 = to_t(s0)
                    terms["policy"] = policy.nll(st0, instr, to_t(segs)).mean() / (config.horizon * a_dim)
                    if stage == "joint":
                        loss = terms["policy"] + loss
                    else:
                        n = config.align_samples_per_component
                        raw, log_pi = policy.rsample_components(st0, instr, n)
                        b, m = log_pi.shape
                        flat = raw.reshape(b * m * n, config.horizon, a_dim)
                        st_rep = st0.repeat_interleave(m * n, dim=0)
                        e, _, _ = rollout_energy(fwd, inv, st_rep, flat, w_a)
                        terms["feas"] = (log_pi.exp() * e.view(b, m, n).mean(-1)).sum(-1).mean()
                        loss = terms["policy"] + config.lambda_feas * terms["feas"]
                optim.zero_grad(set_to_none=True)
                loss.backward()
                if config.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(params, config.grad_clip)
                optim.step()
                if stage == "joint" and ema is not None:
                    with torch.no_grad():
                        cur = policy.state_dict()
                        for k, v in ema.items():
                            v.mul_(config.policy_ema).add_(cur[k], alpha=1.0 - config.policy_ema)
                terms["total"] = loss.detach()
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach())
                bar.update(
                    **{k: float(v.detach()) for k, v in terms.items() if k in ("total", "dyn", "policy", "feas")}
                )
            bar.close()
            row = {
                "stage": stage,
                "epoch": epoch,
                "steps": n_steps,
                "seconds": time.perf_counter() - t0,
                **{k: v / n_steps for k, v in sums.items()},
            }
            history.append(row)
            done[stage] = epoch + 1
            if stage == "joint" and ema is not None and done[stage] == epochs[stage]:
                # stage (a) ends with the averaged policy: later stages and the checkpoint start from it
                policy.load_state_dict({**policy.state_dict(), **ema})
                ema = None
            say(
                f"{stage} epoch {epoch + 1}/{epochs[stage]}: "
                + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if isinstance(v, float))
            )
            save_state(optim)
            if out is not None:
                _write_metrics(out, history, None)

    for mod in (policy, fwd, inv):
        mod.eval()
        for p in mod.parameters():
            p.requires_grad_(False)
    # ---- calibration on held-out high-quality episodes (Sec. III: thresholds of Algorithm 2)
    scorer = FeasibilityScorer(fwd, inv, config.energy_weights)
    held_s0, held_segs, _ = hq_held.segments(config.horizon)
    held_e = _energies_in_chunks(scorer, held_s0, held_segs)
    tau_e = calibrate_tau_e(held_e, config.tau_e_quantile)
    disc = one_step_discrepancies(fwd, hq_held.states, hq_held.actions, hq_held.next_states)
    scale = stats.delta_std if config.tau_delta_scale == "delta_std" else None
    tau_delta = calibrate_tau_delta(disc, spec, config.tau_delta_quantile, scale)
    final: dict[str, Any] = dict(evaluate_backbone(fwd, inv, hq_held))
    final.update(
        {
            "tau_e": tau_e,
            "tau_delta": tau_delta.to_dict(),
            "heldout_energy_median": float(np.median(held_e)),
            "heldout_transitions": len(hq_held),
            "variant": config.variant,
        }
    )
    if d_mix.feasible is not None and (~d_mix.feasible).any() and d_mix.feasible.any():
        from physreflect_ros.core.evaluation import energy_auroc_dataset

        final["mix_energy_auroc"] = energy_auroc_dataset(scorer, d_mix, config.horizon)
    metrics = {"history": history, "final": final}
    ckpt_path = None
    if out is not None:
        bundle = CheckpointBundle(
            state_spec=spec,
            model_config=mcfg,
            policy_config=pcfg,
            norm_stats=stats,
            forward_state=fwd.state_dict(),
            inverse_state=inv.state_dict(),
            policy_state=policy.state_dict(),
            tau_e=tau_e,
            tau_delta=tau_delta,
            variant=config.variant,
            config=config.to_dict(),
            metrics=metrics,
            energy_weights=list(energy_weights(a_dim, config.energy_weights).astype(float)),
        )
        ckpt_path = out / "checkpoint.pt"
        save_checkpoint(ckpt_path, bundle)
        _write_metrics(out, history, final)
        _plot_losses(out / "loss_curves.png", history)
    return Phase1Result(policy, fwd, inv, tau_e, tau_delta, metrics, ckpt_path)


def _energies_in_chunks(scorer: Any, states: np.ndarray, segments: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """E_feas of many (state, segment) pairs, chunked to bound memory."""
    out = [scorer.score(states[i : i + chunk], segments[i : i + chunk]).energies for i in range(0, len(states), chunk)]
    return np.concatenate(out) if out else np.zeros(0, dtype=np.float32)


def _write_metrics(out: Path, history: Sequence[Mapping[str, Any]], final: Mapping[str, Any] | None) -> None:
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps({"history": list(history), "final": final}, indent=2, default=float))
    tmp.replace(out / "metrics.json")


def _plot_losses(path: Path, history: Sequence[Mapping[str, Any]]) -> None:
    """Loss curves per stage (one point per epoch) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = ["total", "policy", "dyn", "inv", "cyc", "feas"]
    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(history))
    for k in keys:
        ys = [float(r[k]) if k in r else np.nan for r in history]
        if not all(np.isnan(ys)):
            ax.plot(x, ys, marker="o", label=k)
    for i, r in enumerate(history):
        if i == 0 or r["stage"] != history[i - 1]["stage"]:
            ax.axvline(i - 0.5, color="gray", lw=0.5)
            ax.text(i - 0.4, 1.0, str(r["stage"]), transform=ax.get_xaxis_transform(), va="top", fontsize=8)
    ax.set_xlabel("epoch (all stages)")
    ax.set_ylabel("loss")
    ax.set_yscale("symlog", linthresh=1e-3)
    if history:  # a run with no epochs (init_from, all stages 0) has no curves to name
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
