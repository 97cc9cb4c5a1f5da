"""Phase I of Algorithm 1 on in-memory datasets: joint pretraining, evaluator refinement, policy alignment.

train_phase1 drives the stages, each a function of one Phase1Run (the config, the prepared data, the
models and the resumable training state):
    prepare_data -> build_models -> load_train_state
    -> stage_a_joint -> stage_b_refine -> stage_c_align -> calibrate -> save_phase1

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
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from physreflect_ros.core.calibration import TauDelta, calibrate_tau_delta, calibrate_tau_e, one_step_discrepancies
from physreflect_ros.core.checkpoint import CheckpointBundle, CheckpointError, load_checkpoint, save_checkpoint
from physreflect_ros.core.corrective import DRef
from physreflect_ros.core.dataset import TransitionDataset, concat
from physreflect_ros.core.energy import FeasibilityScorer, energy_weights, rollout_energy
from physreflect_ros.core.errors import ConfigError, DatasetError
from physreflect_ros.core.evaluation import energy_auroc_dataset, evaluate_backbone
from physreflect_ros.core.guidance import augment
from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig, feasibility_losses
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.phase1_config import Phase1Config, drop_retired
from physreflect_ros.core.state_spec import StateSpec

__all__ = [
    "STAGES", "GuidedRows", "Phase1Config", "Phase1Data", "Phase1Models", "Phase1Result", "Phase1Run", "PolicyRows",
    "TrainState", "TransitionDataset", "build_models", "calibrate", "load_train_state", "prepare_data", "save_phase1",
    "save_train_state", "stage_a_joint", "stage_b_refine", "stage_c_align", "train_phase1",
]

STAGES = ("joint", "refine", "align")
Terms = dict[str, torch.Tensor]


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


@dataclass
class PolicyRows:
    """Where a stage draws the policy's segments: the data, its segment starts and (padding) its run ends."""

    data: TransitionDataset
    starts: np.ndarray
    ends: np.ndarray | None


@dataclass
class Phase1Data:
    """D_mix, the D_hq split and the policy's rows of stages (a) and (c), checked against the StateSpec."""

    mix: TransitionDataset
    hq_train: TransitionDataset
    hq_held: TransitionDataset
    policy_joint: PolicyRows
    policy_align: PolicyRows
    hold_keep: tuple[int, ...]  # action dims end padding keeps from an episode's last step
    ignored: tuple[int, ...]  # state dims hidden from the policy
    fine: tuple[int, ...]  # state dims the policy also sees as tanh(x / policy_fine_scale)
    guided: GuidedRows | None = None  # corrections learned under their guidance token (train phase1 --guided)


@dataclass
class GuidedRows:
    """Corrections the policy learns under guidance: first states, l (+) g, and the expert's H-step segments."""

    states: np.ndarray  # (N, D) float32
    instructions: list[str]  # the instruction with the token appended (guidance.augment)
    segments: np.ndarray  # (N, H, A) float32

    def __len__(self) -> int:
        return len(self.instructions)


@dataclass
class Phase1Models:
    """The policy, F and G, their network configs and the normalization they train against."""

    policy: Any  # BuiltinPolicy
    fwd: ForwardModel
    inv: InverseModel
    stats: NormStats
    mcfg: ModelConfig
    pcfg: Any  # PolicyConfig


@dataclass
class TrainState:
    """What train_state.pt holds between epochs: the history, the epochs done per stage, the policy average."""

    path: Path | None
    history: list[dict[str, Any]] = field(default_factory=list)
    done: dict[str, int] = field(default_factory=lambda: {s: 0 for s in STAGES})
    ema: dict[str, torch.Tensor] | None = None  # running average of the policy's weights in stage (a)
    optim: dict[str, Any] | None = None  # the optimizer of the stage a resumed run continues


