"""Phase II of Algorithm 1, jointly: the Reflector R_omega (L_text) and the guidance-conditioned policy (L_act).

  L_ref = lambda_text L_text + lambda_act L_act + lambda_keep L_keep

L_text: cross entropy of R_omega(s_t, a_fail, delta_t, l) against the teacher's token g, over every
labelled failure of D_fail (class-weighted: teachers' labels are skewed). L_act: the policy's
negative log-likelihood of a_succ given (s_t, l (+) g), over D_ref (core.corrective), per action
dimension. L_keep (not in the paper; a regularizer): the NLL, under the policy being trained, of
segments the *original* policy sampled at the failure states with the plain instruction l, so
fine-tuning on l (+) g does not change what the policy does when no guidance is in force (the
no_reflection variant and every step without guidance). The two models share no parameters; one
optimizer with a parameter group each steps both on the summed loss.

The policy kept is the one of the epoch with the lowest held-out policy loss (lambda_act L_act +
lambda_keep L_keep on held-out episodes), the original included: no policy.pt is written when no
epoch improved on it (the controller then keeps the checkpoint's policy).

Whole episodes are held out (the same split for D_fail and D_ref) for the reported figures:
reflector accuracy against the training teacher and against the physics teacher, per-token recall,
precision and the confusion matrix, confidence calibration (ECE), and the policy's held-out NLL of
a_succ before and after, with and without the guidance. Outputs in OUT: reflector.pt (read by
core.phase2.LearnedReflector), policy.pt (the guidance-conditioned policy, `load_guided_policy`),
metrics.json (Phase I's layout: history + final) and loss_curves.png.
"""

from __future__ import annotations

import copy
import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from physreflect_ros.core.corrective import DRef
from physreflect_ros.core.errors import CheckpointError, DatasetError
from physreflect_ros.core.guidance import TOKENS, augment
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.phase2 import LabelledFailures, Phase2Config, ReflectorNet, check_compatible, save_reflector
from physreflect_ros.core.state_spec import StateSpec

POLICY_FORMAT = "physreflect.guided_policy"
REFLECTOR_FILE = "reflector.pt"
POLICY_FILE = "policy.pt"


@dataclass
class Phase2Outcome:
    """Where the models went and the final metrics (also in metrics.json['final'])."""

    reflector_path: Path
    policy_path: Path | None
    metrics: dict[str, Any]


def holdout_groups(groups: np.ndarray, fraction: float, seed: int) -> set[str]:
    """Episode keys held out: round(fraction * episodes), at least one, chosen with the seed."""
    uniq = np.unique(np.asarray(groups, dtype=str))
    if uniq.size < 2:
        msg = f"need failures from at least 2 episodes for a held-out split, got {uniq.size}"
        raise DatasetError(msg)
    n = min(uniq.size - 1, max(1, round(uniq.size * fraction)))
    rng = np.random.default_rng(seed)
    return {str(g) for g in rng.choice(uniq, size=n, replace=False)}


def _confusion(y: np.ndarray, pred: np.ndarray) -> list[list[int]]:
    m = np.zeros((len(TOKENS), len(TOKENS)), dtype=np.int64)
    np.add.at(m, (y, pred), 1)
    return m.tolist()


