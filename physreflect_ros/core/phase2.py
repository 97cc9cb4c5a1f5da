"""Phase II of Algorithm 1: the Reflector R_omega learned from teacher-labelled failures (L_text).

R_omega(s_t, a_fail, delta_t, l) -> g is a small MLP over the normalized state, the normalized
failing action, the discrepancy divided per dimension by tau_delta's scale (the training data's
one-step delta std, so every dimension is in comparable units) and a hashed embedding of the
instruction; a softmax over the guidance vocabulary gives the token and its confidence. It is
trained with cross entropy on D_fail labelled by a teacher (physics teacher by default), with
whole episodes held out for the accuracy that is reported. `LearnedReflector` plugs it into the
Controller (the Reflector protocol), so the graph's reflector node and the in-process runner use
it the same way.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from physreflect_ros.core.errors import CheckpointError, ConfigError, DatasetError
from physreflect_ros.core.guidance import TOKENS
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.reflection import Discrepancy, Reflection
from physreflect_ros.core.state_spec import StateSpec, StateSpecError

FORMAT = "physreflect.reflector"


@dataclass
class Phase2Config:
    """Hyper-parameters of reflector training."""

    seed: int = 0
    hidden: tuple[int, ...] = (128, 128)
    text_dim: int = 32
    epochs: int = 60
    lr: float = 2e-3
    batch_size: int = 128
    weight_decay: float = 1e-4
    holdout_fraction: float = 0.2
    # joint Phase II (core.phase2_training): L_ref = lambda_text L_text + lambda_act L_act (+ lambda_keep L_keep)
    lambda_text: float = 1.0
    lambda_act: float = 1.0
    lambda_keep: float = 1.0  # NLL of the original policy's own unguided samples: guidance must not erase l
    policy_lr: float = 1e-4
    keep_samples: int = 2048  # states whose unguided samples anchor the policy
    class_weights: bool = True  # inverse-frequency weights in L_text (teachers' labels are skewed)

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or min(self.hidden) < 1 or self.epochs < 1 or self.batch_size < 1 or self.lr <= 0:
            msg = f"Phase2Config has a bad value: {self}"
            raise ConfigError(msg)
        if min(self.lambda_text, self.lambda_act, self.lambda_keep) < 0 or self.policy_lr <= 0 or self.keep_samples < 0:
            msg = (f"Phase2Config: lambdas must be >= 0, policy_lr > 0 and keep_samples >= 0, got "
                   f"{self.lambda_text}, {self.lambda_act}, {self.lambda_keep}, {self.policy_lr}, {self.keep_samples}")
            raise ConfigError(msg)
        if not 0.0 < self.holdout_fraction < 0.9:
            msg = f"Phase2Config.holdout_fraction must be in (0, 0.9), got {self.holdout_fraction}"
            raise ConfigError(msg)


class ReflectorNet(nn.Module):
    """Failure context -> logits over the guidance vocabulary."""

    s_mean: torch.Tensor
    s_std: torch.Tensor
    a_mean: torch.Tensor
    a_std: torch.Tensor
    d_scale: torch.Tensor

    def __init__(self, state_dim: int, action_dim: int, config: Phase2Config, stats: NormStats,
                 delta_scale: Sequence[float]) -> None:
        super().__init__()
        from physreflect_ros.policies.text import HashedTextEncoder

        self.text = HashedTextEncoder(config.text_dim)
        layers: list[nn.Module] = []
        width = 2 * state_dim + action_dim + self.text.out_dim
        for h in config.hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.SiLU()]
            width = h
        layers.append(nn.Linear(width, len(TOKENS)))
        self.mlp = nn.Sequential(*layers)
        self.register_buffer("s_mean", torch.as_tensor(stats.state_mean, dtype=torch.float32))
        self.register_buffer("s_std", torch.as_tensor(stats.state_std, dtype=torch.float32))
        self.register_buffer("a_mean", torch.as_tensor(stats.action_mean, dtype=torch.float32))
        self.register_buffer("a_std", torch.as_tensor(stats.action_std, dtype=torch.float32))
        self.register_buffer("d_scale", torch.as_tensor(np.asarray(delta_scale, dtype=np.float32)))

    def forward(
        self, s: torch.Tensor, a: torch.Tensor, delta: torch.Tensor, instructions: Sequence[str]
    ) -> torch.Tensor:
        """Logits (N, len(TOKENS))."""
        x = torch.cat([
            (s - self.s_mean) / self.s_std,
            (a - self.a_mean) / self.a_std,
            torch.clamp(delta / self.d_scale, -20.0, 20.0),
            self.text(instructions),
        ], dim=-1)
        out: torch.Tensor = self.mlp(x)
        return out


@dataclass
class Phase2Result:
    """Metrics of one training run."""

    train_size: int
    heldout_size: int
    accuracy: float
    heldout_accuracy: float
    per_token: dict[str, dict[str, float]] = field(default_factory=dict)
    label_counts: dict[str, int] = field(default_factory=dict)
    majority_baseline: float = 0.0
    wall_s: float = 0.0


@dataclass
class LabelledFailures:
    """Teacher-labelled failure contexts; `groups` (episode keys) decide the held-out split."""

    states: np.ndarray  # (N, D)
    actions: np.ndarray  # (N, 7) the failing action
    deltas: np.ndarray  # (N, D)
    instructions: list[str]
    labels: list[str]  # vocabulary tokens
    groups: np.ndarray  # (N,)
    rows: np.ndarray | None = None  # (N,) rows of D_fail these came from


def train_reflector(
    data: LabelledFailures, *, spec: StateSpec, stats: NormStats, delta_scale: Sequence[float],
    config: Phase2Config, out: Path, progress: bool = True,
) -> Phase2Result:
    """Fit R_omega on labelled failures; whole groups (episodes) are held out for the reported accuracy."""
    from tqdm import tqdm

    states, actions, deltas, instructions, labels, groups = (
        data.states, data.actions, data.deltas, data.instructions, data.labels, data.groups)
    n = len(labels)
    if n < 10:
        msg = f"need at least 10 labelled failures to train the reflector, got {n}"
        raise DatasetError(msg)
    y = np.array([TOKENS.index(t) for t in labels])
    rng = np.random.default_rng(config.seed)
    torch.manual_seed(config.seed)
    uniq = np.unique(groups)
    held = set(rng.choice(uniq, size=max(1, round(len(uniq) * config.holdout_fraction)), replace=False).tolist())
    test = np.array([g in held for g in groups])
    train = ~test
    net = ReflectorNet(spec.dim, actions.shape[1], config, stats, delta_scale)
    opt = torch.optim.AdamW(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    # class weights: teachers' labels are skewed; without them the net learns the majority token
    counts = np.bincount(y[train], minlength=len(TOKENS)).astype(np.float64)
    inverse = counts.sum() / np.maximum(counts, 1) / max(1, int((counts > 0).sum()))
    weights = torch.as_tensor(np.where(counts > 0, inverse, 0.0), dtype=torch.float32)
    loss_fn = nn.CrossEntropyLoss(weight=weights)
    S, A, Dl = (torch.as_tensor(x, dtype=torch.float32) for x in (states, actions, deltas))
    Y = torch.as_tensor(y)
    ins = list(instructions)
    idx_train = np.flatnonzero(train)
    t0 = time.perf_counter()
    history = []
    for epoch in range(config.epochs):
        net.train()
        perm = rng.permutation(idx_train)
        total = 0.0
        for i in range(0, len(perm), config.batch_size):
            b = perm[i : i + config.batch_size]
            logits = net(S[b], A[b], Dl[b], [ins[j] for j in b])
            loss = loss_fn(logits, Y[b])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
        history.append({"epoch": epoch, "loss": total / max(1, len(perm))})
        if progress and epoch % 10 == 0:
            tqdm.write(f"phase2 epoch {epoch}: loss {history[-1]['loss']:.4f}")
    net.eval()
    with torch.no_grad():
        pred = net(S, A, Dl, ins).argmax(dim=-1).numpy()
    acc = float(np.mean(pred[train] == y[train]))
    hacc = float(np.mean(pred[test] == y[test])) if test.any() else math.nan
    per_token = {}
    for k, tok in enumerate(TOKENS):
        m = test & (y == k)
        if m.any():
            per_token[tok] = {"heldout": int(m.sum()), "recall": float(np.mean(pred[m] == k))}
    label_counts = {tok: int((y == k).sum()) for k, tok in enumerate(TOKENS) if (y == k).any()}
    majority = float(np.max(np.bincount(y[test], minlength=len(TOKENS))) / max(1, test.sum())) if test.any() else 0.0
    res = Phase2Result(int(train.sum()), int(test.sum()), acc, hacc, per_token, label_counts, majority,
                       time.perf_counter() - t0)
    out.mkdir(parents=True, exist_ok=True)
    save_reflector(out / "reflector.pt", net, spec=spec, action_dim=int(actions.shape[1]), config=config,
                   stats=stats, delta_scale=delta_scale, metrics=asdict(res))
    (out / "metrics.json").write_text(json.dumps({**asdict(res), "history": history}, indent=2))
    return res


def save_reflector(
    path: Path, net: ReflectorNet, *, spec: StateSpec, action_dim: int, config: Phase2Config, stats: NormStats,
    delta_scale: Sequence[float], metrics: dict[str, Any],
) -> Path:
    """Write R_omega as LearnedReflector reads it (plain data and tensors: torch.load(weights_only=True))."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({
        "format": FORMAT, "tokens": list(TOKENS), "state_spec": spec.to_dict(), "state_digest": spec.digest,
        "action_dim": int(action_dim), "config": {k: list(v) if isinstance(v, tuple) else v
                                                  for k, v in asdict(config).items()},
        "norm_stats": stats.to_dict(), "delta_scale": [float(x) for x in delta_scale],
        "state_dict": net.state_dict(), "metrics": json.loads(json.dumps(metrics, default=float)),
    }, tmp)
    tmp.replace(path)
    return path