@dataclass
class Phase1Run:
    """One Phase I run: what every stage function reads and advances."""

    config: Phase1Config
    spec: StateSpec
    data: Phase1Data
    models: Phase1Models
    state: TrainState
    out: Path | None
    progress: bool
    say: Callable[[str], None]
    # draws the guided rows of an epoch apart from its other batches, so that a run with corrections
    # draws every D_mix / D_hq batch a run without them draws
    guided_rng: np.random.Generator | None = None

    @property
    def a_dim(self) -> int:
        """Action dimension A."""
        return self.data.mix.action_dim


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
    d_guided: DRef | None = None,
) -> Phase1Result:
    """Run stages (a) joint, (b) refine, (c) align, then calibrate tau_E / tau_delta and save a checkpoint.

    d_guided: corrections (s, l (+) g -> the expert's segment, e.g. `train recovery`'s d_ref.npz) that
    join the policy's L_policy batches under their token (guided_share of each batch), so the policy
    learns them as what the guidance asks for while its unguided data stays D_mix / D_hq.
    """
    say = log or (lambda m: None)
    data = prepare_data(config, d_mix, d_hq, spec, d_dart=d_dart, d_guided=d_guided, say=say)
    models = build_models(config, data, spec)
    out = Path(out_dir) if out_dir is not None else None
    state = load_train_state(config, models, out, say)
    run = Phase1Run(config, spec, data, models, state, out, progress, say)
    stage_a_joint(run)
    stage_b_refine(run)
    stage_c_align(run)
    tau_e, tau_delta, final = calibrate(run)
    metrics = {"history": state.history, "final": final}
    ckpt_path = save_phase1(run, tau_e, tau_delta, metrics) if out is not None else None
    return Phase1Result(models.policy, models.fwd, models.inv, tau_e, tau_delta, metrics, ckpt_path)


# ------------------------------------------------------------------------------------ data, models


def prepare_data(
    config: Phase1Config,
    d_mix: TransitionDataset,
    d_hq: TransitionDataset | None,
    spec: StateSpec,
    *,
    d_dart: TransitionDataset | None = None,
    d_guided: DRef | None = None,
    say: Callable[[str], None] | None = None,
) -> Phase1Data:
    """Check the datasets against the StateSpec, split D_hq into training and held-out episodes, pick policy rows."""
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
        if say is not None:
            say("warning: held-out split of D_hq is empty; calibrating on the training data")
        hq_held = hq_all
    if len(hq_train) == 0:
        hq_train = hq_all
    if d_mix.segment_starts(config.horizon).size == 0:
        msg = f"D_mix has no {config.horizon}-step segments (episodes shorter than the horizon?)"
        raise DatasetError(msg)
    ignored, fine = _field_indices(config, spec)
    pol_data = hq_train if config.policy_data == "hq" else d_mix
    if d_dart is not None:
        if d_dart.state_dim != spec.dim or d_dart.action_dim != d_mix.action_dim:
            msg = f"D_dart dims ({d_dart.state_dim},{d_dart.action_dim}) differ from the StateSpec/D_mix"
            raise DatasetError(msg)
        # DART episodes add the expert's corrections of noisy executions to the policy's data
        pol_data = concat([pol_data, d_dart])
    # the dims the padding keeps from the episode's last step: all of them (repeat), or the gripper
    # (index 6 of the 7-dim action) with zero motion (hold)
    if config.policy_end_padding == "repeat":
        hold_keep: tuple[int, ...] = tuple(range(d_mix.action_dim))
    else:
        hold_keep = (6,) if d_mix.action_dim == 7 else ()
    joint, align = _policy_rows(config, pol_data), _policy_rows(config, hq_train)
    if joint.starts.size == 0:
        msg = f"the policy's data ({config.policy_data}) has no {config.horizon}-step segments"
        raise DatasetError(msg)
    guided = _guided_rows(config, d_guided, spec, d_mix.action_dim)
    if guided is not None and say is not None:
        say(f"guided corrections: {len(guided)} rows, {config.guided_share:.0%} of each policy batch")
    return Phase1Data(d_mix, hq_train, hq_held, joint, align, hold_keep, ignored, fine, guided)