def _ece(conf: np.ndarray, correct: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error of the reflector's confidence (equal-width bins)."""
    if conf.size == 0:
        return math.nan
    edges = np.linspace(0.0, 1.0, bins + 1)
    err = 0.0
    for lo, hi in itertools.pairwise(edges):
        m = (conf > lo) & (conf <= hi)
        if m.any():
            err += m.mean() * abs(float(correct[m].mean()) - float(conf[m].mean()))
    return float(err)


def reflector_metrics(y: np.ndarray, pred: np.ndarray, conf: np.ndarray) -> dict[str, Any]:
    """Accuracy, balanced accuracy, per-token recall/precision, confusion (rows: label) and calibration."""
    n = int(y.size)
    if n == 0:
        return {"n": 0, "accuracy": math.nan}
    correct = pred == y
    per_token: dict[str, dict[str, float]] = {}
    recalls = []
    for k, tok in enumerate(TOKENS):
        lab, hit = y == k, pred == k
        if lab.any() or hit.any():
            rec = float(np.mean(pred[lab] == k)) if lab.any() else math.nan
            prec = float(np.mean(y[hit] == k)) if hit.any() else math.nan
            per_token[tok] = {"support": int(lab.sum()), "predicted": int(hit.sum()), "recall": rec, "precision": prec}
            if lab.any():
                recalls.append(rec)
    counts = np.bincount(y, minlength=len(TOKENS))
    return {
        "n": n, "accuracy": float(correct.mean()), "balanced_accuracy": float(np.mean(recalls)),
        "majority_baseline": float(counts.max() / n), "per_token": per_token, "confusion": _confusion(y, pred),
        "mean_confidence": float(conf.mean()),
        "confidence_correct": float(conf[correct].mean()) if correct.any() else math.nan,
        "confidence_wrong": float(conf[~correct].mean()) if (~correct).any() else math.nan,
        "ece": _ece(conf, correct),
    }


class _Batches:
    """Index batches into n items, drawn in order from a permutation that is redrawn when it runs short."""

    def __init__(self, n: int, rng: np.random.Generator) -> None:
        self.n, self.rng = n, rng
        self.perm, self.pos = np.zeros(0, np.int64), 0

    def take(self, k: int) -> np.ndarray:
        """The next k indices."""
        if self.pos + k > self.perm.size:
            self.perm, self.pos = self.rng.permutation(self.n), 0
        out = self.perm[self.pos: self.pos + k]
        self.pos += k
        return out


def _keep_set(policy: Any, states: np.ndarray, instructions: Sequence[str], n: int,
              seed: int) -> tuple[np.ndarray, list[str], np.ndarray]:
    """(states, l, segments): one sample of the original policy per state, with the plain instruction."""
    if n == 0 or len(states) == 0:
        return np.zeros((0, states.shape[1]), np.float32), [], np.zeros((0, policy.default_horizon, 7), np.float32)
    rng = np.random.default_rng([seed, 7])
    rows = rng.choice(len(states), size=min(n, len(states)), replace=False)
    segs = [policy.sample(states[i], instructions[i], k=1, horizon=policy.default_horizon, temperature=1.0,
                          rng=rng)[0] for i in rows]
    return states[rows], [instructions[i] for i in rows], np.asarray(segs, dtype=np.float32)


@torch.no_grad()
def _mean_nll(policy: Any, s: np.ndarray, ins: Sequence[str], seg: np.ndarray) -> float:
    """Mean per-dimension NLL of segments (nan for an empty set)."""
    if len(seg) == 0:
        return math.nan
    was = policy.training
    policy.eval()
    v = policy.nll(torch.as_tensor(s, dtype=torch.float32), list(ins), torch.as_tensor(seg, dtype=torch.float32))
    policy.train(was)
    return float(v.mean()) / float(seg.shape[1] * seg.shape[2])


def train_phase2(
    labelled: LabelledFailures, d_ref: DRef, policy: Any | None, *, spec: StateSpec, stats: NormStats,
    delta_scale: Sequence[float], config: Phase2Config, out: Path, reference_labels: Sequence[str] | None = None,
    extra_metrics: dict[str, Any] | None = None, progress: bool = True, log: Callable[[str], None] | None = None,
) -> Phase2Outcome:
    """Train R_omega on `labelled` and fine-tune `policy` on `d_ref` jointly; write OUT (module docstring)."""
    from physreflect_ros.core.training import _write_metrics

    say = log or (lambda _m: None)
    cfg = config
    n = len(labelled.labels)
    if n < 10:
        msg = f"need at least 10 labelled failures to train the reflector, got {n}"
        raise DatasetError(msg)
    if labelled.states.shape[1] != spec.dim or (len(d_ref) and d_ref.s_t.shape[1] != spec.dim):
        msg = (f"state layout mismatch: the StateSpec has {spec.dim} dims, D_fail {labelled.states.shape[1]}, "
               f"D_ref {d_ref.s_t.shape[1] if len(d_ref) else '-'}")
        raise DatasetError(msg)
    if len(d_ref) and d_ref.layout_digest and d_ref.layout_digest != spec.digest:
        msg = f"D_ref has state layout {d_ref.layout_digest}, the models {spec.digest}"
        raise DatasetError(msg)
    ref_labels = list(reference_labels) if reference_labels is not None else list(labelled.labels)
    if len(ref_labels) != n:
        msg = f"{len(ref_labels)} reference labels for {n} failures"
        raise DatasetError(msg)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    held = holdout_groups(labelled.groups, cfg.holdout_fraction, cfg.seed)
    test = np.array([str(g) in held for g in labelled.groups])
    train = ~test
    y = np.array([TOKENS.index(t) for t in labelled.labels])
    y_ref = np.array([TOKENS.index(t) for t in ref_labels])

    # reflector ----------------------------------------------------------------------------------
    net = ReflectorNet(spec.dim, labelled.actions.shape[1], cfg, stats, delta_scale)
    counts = np.bincount(y[train], minlength=len(TOKENS)).astype(np.float64)
    if cfg.class_weights:
        inv = counts.sum() / np.maximum(counts, 1) / max(1, int((counts > 0).sum()))
        weights = torch.as_tensor(np.where(counts > 0, inv, 0.0), dtype=torch.float32)
        ce = nn.CrossEntropyLoss(weight=weights)
    else:
        ce = nn.CrossEntropyLoss()
    S, A, Dl = (torch.as_tensor(x, dtype=torch.float32) for x in (labelled.states, labelled.actions, labelled.deltas))
    Y = torch.as_tensor(y)
    ins = list(labelled.instructions)
    idx_train = np.flatnonzero(train)

    # policy: D_ref (l (+) g -> a_succ) and the keep set (l -> the original policy's own samples) ----------
    ref_test = np.array([str(g) in held for g in d_ref.groups], dtype=bool)
    ref_train_idx = np.flatnonzero(~ref_test)
    tune = policy is not None and cfg.lambda_act > 0 and ref_train_idx.size > 0
    original = copy.deepcopy(policy).eval() if policy is not None else None
    h_pol = int(policy.default_horizon) if policy is not None else 0
    if policy is not None and len(d_ref) and d_ref.a_succ.shape[1] != h_pol:
        msg = f"D_ref segments have {d_ref.a_succ.shape[1]} steps, the policy's horizon is {h_pol}"
        raise DatasetError(msg)
    aug = [augment(li, g) for li, g in zip(d_ref.instructions, d_ref.tokens, strict=True)]
    empty: tuple[np.ndarray, list[str], np.ndarray] = (np.zeros((0, spec.dim), np.float32), [],
                                                       np.zeros((0, max(1, h_pol), 7), np.float32))
    keep_tr, keep_te = empty, empty
    if original is not None:
        tr_i, te_i = np.flatnonzero(train), np.flatnonzero(test)
        keep_tr = _keep_set(original, labelled.states[tr_i], [ins[i] for i in tr_i], cfg.keep_samples, cfg.seed)
        keep_te = _keep_set(original, labelled.states[te_i], [ins[i] for i in te_i],
                            max(1, cfg.keep_samples // 4), cfg.seed + 1)
    groups_opt: list[dict[str, Any]] = [{"params": net.parameters(), "lr": cfg.lr}]
    if tune and policy is not None:
        policy.train()
        groups_opt.append({"params": policy.parameters(), "lr": cfg.policy_lr, "weight_decay": 0.0})
    elif policy is not None:
        say("phase2: no resolved D_ref failures in the training split: the policy is left as it was")
    opt = torch.optim.AdamW(groups_opt, lr=cfg.lr, weight_decay=cfg.weight_decay)
    per_dim = float(h_pol * 7) if h_pol else 1.0
    S_ref = torch.as_tensor(d_ref.s_t, dtype=torch.float32)
    A_ref = torch.as_tensor(d_ref.a_succ, dtype=torch.float32)
    use_keep = tune and len(keep_tr[2]) > 0 and cfg.lambda_keep > 0
    S_k, I_k, A_k = torch.as_tensor(keep_tr[0]), keep_tr[1], torch.as_tensor(keep_tr[2])

    def held_acc() -> float:
        net.eval()
        with torch.no_grad():
            p = net(S[test], A[test], Dl[test], [ins[i] for i in np.flatnonzero(test)]).argmax(-1).numpy()
        net.train()
        return float(np.mean(p == y[test]))

    history: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    pol_bs = max(1, min(cfg.batch_size, ref_train_idx.size)) if tune else 0
    ref_perm, ref_pos = np.zeros(0, np.int64), 0
    keep_batches = _Batches(len(I_k), rng)
    n_batches = math.ceil(len(idx_train) / cfg.batch_size)
    # one pass over D_ref per epoch, spread over the reflector's batches: D_ref is often a few dozen
    # corrections against thousands of failures, and one policy step per reflector batch overfits them
    n_pol = min(n_batches, math.ceil(ref_train_idx.size / pol_bs)) if tune else 0
    pol_at = set(np.linspace(0, n_batches - 1, n_pol).round().astype(int).tolist()) if n_pol else set()
    n_pol_steps = 0
    te_ref = np.flatnonzero(ref_test)

    def held_policy_loss() -> float:
        """lambda_act NLL(a_succ | l (+) g) + lambda_keep L_keep on held-out episodes (nan when both are empty)."""
        if policy is None:
            return math.nan
        act = _mean_nll(policy, d_ref.s_t[te_ref], [aug[i] for i in te_ref], d_ref.a_succ[te_ref])
        keep = _mean_nll(policy, *keep_te) if use_keep else math.nan
        terms = [w * v for w, v in ((cfg.lambda_act, act), (cfg.lambda_keep, keep)) if not math.isnan(v)]
        return float(sum(terms)) if terms else math.nan

    # the policy kept is the one of the epoch with the lowest held-out policy loss, the original included:
    # with a few dozen corrections, fine-tuning can make unseen corrections less likely, not more
    best_loss, best_epoch = (held_policy_loss(), -1) if tune else (math.nan, -1)
    best_state = copy.deepcopy(policy.state_dict()) if tune and policy is not None else None
    for epoch in range(cfg.epochs):
        net.train()
        perm = rng.permutation(idx_train)
        sums = {"text": 0.0, "act": 0.0, "keep": 0.0}
        n_b = 0
        for bi, i in enumerate(range(0, len(perm), cfg.batch_size)):
            b = perm[i: i + cfg.batch_size]
            l_text = ce(net(S[b], A[b], Dl[b], [ins[j] for j in b]), Y[b])
            total = cfg.lambda_text * l_text
            if tune and policy is not None and bi in pol_at:
                n_pol_steps += 1
                if ref_pos + pol_bs > ref_perm.size:
                    ref_perm, ref_pos = rng.permutation(ref_train_idx), 0
                rb = ref_perm[ref_pos: ref_pos + pol_bs]
                ref_pos += pol_bs
                l_act = policy.nll(S_ref[rb], [aug[j] for j in rb], A_ref[rb]).mean() / per_dim
                total = total + cfg.lambda_act * l_act
                sums["act"] += float(l_act.detach())
                if use_keep:
                    kb = keep_batches.take(min(pol_bs, len(I_k)))
                    l_keep = policy.nll(S_k[kb], [I_k[j] for j in kb], A_k[kb]).mean() / per_dim
                    total = total + cfg.lambda_keep * l_keep
                    sums["keep"] += float(l_keep.detach())
            opt.zero_grad()
            total.backward()
            opt.step()
            sums["text"] += float(l_text.detach())
            n_b += 1
        row: dict[str, Any] = {"stage": "phase2", "epoch": epoch, "text": sums["text"] / max(1, n_b),
                               "act": sums["act"] / max(1, len(pol_at)), "keep": sums["keep"] / max(1, len(pol_at))}
        # L_ref of the epoch from the mean terms (the policy terms ride on only some of the batches)
        row["total"] = cfg.lambda_text * row["text"] + cfg.lambda_act * row["act"] + cfg.lambda_keep * row["keep"]
        if not tune:
            row.pop("act")
            row.pop("keep")
        elif not use_keep:
            row.pop("keep")
        row["heldout_accuracy"] = held_acc()
        if tune and policy is not None:
            v = held_policy_loss()
            row["heldout_policy_loss"] = v
            if math.isnan(best_loss) or v < best_loss:
                best_loss, best_epoch, best_state = v, epoch, copy.deepcopy(policy.state_dict())
        history.append(row)
        if progress and (epoch % 10 == 0 or epoch == cfg.epochs - 1):
            say(f"phase2 epoch {epoch}: " + "  ".join(f"{k} {v:.4g}" for k, v in row.items()
                                                     if isinstance(v, float)))

    # final figures ------------------------------------------------------------------------------
    net.eval()
    with torch.no_grad():
        probs = torch.softmax(net(S, A, Dl, ins), dim=-1).numpy()
    pred, conf = probs.argmax(1), probs.max(1)
    final: dict[str, Any] = {
        "train_size": int(train.sum()), "heldout_size": int(test.sum()), "heldout_episodes": len(held),
        "label_counts": {t: int((y == k).sum()) for k, t in enumerate(TOKENS) if (y == k).any()},
        "reflector_train": reflector_metrics(y[train], pred[train], conf[train]),
        "reflector_heldout": reflector_metrics(y[test], pred[test], conf[test]),
        "reflector_heldout_vs_physics": reflector_metrics(y_ref[test], pred[test], conf[test]),
        "wall_s": 0.0,
    }
    if tune and policy is not None and best_state is not None:
        policy.load_state_dict(best_state)
    improved = tune and best_epoch >= 0
    pol: dict[str, Any] = {"d_ref_size": len(d_ref), "d_ref_train": int(ref_train_idx.size),
                           "d_ref_heldout": int(ref_test.sum()), "fine_tuned": bool(improved),
                           "policy_steps": n_pol_steps, "selected_epoch": best_epoch if tune else None,
                           "heldout_policy_loss": best_loss}
    if tune and not improved:
        say("phase2: no epoch lowered the held-out policy loss; the guided policy stays the original")
    if original is not None and policy is not None:
        policy.eval()
        te = np.flatnonzero(ref_test)
        s_te, a_te = d_ref.s_t[te], d_ref.a_succ[te]
        pol["heldout_nll_guided_before"] = _mean_nll(original, s_te, [aug[i] for i in te], a_te)
        pol["heldout_nll_guided_after"] = _mean_nll(policy, s_te, [aug[i] for i in te], a_te)
        pol["heldout_nll_plain_before"] = _mean_nll(original, s_te, [d_ref.instructions[i] for i in te], a_te)
        pol["heldout_nll_plain_after"] = _mean_nll(policy, s_te, [d_ref.instructions[i] for i in te], a_te)
        pol["heldout_keep_nll_before"] = _mean_nll(original, *keep_te)
        pol["heldout_keep_nll_after"] = _mean_nll(policy, *keep_te)
    final["policy"] = pol
    final["config"] = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(cfg).items()}
    final.update(extra_metrics or {})
    final["wall_s"] = round(time.perf_counter() - t0, 2)
    out.mkdir(parents=True, exist_ok=True)
    summary = {"heldout_accuracy": final["reflector_heldout"]["accuracy"],
               "heldout_accuracy_vs_physics": final["reflector_heldout_vs_physics"]["accuracy"]}
    rpath = save_reflector(out / REFLECTOR_FILE, net, spec=spec, action_dim=int(labelled.actions.shape[1]),
                           config=cfg, stats=stats, delta_scale=delta_scale, metrics=summary)
    ppath = None
    if improved and policy is not None:
        ppath = save_guided_policy(out / POLICY_FILE, policy, spec, metrics=pol)
    elif (out / POLICY_FILE).exists():
        (out / POLICY_FILE).unlink()  # a stale one from an earlier run would be loaded with this reflector
    _write_metrics(out, history, final)
    plot_phase2(out / "loss_curves.png", history)
    return Phase2Outcome(rpath, ppath, final)


def save_guided_policy(path: Path, policy: Any, spec: StateSpec, metrics: dict[str, Any] | None = None) -> Path:
    """The fine-tuned built-in policy (config + weights, plain data: torch.load(weights_only=True))."""
    import json

    tmp = path.with_name(path.name + ".tmp")
    torch.save({"format": POLICY_FORMAT, "state_spec": spec.to_dict(), "state_digest": spec.digest,
                "tokens": list(TOKENS), "policy_config": policy.config.to_dict(),
                "policy_state": policy.state_dict(), "metrics": json.loads(json.dumps(metrics or {}, default=float))},
               tmp)
    tmp.replace(path)
    return path


def load_guided_policy(path: str | Path, spec: StateSpec) -> Any:
    """The guidance-conditioned policy of `train phase2`; refuses another state layout or vocabulary."""
    from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig

    p = Path(path)
    try:
        data = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several unrelated types for missing or corrupt files
        msg = f"cannot load the guided policy {p}: {exc}"
        raise CheckpointError(msg) from exc
    if not isinstance(data, dict) or data.get("format") != POLICY_FORMAT:
        msg = f"{p} is not a guided-policy file (format {data.get('format') if isinstance(data, dict) else None!r})"
        raise CheckpointError(msg)
    check_compatible(data, p, spec, f"guided policy {p.name} state")
    pol = BuiltinPolicy(PolicyConfig.from_dict(data["policy_config"]))
    pol.load_state_dict(data["policy_state"])
    return pol.eval()


def plot_phase2(path: Path, history: Sequence[dict[str, Any]]) -> None:
    """L_text, L_act, L_keep and L_ref per epoch, with the held-out reflector accuracy on a second axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    x = np.arange(len(history))
    for k, label in (("total", "L_ref"), ("text", "L_text"), ("act", "L_act"), ("keep", "L_keep")):
        ys = [float(r.get(k, np.nan)) for r in history]
        if not all(np.isnan(ys)):
            ax.plot(x, ys, label=label)
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss (NLL per action dim for L_act, L_keep)")
    ax2 = ax.twinx()
    ax2.plot(x, [float(r.get("heldout_accuracy", np.nan)) for r in history], color="black", ls="--",
             label="held-out accuracy")
    ax2.set_ylim(0, 1)
    ax2.set_ylabel("reflector held-out accuracy")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def train_guided_policy(
    d_ref: DRef, policy: Any, keep: tuple[np.ndarray, Sequence[str]], *, spec: StateSpec, config: Phase2Config,
    out: Path, anchor_corrections: bool = True, extra_metrics: dict[str, Any] | None = None, progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> Phase2Outcome:
    """L_act on D_ref (l (+) g -> a_succ) + L_keep on the original policy's unguided samples, the policy alone.

    For corrections that are not the reflector's to learn (`train recovery`: the deployed reflector's
    own tokens at the flags, the re-planning expert's actions as a_succ): the reflector is left as it
    is. anchor_corrections: the keep set also holds D_ref's states with the plain instruction, so the
    policy learns the corrections under the token and keeps the original's behaviour without it.
    Whole episodes of D_ref are held out, and a random fifth of the keep states; the policy kept
    is the epoch's (or the original's) with the lowest held-out lambda_act L_act + lambda_keep L_keep.
    OUT gets policy.pt (only when an epoch beat the original), metrics.json and loss_curves.png.
    """
    from physreflect_ros.core.training import _write_metrics

    say = log or (lambda _m: None)
    cfg = config
    h_pol = int(policy.default_horizon)
    d_ref.check_fits(spec, what="D_ref", horizon=h_pol)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    held = holdout_groups(d_ref.groups, cfg.holdout_fraction, cfg.seed)
    test = np.array([str(g) in held for g in d_ref.groups], dtype=bool)
    tr, te = np.flatnonzero(~test), np.flatnonzero(test)
    aug = [augment(li, g) for li, g in zip(d_ref.instructions, d_ref.tokens, strict=True)]
    original = copy.deepcopy(policy).eval()
    k_states, k_ins = np.asarray(keep[0], dtype=np.float32), list(keep[1])
    k_test = rng.random(len(k_ins)) < 0.2
    if anchor_corrections:
        # the corrections' own states with the plain instruction: without the token the policy should still do
        # what the original did there, so the recovery is what the guidance asks for, not a new default
        k_states = np.concatenate([k_states, np.asarray(d_ref.s_t, dtype=np.float32)])
        k_ins = k_ins + list(d_ref.instructions)
        k_test = np.concatenate([k_test, test])
    ktr, kte = np.flatnonzero(~k_test), np.flatnonzero(k_test)
    keep_tr = _keep_set(original, k_states[ktr], [k_ins[i] for i in ktr], cfg.keep_samples, cfg.seed)
    keep_te = _keep_set(original, k_states[kte], [k_ins[i] for i in kte], max(1, cfg.keep_samples // 4),
                        cfg.seed + 1)
    use_keep = cfg.lambda_keep > 0 and len(keep_tr[2]) > 0
    per_dim = float(h_pol * 7)
    S, A = torch.as_tensor(d_ref.s_t, dtype=torch.float32), torch.as_tensor(d_ref.a_succ, dtype=torch.float32)
    S_k, I_k, A_k = torch.as_tensor(keep_tr[0]), keep_tr[1], torch.as_tensor(keep_tr[2])
    opt = torch.optim.AdamW(policy.parameters(), lr=cfg.policy_lr, weight_decay=0.0)

    def held_loss() -> tuple[float, float, float]:
        act = _mean_nll(policy, d_ref.s_t[te], [aug[i] for i in te], d_ref.a_succ[te])
        kp = _mean_nll(policy, *keep_te) if use_keep else math.nan
        terms = [w * v for w, v in ((cfg.lambda_act, act), (cfg.lambda_keep, kp)) if not math.isnan(v)]
        return (float(sum(terms)) if terms else math.nan), act, kp

    best_loss, act0, keep0 = held_loss()
    best_epoch, best_state = -1, copy.deepcopy(policy.state_dict())
    history: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    bs = max(1, min(cfg.batch_size, tr.size))
    keep_batches = _Batches(len(I_k), rng)
    for epoch in range(cfg.epochs):
        policy.train()
        perm = rng.permutation(tr)
        sums, n_b = {"act": 0.0, "keep": 0.0}, 0
        for i in range(0, perm.size, bs):
            b = perm[i: i + bs]
            l_act = policy.nll(S[b], [aug[j] for j in b], A[b]).mean() / per_dim
            total = cfg.lambda_act * l_act
            if use_keep:
                kb = keep_batches.take(min(bs, len(I_k)))
                l_keep = policy.nll(S_k[kb], [I_k[j] for j in kb], A_k[kb]).mean() / per_dim
                total = total + cfg.lambda_keep * l_keep
                sums["keep"] += float(l_keep.detach())
            opt.zero_grad()
            total.backward()
            opt.step()
            sums["act"] += float(l_act.detach())
            n_b += 1
        v, act, kp = held_loss()
        row: dict[str, Any] = {"stage": "recovery", "epoch": epoch, "act": sums["act"] / max(1, n_b),
                               "keep": sums["keep"] / max(1, n_b) if use_keep else math.nan,
                               "heldout_act": act, "heldout_keep": kp, "heldout_policy_loss": v}
        row["total"] = cfg.lambda_act * row["act"] + (cfg.lambda_keep * row["keep"] if use_keep else 0.0)
        if not math.isnan(v) and (math.isnan(best_loss) or v < best_loss):
            best_loss, best_epoch, best_state = v, epoch, copy.deepcopy(policy.state_dict())
        history.append(row)
        if progress and (epoch % 5 == 0 or epoch == cfg.epochs - 1):
            say(f"recovery epoch {epoch}: " + "  ".join(f"{k} {x:.4g}" for k, x in row.items()
                                                       if isinstance(x, float)))
    policy.load_state_dict(best_state)
    policy.eval()
    improved = best_epoch >= 0
    if not improved:
        say("recovery: no epoch lowered the held-out policy loss; no policy.pt is written")
    pol: dict[str, Any] = {
        "d_ref_size": len(d_ref), "d_ref_train": int(tr.size), "d_ref_heldout": int(te.size),
        "heldout_episodes": len(held), "keep_train": len(I_k), "keep_heldout": len(keep_te[1]),
        "fine_tuned": improved, "selected_epoch": best_epoch, "heldout_policy_loss": best_loss,
        "heldout_nll_guided_before": act0, "heldout_nll_guided_after": _mean_nll(
            policy, d_ref.s_t[te], [aug[i] for i in te], d_ref.a_succ[te]),
        "heldout_nll_plain_before": _mean_nll(original, d_ref.s_t[te], [d_ref.instructions[i] for i in te],
                                              d_ref.a_succ[te]),
        "heldout_nll_plain_after": _mean_nll(policy, d_ref.s_t[te], [d_ref.instructions[i] for i in te],
                                             d_ref.a_succ[te]),
        "heldout_keep_nll_before": keep0, "heldout_keep_nll_after": _mean_nll(policy, *keep_te),
        "tokens": {t: int(sum(1 for x in d_ref.tokens if x == t)) for t in TOKENS if t in d_ref.tokens},
    }
    final: dict[str, Any] = {"policy": pol,
                             "config": {k: list(x) if isinstance(x, tuple) else x for k, x in asdict(cfg).items()}}
    final.update(extra_metrics or {})
    final["wall_s"] = round(time.perf_counter() - t0, 2)
    out.mkdir(parents=True, exist_ok=True)
    ppath = None
    if improved:
        ppath = save_guided_policy(out / POLICY_FILE, policy, spec, metrics=pol)
    elif (out / POLICY_FILE).exists():
        (out / POLICY_FILE).unlink()  # a stale one would be loaded with this folder's reflector
    _write_metrics(out, history, final)
    plot_phase2(out / "loss_curves.png", history)
    return Phase2Outcome(out / REFLECTOR_FILE, ppath, final)