def check_compatible(data: dict[str, Any], p: Path, spec: StateSpec, what: str) -> None:
    """Refuse a loaded Phase II file (reflector or guided policy) made for another state layout
    or guidance vocabulary: CheckpointError naming `p` (`what` names the state in the message)."""
    try:
        spec.check_same(StateSpec.from_dict(data["state_spec"]), what)
    except StateSpecError as exc:
        msg = f"refusing {p}: {exc}"
        raise CheckpointError(msg) from exc
    if list(data["tokens"]) != list(TOKENS):
        msg = f"{p} was trained on another guidance vocabulary: {data['tokens']}"
        raise CheckpointError(msg)


class LearnedReflector:
    """R_omega as a Reflector for the Controller."""

    def __init__(self, path: str | Path, spec: StateSpec) -> None:
        p = Path(path)
        try:
            data = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as exc:
            msg = f"cannot load reflector {p}: {exc}"
            raise CheckpointError(msg) from exc
        if data.get("format") != FORMAT:
            msg = f"{p} is not a reflector checkpoint (format {data.get('format')!r})"
            raise CheckpointError(msg)
        check_compatible(data, p, spec, "reflector state")
        c = data["config"]
        # the architecture is all a loaded net needs; training-only keys may come and go between versions
        cfg = Phase2Config(hidden=tuple(int(h) for h in c["hidden"]), text_dim=int(c["text_dim"]))
        self.net = ReflectorNet(spec.dim, int(data["action_dim"]), cfg, NormStats.from_dict(data["norm_stats"]),
                                data["delta_scale"])
        self.net.load_state_dict(data["state_dict"])
        self.net.eval()
        self.metrics: dict[str, Any] = dict(data.get("metrics", {}))

    @torch.no_grad()
    def reflect(self, s_t: np.ndarray, a_best: np.ndarray, d: Discrepancy, instruction: str) -> Reflection:
        """The most probable token and its softmax probability."""
        s = torch.as_tensor(np.asarray(s_t, dtype=np.float32)[None])
        a = torch.as_tensor(np.asarray(a_best, dtype=np.float32).reshape(-1, 7)[:1])
        dl = torch.as_tensor(np.asarray(d.delta, dtype=np.float32)[None])
        probs = torch.softmax(self.net(s, a, dl, [instruction]), dim=-1)[0]
        k = int(torch.argmax(probs))
        return Reflection(TOKENS[k], float(probs[k]), "reflector")