def _guided_rows(config: Phase1Config, d_ref: DRef | None, spec: StateSpec, a_dim: int) -> GuidedRows | None:
    """D_ref's corrections as guided policy rows; DatasetError naming what does not fit the models."""
    if d_ref is None or config.guided_share == 0:
        return None
    d_ref.check_fits(spec, what="the guided corrections (--guided)", horizon=config.horizon, a_dim=a_dim)
    segs = np.asarray(d_ref.a_succ, dtype=np.float32)
    if not (np.isfinite(segs).all() and np.isfinite(d_ref.s_t).all()):
        msg = "the guided corrections hold non-finite states or actions"
        raise DatasetError(msg)
    instr = [augment(li, g) for li, g in zip(d_ref.instructions, d_ref.tokens, strict=True)]
    return GuidedRows(np.asarray(d_ref.s_t, dtype=np.float32), instr, segs)


def _field_indices(config: Phase1Config, spec: StateSpec) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """State dims of policy_ignored_fields and policy_fine_fields; ConfigError naming unknown fields."""
    names = list(spec.field_names)
    for key in ("policy_ignored_fields", "policy_fine_fields"):
        unknown = [f for f in getattr(config, key) if f not in names]
        if unknown:
            msg = f"{key} {unknown} are not StateSpec fields"
            raise ConfigError(msg)
    return (tuple(names.index(f) for f in config.policy_ignored_fields),
            tuple(names.index(f) for f in config.policy_fine_fields))


def _policy_rows(config: Phase1Config, data: TransitionDataset) -> PolicyRows:
    """The policy's segment starts in data (every step with end padding, else where H recorded steps follow)."""
    # padding assumes an episode ends where its task ended: D_hq holds the expert's successful
    # episodes and `train phase1 --dart` loads only the successful DART ones (with policy_data:
    # mix, the noisy episodes that time out are padded too)
    if config.policy_end_padding == "none":
        return PolicyRows(data, data.segment_starts(config.horizon), None)
    ends = data.run_ends()
    return PolicyRows(data, data.padded_starts(config.horizon, ends), ends)


def build_models(config: Phase1Config, data: Phase1Data, spec: StateSpec) -> Phase1Models:
    """Policy, F and G from one seed, or from init_from's checkpoint with its normalization."""
    from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig

    a_dim = data.mix.action_dim
    init = _load_init(config, spec)
    # a warm start keeps the normalization its weights were trained against
    mix = data.mix
    stats = (
        init.norm_stats
        if init is not None
        else NormStats.fit(mix.states, mix.actions, mix.next_states, gripper_index=6 if a_dim == 7 else None)
    )
    mcfg = ModelConfig(spec.dim, a_dim, config.hidden)
    pcfg = PolicyConfig(
        spec.dim, a_dim, config.horizon, config.n_components, config.policy_hidden, config.text_dim,
        action_low=config.action_low, action_high=config.action_high, ignored_inputs=data.ignored,
        fine_inputs=data.fine, fine_scale=config.policy_fine_scale,
    )
    # one seed for all three (the committed checkpoints were trained so): a policy with another
    # head size therefore also starts F and G from other initial weights
    torch.manual_seed(config.seed)
    models = Phase1Models(BuiltinPolicy(pcfg, stats), ForwardModel(mcfg, stats), InverseModel(mcfg, stats), stats,
                          mcfg, pcfg)
    if init is not None:
        _warm_start(config, models, init)
    return models


def _load_init(config: Phase1Config, spec: StateSpec) -> CheckpointBundle | None:
    """init_from's checkpoint (None without one); ConfigError naming the file when it cannot be used."""
    if not config.init_from:
        return None
    try:
        return load_checkpoint(config.init_from, spec)
    except CheckpointError as exc:
        msg = f"Phase1Config.init_from: {exc}"
        raise ConfigError(msg) from exc


