"""Joint Phase II training on a tiny synthetic D_fail / D_ref: held-out accuracy, round trips, layout refusals."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from physreflect_ros.core.corrective import DRef
from physreflect_ros.core.errors import CheckpointError, DatasetError
from physreflect_ros.core.guidance import TOKENS, augment
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.phase2 import LabelledFailures, LearnedReflector, Phase2Config
from physreflect_ros.core.phase2_training import holdout_groups, load_guided_policy, train_phase2
from physreflect_ros.core.reflection import Discrepancy
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.sim.perception import STATE_SPEC

D = STATE_SPEC.dim
H = 4
# the label is a function of which block of delta is largest: learnable from (s, a, delta, l)
BLOCK_TOKEN = {"wrench": "reduce_force", "obj1": "realign", "ee_vel": "slow_down"}


def _data(n_eps: int = 12, per_ep: int = 20, seed: int = 0) -> tuple[LabelledFailures, DRef, NormStats]:
    rng = np.random.default_rng(seed)
    n = n_eps * per_ep
    states = rng.normal(0, 1, (n, D)).astype(np.float32)
    actions = rng.normal(0, 0.05, (n, 7)).astype(np.float32)
    deltas = rng.normal(0, 0.01, (n, D)).astype(np.float32)
    blocks = list(BLOCK_TOKEN)
    which = rng.integers(len(blocks), size=n)
    for i, b in enumerate(which):
        deltas[i, STATE_SPEC.block(blocks[b])] += 2.0
    labels = [BLOCK_TOKEN[blocks[b]] for b in which]
    groups = np.array([f"bag#{i // per_ep}" for i in range(n)])
    ins = ["open the drawer"] * n
    lab = LabelledFailures(states, actions, deltas, ins, labels, groups, np.arange(n))
    # D_ref: for every third failure a correction whose first action depends on the token
    rows = np.arange(0, n, 3)
    a_succ = np.zeros((rows.size, H, 7), np.float32)
    for j, r in enumerate(rows):
        a_succ[j, :, TOKENS.index(labels[r]) % 6] = 0.3
    d_ref = DRef(states[rows], actions[rows], deltas[rows], [ins[r] for r in rows], [labels[r] for r in rows], a_succ,
                 groups[rows], rows, STATE_SPEC.digest)
    stats = NormStats(states.mean(0), states.std(0) + 1e-3, np.zeros(7), np.full(7, 0.1), np.zeros(D), np.ones(D))
    return lab, d_ref, stats


def _policy() -> torch.nn.Module:
    from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig

    torch.manual_seed(0)
    _, _, stats = _data()
    return BuiltinPolicy(PolicyConfig(state_dim=D, horizon=H, n_components=2, hidden=(32, 32), text_dim=8,
                                      n_buckets=256), stats).eval()


CFG = Phase2Config(epochs=25, hidden=(32, 32), text_dim=8, batch_size=64, keep_samples=64, policy_lr=3e-3)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict, LabelledFailures, DRef]:
    torch.set_num_threads(1)
    lab, d_ref, stats = _data()
    out = tmp_path_factory.mktemp("phase2")
    res = train_phase2(lab, d_ref, _policy(), spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=CFG,
                       out=out, progress=False)
    assert res.policy_path is not None
    return out, res.metrics, lab, d_ref


def test_outputs_are_written_like_phase1(trained: tuple) -> None:
    out, m, _, _ = trained
    for name in ("reflector.pt", "policy.pt", "metrics.json", "loss_curves.png"):
        assert (out / name).is_file(), name
    doc = json.loads((out / "metrics.json").read_text())
    assert len(doc["history"]) == CFG.epochs and {"text", "act", "keep", "total"} <= set(doc["history"][0])
    assert doc["final"]["reflector_heldout"]["accuracy"] == m["reflector_heldout"]["accuracy"]


def test_accuracy_is_measured_on_held_out_episodes_only(trained: tuple) -> None:
    _, m, lab, _ = trained
    held = holdout_groups(lab.groups, CFG.holdout_fraction, CFG.seed)
    n_held = int(np.isin(lab.groups, sorted(held)).sum())
    h = m["reflector_heldout"]
    assert m["heldout_size"] == h["n"] == n_held and m["train_size"] == len(lab.labels) - n_held
    assert sum(map(sum, h["confusion"])) == n_held
    assert h["accuracy"] >= 0.8, h  # the block that carries the label is obvious in delta
    assert 0.0 <= h["ece"] <= 1.0 and 0.0 < h["mean_confidence"] <= 1.0


def test_reflector_checkpoint_round_trip_reproduces_the_held_out_accuracy(trained: tuple) -> None:
    out, m, lab, _ = trained
    refl = LearnedReflector(out / "reflector.pt", STATE_SPEC)  # torch.load(weights_only=True) inside
    held = holdout_groups(lab.groups, CFG.holdout_fraction, CFG.seed)
    hits = []
    for i in np.flatnonzero(np.isin(lab.groups, sorted(held))):
        d = Discrepancy(lab.deltas[i], 0.0, {}, True, ("global",))
        r = refl.reflect(lab.states[i], lab.actions[i], d, lab.instructions[i])
        assert r.token in TOKENS and 0.0 < r.confidence <= 1.0 and r.source == "reflector"
        hits.append(r.token == lab.labels[i])
    assert np.mean(hits) == pytest.approx(m["reflector_heldout"]["accuracy"])


def test_guided_policy_round_trip_and_l_act_learned_the_corrections(trained: tuple) -> None:
    out, m, _, d_ref = trained
    pol = load_guided_policy(out / "policy.pt", STATE_SPEC)
    s = torch.as_tensor(d_ref.s_t)
    aug = [augment(li, g) for li, g in zip(d_ref.instructions, d_ref.tokens, strict=True)]
    with torch.no_grad():
        after = pol.nll(s, aug, torch.as_tensor(d_ref.a_succ)).mean()
        before = _policy().nll(s, aug, torch.as_tensor(d_ref.a_succ)).mean()
    assert float(after) < float(before)
    p = m["policy"]
    assert p["fine_tuned"] and p["heldout_nll_guided_after"] < p["heldout_nll_guided_before"]
    assert p["d_ref_train"] + p["d_ref_heldout"] == len(d_ref)


def test_refuses_a_mismatched_state_layout(trained: tuple, tmp_path: Path) -> None:
    out, _, lab, d_ref = trained
    other = StateSpec(tuple(f"f{i}" for i in range(D)), {"all": (0, D)})
    with pytest.raises(CheckpointError, match="refusing"):
        LearnedReflector(out / "reflector.pt", other)
    with pytest.raises(CheckpointError, match="refusing"):
        load_guided_policy(out / "policy.pt", other)
    _, _, stats = _data()
    short = LabelledFailures(lab.states[:, :-1], lab.actions, lab.deltas[:, :-1], lab.instructions, lab.labels,
                             lab.groups)
    with pytest.raises(DatasetError, match="layout"):
        train_phase2(short, d_ref, None, spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=CFG,
                     out=tmp_path)
    foreign = DRef(d_ref.s_t, d_ref.a_fail, d_ref.delta, d_ref.instructions, d_ref.tokens, d_ref.a_succ,
                   d_ref.groups, d_ref.rows, "0123456789abcdef")
    with pytest.raises(DatasetError, match="layout"):
        train_phase2(lab, foreign, None, spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=CFG,
                     out=tmp_path)


def test_without_corrections_only_the_reflector_is_trained(tmp_path: Path) -> None:
    lab, d_ref, stats = _data(n_eps=4, per_ep=5)
    empty = DRef(d_ref.s_t[:0], d_ref.a_fail[:0], d_ref.delta[:0], [], [], d_ref.a_succ[:0], d_ref.groups[:0],
                 d_ref.rows[:0], STATE_SPEC.digest)
    cfg = Phase2Config(epochs=2, hidden=(16,), text_dim=4, keep_samples=8)
    res = train_phase2(lab, empty, _policy(), spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=cfg,
                       out=tmp_path, progress=False)
    assert res.policy_path is None and not (tmp_path / "policy.pt").exists() and not res.metrics["policy"]["fine_tuned"]
    assert (tmp_path / "reflector.pt").is_file()


def test_too_few_failures_or_episodes_are_refused(tmp_path: Path) -> None:
    lab, d_ref, stats = _data(n_eps=1, per_ep=12)
    with pytest.raises(DatasetError, match="2 episodes"):
        train_phase2(lab, d_ref, None, spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=CFG, out=tmp_path)
    lab2, d_ref2, _ = _data(n_eps=3, per_ep=3)
    with pytest.raises(DatasetError, match="at least 10"):
        train_phase2(lab2, d_ref2, None, spec=STATE_SPEC, stats=stats, delta_scale=np.ones(D), config=CFG,
                     out=tmp_path)


def test_the_policy_alone_learns_the_corrections_and_keeps_its_unguided_samples(tmp_path: Path) -> None:
    from physreflect_ros.core.phase2_training import train_guided_policy

    torch.set_num_threads(1)
    lab, d_ref, _ = _data()
    res = train_guided_policy(d_ref, _policy(), (lab.states, list(lab.instructions)), spec=STATE_SPEC, config=CFG,
                              out=tmp_path, progress=False)
    p = res.metrics["policy"]
    assert res.policy_path is not None and (tmp_path / "policy.pt").is_file()
    assert not (tmp_path / "reflector.pt").exists(), "the reflector is not this trainer's to write"
    assert p["fine_tuned"] and p["heldout_nll_guided_after"] < p["heldout_nll_guided_before"]
    held = holdout_groups(d_ref.groups, CFG.holdout_fraction, CFG.seed)
    assert p["d_ref_heldout"] == int(np.isin(d_ref.groups, sorted(held)).sum()) > 0
    assert p["d_ref_train"] + p["d_ref_heldout"] == len(d_ref)
    # the unguided anchor: the original's own samples stay about as likely as before
    assert p["heldout_keep_nll_after"] < p["heldout_keep_nll_before"] + 0.5
    doc = json.loads((tmp_path / "metrics.json").read_text())
    assert len(doc["history"]) == CFG.epochs and {"act", "keep", "heldout_policy_loss"} <= set(doc["history"][0])
    load_guided_policy(tmp_path / "policy.pt", STATE_SPEC)
    # an epoch that wrecks the policy (a huge learning rate) does not beat the original: no policy.pt, and
    # the stale one of the first run is removed (this folder's reflector would load it)
    wild = Phase2Config(**{**CFG.__dict__, "epochs": 1, "policy_lr": 50.0})
    res2 = train_guided_policy(d_ref, _policy(), (lab.states, list(lab.instructions)), spec=STATE_SPEC,
                               config=wild, out=tmp_path, progress=False)
    assert res2.policy_path is None and not (tmp_path / "policy.pt").exists()
    assert not res2.metrics["policy"]["fine_tuned"] and res2.metrics["policy"]["selected_epoch"] == -1
    with pytest.raises(DatasetError, match="horizon"):
        wrong = DRef(d_ref.s_t, d_ref.a_fail, d_ref.delta, d_ref.instructions, d_ref.tokens, d_ref.a_succ[:, :2],
                     d_ref.groups, d_ref.rows, d_ref.layout_digest)
        train_guided_policy(wrong, _policy(), (lab.states, list(lab.instructions)), spec=STATE_SPEC, config=CFG,
                            out=tmp_path, progress=False)
    with pytest.raises(DatasetError, match="layout"):
        other = DRef(d_ref.s_t, d_ref.a_fail, d_ref.delta, d_ref.instructions, d_ref.tokens, d_ref.a_succ,
                     d_ref.groups, d_ref.rows, "0" * 64)
        train_guided_policy(other, _policy(), (lab.states, list(lab.instructions)), spec=STATE_SPEC, config=CFG,
                            out=tmp_path, progress=False)