def load_d_fail(folder: str | Path) -> dict[str, Any]:
    """The shards written by `physreflect replay` concatenated (arrays; sim_state a list) plus their index rows."""
    root = Path(folder)
    shards = sorted(root.glob("part_*.npz"))
    if not shards:
        msg = f"{root} holds no D_fail shards (part_*.npz); build them with `physreflect replay`"
        raise DatasetError(msg)
    parts: dict[str, list[np.ndarray]] = {}
    names: list[str] | None = None
    sim_states: list[np.ndarray] = []
    for sh in shards:
        with np.load(sh) as z:
            shard_names = [str(n) for n in z["diagnostic_names"]]
            if names is None:
                names = shard_names
            diag = z["diagnostics"]
            if shard_names != names:  # align columns by name
                col = {n: i for i, n in enumerate(shard_names)}
                diag = np.stack([diag[:, col[n]] if n in col else np.full(len(diag), np.nan) for n in names], axis=1)
            for key in ("s_t", "a_fail", "delta", "instruction", "task", "episode_id", "step_id"):
                parts.setdefault(key, []).append(z[key])
            parts.setdefault("diagnostics", []).append(diag)
            n_rows = len(z["s_t"])
            digests = z["layout_digest"] if "layout_digest" in z else np.full(n_rows, "")
            parts.setdefault("s_next", []).append(z["s_next"] if "s_next" in z else np.full_like(z["s_t"], np.nan))
            parts.setdefault("layout_digest", []).append(digests.astype(str))
            # shards pad the per-task state sizes with NaN to one width: cut each back to its own size
            for row in z["sim_state"] if "sim_state" in z else np.zeros((n_rows, 0)):
                ok = np.flatnonzero(~np.isnan(row))
                sim_states.append(row[: ok[-1] + 1] if ok.size else np.zeros(0))
    out: dict[str, Any] = {k: np.concatenate(v) for k, v in parts.items()}
    out["diagnostic_names"] = names or []
    out["sim_state"] = sim_states
    rows = [json.loads(line) for line in (root / "index.jsonl").read_text().splitlines()]
    out["bag"] = np.array([r["bag"] for r in rows])
    return out


def label_failures(d_fail: dict[str, Any], teacher: Any, spec: StateSpec) -> LabelledFailures:
    """Ask a teacher for every failure; failures the teacher cannot label are left out (and counted by the caller)."""
    from physreflect_ros.core.teachers import FailureContext, TeacherError

    keep, labels = [], []
    names = list(d_fail["diagnostic_names"])
    for i in range(len(d_fail["s_t"])):
        diag = {n: float(v) for n, v in zip(names, d_fail["diagnostics"][i], strict=True) if not math.isnan(float(v))}
        ctx = FailureContext(d_fail["s_t"][i], d_fail["a_fail"][i][None], d_fail["delta"][i],
                             str(d_fail["instruction"][i]), diag)
        try:
            labels.append(teacher.label(ctx).token)
        except TeacherError:
            continue
        keep.append(i)
    idx = np.asarray(keep, dtype=np.int64)
    groups = np.array([f"{d_fail['bag'][i]}#{int(d_fail['episode_id'][i])}" for i in idx])
    return LabelledFailures(d_fail["s_t"][idx], d_fail["a_fail"][idx], d_fail["delta"][idx],
                            [str(x) for x in d_fail["instruction"][idx]], labels, groups, idx)