def _warm_start(config: Phase1Config, models: Phase1Models, init: CheckpointBundle) -> None:
    """Load init's policy, F and G into models; ConfigError when its network shapes differ from the config's."""
    for what, mine, theirs in (("F/G", models.mcfg, init.model_config), ("policy", models.pcfg, init.policy_config)):
        if theirs is None or mine.to_dict() != theirs.to_dict():
            msg = (
                f"Phase1Config.init_from {config.init_from}: its {what} network "
                f"({None if theirs is None else theirs.to_dict()}) differs from this config's ({mine.to_dict()})"
            )
            raise ConfigError(msg)
    if init.policy_state is None:
        msg = f"Phase1Config.init_from {config.init_from}: the checkpoint has no policy weights"
        raise ConfigError(msg)
    models.policy.load_state_dict(init.policy_state)
    models.fwd.load_state_dict(init.forward_state)
    models.inv.load_state_dict(init.inverse_state)


# ------------------------------------------------------------------------------- resumable state


def load_train_state(
    config: Phase1Config, models: Phase1Models, out: Path | None, say: Callable[[str], None]
) -> TrainState:
    """A fresh training state, or the one <out>/train_state.pt saved (its weights loaded into models)."""
    state = TrainState(out / "train_state.pt" if out is not None else None)
    if config.policy_ema > 0 and config.epochs_joint > 0:
        state.ema = {k: v.detach().clone() for k, v in models.policy.state_dict().items() if v.is_floating_point()}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
    if state.path is None or not state.path.exists():
        return state
    saved = torch.load(state.path, weights_only=True)
    saved_config = saved.get("config")
    # a state file written before options were retired names them at the values the code now uses
    if not isinstance(saved_config, Mapping) or drop_retired(saved_config, str(state.path)) != config.to_dict():
        msg = f"{state.path} was written with a different config; use a fresh --out directory or delete it"
        raise ConfigError(msg)
    models.policy.load_state_dict(saved["policy"])
    models.fwd.load_state_dict(saved["forward"])
    models.inv.load_state_dict(saved["inverse"])
    state.history = list(saved["history"])
    state.done = {str(k): int(v) for k, v in saved["done"].items()}
    state.optim = saved.get("optim")
    if state.ema is not None:
        # after stage (a) the saved policy already is the average
        state.ema = dict(saved["policy_ema"]) if state.done["joint"] < config.epochs_joint else None
    say(f"resuming from {state.path}: {state.done}")
    return state


def save_train_state(run: Phase1Run, optim: torch.optim.Optimizer) -> None:
    """Write the training state to train_state.pt atomically (no-op without an output directory)."""
    state, m = run.state, run.models
    if state.path is None:
        return
    tmp = state.path.with_suffix(".tmp")
    torch.save(
        {
            "config": run.config.to_dict(),
            "policy": m.policy.state_dict(),
            "forward": m.fwd.state_dict(),
            "inverse": m.inv.state_dict(),
            "history": state.history,
            "done": state.done,
            "optim": optim.state_dict(),
            **({"policy_ema": state.ema} if state.ema is not None else {}),
        },
        tmp,
    )
    tmp.replace(state.path)  # atomic: a kill mid-write never leaves a truncated state file


# ----------------------------------------------------------------------------------------- stages


def stage_a_joint(run: Phase1Run) -> None:
    """(a) policy, F and G on D_mix: L_policy + lambda_dyn L_dyn + lambda_inv L_inv + lambda_cyc L_cyc."""
    c, m, st = run.config, run.models, run.state
    feas = _feasibility_terms(run, "joint")

    def step(rng: np.random.Generator, perm: np.ndarray, i: int, bs: int) -> tuple[torch.Tensor, Terms]:
        terms = feas(rng, perm, i, bs)
        loss = c.lambda_dyn * terms["dyn"]
        loss = loss + c.lambda_inv * terms["inv"] + c.lambda_cyc * terms["cyc"]
        st0, instr, segs = _policy_batch(run, run.data.policy_joint, rng, bs)
        terms["policy"] = m.policy.nll(st0, instr, segs).mean() / (c.horizon * run.a_dim)
        return terms["policy"] + loss, terms

    def average() -> None:
        if st.ema is not None:
            with torch.no_grad():
                cur = m.policy.state_dict()
                for k, v in st.ema.items():
                    v.mul_(c.policy_ema).add_(cur[k], alpha=1.0 - c.policy_ema)

    def take_average() -> None:
        # stage (a) ends with the averaged policy: later stages and the checkpoint start from it
        if st.ema is not None:
            m.policy.load_state_dict({**m.policy.state_dict(), **st.ema})
            st.ema = None

    params = [*m.policy.parameters(), *m.fwd.parameters(), *m.inv.parameters()]
    _run_stage(run, "joint", run.data.mix, params, c.lr, step=step, after_step=average, after_last_epoch=take_average)


def stage_b_refine(run: Phase1Run) -> None:
    """(b) F and G on the training split of D_hq, the policy frozen: L_dyn + lambda_inv L_inv + lambda_cyc L_cyc."""
    c, m = run.config, run.models
    feas = _feasibility_terms(run, "refine")

    def step(rng: np.random.Generator, perm: np.ndarray, i: int, bs: int) -> tuple[torch.Tensor, Terms]:
        terms = feas(rng, perm, i, bs)
        loss = terms["dyn"]  # lambda_dyn weighs L_dyn against L_policy, so only in stage (a)
        return loss + c.lambda_inv * terms["inv"] + c.lambda_cyc * terms["cyc"], terms

    _run_stage(run, "refine", run.data.hq_train, [*m.fwd.parameters(), *m.inv.parameters()], c.lr, step=step)


def stage_c_align(run: Phase1Run) -> None:
    """(c) the policy on D_hq under L_policy + lambda_feas E_pi[E_feas], F and G frozen."""
    c, m = run.config, run.models
    if run.state.done["align"] < c.epochs_align and run.data.policy_align.starts.size == 0:
        msg = f"D_hq has no {c.horizon}-step segments for policy alignment"
        raise DatasetError(msg)
    w_a = torch.as_tensor(energy_weights(run.a_dim, c.energy_weights))

    def step(rng: np.random.Generator, perm: np.ndarray, i: int, bs: int) -> tuple[torch.Tensor, Terms]:
        st0, instr, segs = _policy_batch(run, run.data.policy_align, rng, bs)
        terms = {"policy": m.policy.nll(st0, instr, segs).mean() / (c.horizon * run.a_dim)}
        n = c.align_samples_per_component
        raw, log_pi = m.policy.rsample_components(st0, instr, n)
        b, k = log_pi.shape
        flat = raw.reshape(b * k * n, c.horizon, run.a_dim)
        e, _, _ = rollout_energy(m.fwd, m.inv, st0.repeat_interleave(k * n, dim=0), flat, w_a)
        terms["feas"] = (log_pi.exp() * e.view(b, k, n).mean(-1)).sum(-1).mean()
        return terms["policy"] + c.lambda_feas * terms["feas"], terms

    lr = c.align_lr if c.align_lr is not None else c.lr
    _run_stage(run, "align", run.data.hq_train, list(m.policy.parameters()), lr, step=step)


def _feasibility_terms(run: Phase1Run, stage: str) -> Callable[..., Terms]:
    """The batch function of L_dyn, L_inv and L_cyc (along F's H-step rollout when cycle_horizon > 1)."""
    c, m = run.config, run.models
    data = run.data.mix if stage == "joint" else run.data.hq_train
    # -CT draws nothing extra, so its batches (and checkpoint) do not depend on cycle_horizon
    rollout_cyc = c.lambda_cyc > 0 and c.cycle_horizon > 1
    cyc_starts = data.segment_starts(c.cycle_horizon) if rollout_cyc else np.zeros(0, dtype=np.int64)

    def terms(rng: np.random.Generator, perm: np.ndarray, i: int, bs: int) -> Terms:
        rows = perm[(i * bs) % len(data) :][:bs]
        s, a, sn = _t(data.states[rows]), _t(data.actions[rows]), _t(data.next_states[rows])
        out: Terms = {}
        out["dyn"], out["inv"], out["cyc"] = feasibility_losses(m.fwd, m.inv, s, a, sn)
        if cyc_starts.size:
            # as many cycle terms as the transition batch: bs / H segments of H steps
            rows_c = cyc_starts[rng.integers(0, cyc_starts.size, size=max(1, bs // c.cycle_horizon))]
            s0c, segc, _ = data.segments(c.cycle_horizon, rows_c)
            _, _, resid = rollout_energy(m.fwd, m.inv, _t(s0c), _t(segc))
            out["cyc"] = resid.square().mean()
        return out

    return terms


def _policy_batch(
    run: Phase1Run, rows: PolicyRows, rng: np.random.Generator, bs: int
) -> tuple[torch.Tensor, list[str], torch.Tensor]:
    """bs segments of the policy's rows, drawn uniformly: first states, instructions, labelled segments."""
    h = run.config.horizon
    seg_rows = rows.starts[rng.integers(0, rows.starts.size, size=bs)]
    if rows.ends is not None:
        s0, segs, iid = rows.data.padded_label_segments(h, seg_rows, run.data.hold_keep, rows.ends)
    else:
        s0, segs, iid = rows.data.label_segments(h, seg_rows)
    instr = rows.data.instruction_strings(iid)
    g = run.data.guided
    if g is not None and run.guided_rng is not None:
        # guided rows are added to the batch (the share of the whole), drawn from their own stream
        share = run.config.guided_share
        n_g = max(1, round(bs * share / (1.0 - share)))
        pick = run.guided_rng.integers(0, len(g), size=n_g)
        s0 = np.concatenate([s0, g.states[pick]])
        segs = np.concatenate([segs, g.segments[pick]])
        instr = [*instr, *(g.instructions[i] for i in pick)]
    return _t(s0), instr, _t(segs)


def _t(x: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(x)


def _run_stage(
    run: Phase1Run,
    stage: str,
    data: TransitionDataset,
    params: list[torch.nn.Parameter],
    lr: float,
    *,
    step: Callable[[np.random.Generator, np.ndarray, int, int], tuple[torch.Tensor, Terms]],
    after_step: Callable[[], None] | None = None,
    after_last_epoch: Callable[[], None] | None = None,
) -> None:
    """The epochs of one stage not yet done: seeded batches, Adam steps, a history row and train_state.pt per epoch."""
    c, m, st = run.config, run.models, run.state
    si, epochs = STAGES.index(stage), {"joint": c.epochs_joint, "refine": c.epochs_refine, "align": c.epochs_align}
    if st.done[stage] >= epochs[stage]:
        return
    for mod, trainable in ((m.policy, stage != "refine"), (m.fwd, stage != "align"), (m.inv, stage != "align")):
        mod.train(trainable)
        for p in mod.parameters():
            p.requires_grad_(trainable)
    optim = torch.optim.Adam(params, lr=lr, weight_decay=c.weight_decay)
    if st.optim is not None and st.done[stage] > 0:
        optim.load_state_dict(st.optim)
    st.optim = None
    for epoch in range(st.done[stage], epochs[stage]):
        rng = np.random.default_rng([c.seed, si, epoch])
        run.guided_rng = np.random.default_rng([c.seed, si, epoch, 1]) if run.data.guided is not None else None
        torch.manual_seed(c.seed * 1_000_003 + si * 1000 + epoch)
        bs, n_steps = _epoch_steps(c, stage, len(data))
        perm = rng.permutation(len(data))
        sums: dict[str, float] = {}
        bar = _Progress(n_steps, f"{stage} {epoch + 1}/{epochs[stage]}", run.progress)
        t0 = time.perf_counter()
        for i in range(n_steps):
            loss, terms = step(rng, perm, i, bs)
            optim.zero_grad(set_to_none=True)
            loss.backward()
            if c.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(params, c.grad_clip)
            optim.step()
            if after_step is not None:
                after_step()
            terms["total"] = loss.detach()
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach())
            bar.update(**{k: float(v.detach()) for k, v in terms.items() if k in ("total", "dyn", "policy", "feas")})
        bar.close()
        row = {"stage": stage, "epoch": epoch, "steps": n_steps, "seconds": time.perf_counter() - t0,
               **{k: v / n_steps for k, v in sums.items()}}
        st.history.append(row)
        st.done[stage] = epoch + 1
        if st.done[stage] == epochs[stage] and after_last_epoch is not None:
            after_last_epoch()
        run.say(f"{stage} epoch {epoch + 1}/{epochs[stage]}: "
                + ", ".join(f"{k}={v:.4g}" for k, v in row.items() if isinstance(v, float)))
        save_train_state(run, optim)
        if run.out is not None:
            _write_metrics(run.out, st.history, None)


def _epoch_steps(config: Phase1Config, stage: str, n_rows: int) -> tuple[int, int]:
    """(batch size, steps) of one epoch: align_* for stage (c), else one pass (capped by max_steps_per_epoch)."""
    if stage == "align":
        return config.align_batch_size, config.align_steps_per_epoch
    n_steps = max(1, n_rows // config.batch_size)
    if config.max_steps_per_epoch:
        n_steps = min(n_steps, config.max_steps_per_epoch)
    return config.batch_size, n_steps


# ------------------------------------------------------------------------- calibration, checkpoint


def calibrate(run: Phase1Run) -> tuple[float, TauDelta, dict[str, Any]]:
    """Freeze the models; tau_E and tau_delta on the held-out D_hq episodes (Sec. III), with the final metrics."""
    c, m, held = run.config, run.models, run.data.hq_held
    for mod in (m.policy, m.fwd, m.inv):
        mod.eval()
        for p in mod.parameters():
            p.requires_grad_(False)
    scorer = FeasibilityScorer(m.fwd, m.inv, c.energy_weights)
    held_s0, held_segs, _ = held.segments(c.horizon)
    held_e = _energies_in_chunks(scorer, held_s0, held_segs)
    tau_e = calibrate_tau_e(held_e, c.tau_e_quantile)
    disc = one_step_discrepancies(m.fwd, held.states, held.actions, held.next_states)
    scale = m.stats.delta_std if c.tau_delta_scale == "delta_std" else None
    tau_delta = calibrate_tau_delta(disc, run.spec, c.tau_delta_quantile, scale)
    final: dict[str, Any] = dict(evaluate_backbone(m.fwd, m.inv, held))
    final.update({"tau_e": tau_e, "tau_delta": tau_delta.to_dict(), "heldout_energy_median": float(np.median(held_e)),
                  "heldout_transitions": len(held), "variant": c.variant})
    mix = run.data.mix
    if mix.feasible is not None and (~mix.feasible).any() and mix.feasible.any():
        final["mix_energy_auroc"] = energy_auroc_dataset(scorer, mix, c.horizon)
    return tau_e, tau_delta, final


def save_phase1(run: Phase1Run, tau_e: float, tau_delta: TauDelta, metrics: dict[str, Any]) -> Path:
    """Write checkpoint.pt, metrics.json and loss_curves.png under the run's output directory."""
    if run.out is None:
        msg = "save_phase1 needs an output directory"
        raise ConfigError(msg)
    c, m = run.config, run.models
    bundle = CheckpointBundle(
        state_spec=run.spec,
        model_config=m.mcfg,
        policy_config=m.pcfg,
        norm_stats=m.stats,
        forward_state=m.fwd.state_dict(),
        inverse_state=m.inv.state_dict(),
        policy_state=m.policy.state_dict(),
        tau_e=tau_e,
        tau_delta=tau_delta,
        variant=c.variant,
        config=c.to_dict(),
        metrics=metrics,
        energy_weights=list(energy_weights(run.a_dim, c.energy_weights).astype(float)),
    )
    ckpt_path = run.out / "checkpoint.pt"
    save_checkpoint(ckpt_path, bundle)
    _write_metrics(run.out, metrics["history"], metrics["final"])
    _plot_losses(run.out / "loss_curves.png", metrics["history"])
    return ckpt_path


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
