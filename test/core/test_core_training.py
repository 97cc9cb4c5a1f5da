"""Phase I on the toy system: losses fall, E_feas separates feasible/infeasible, resume, checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from physreflect_ros.core.checkpoint import load_checkpoint, save_checkpoint
from physreflect_ros.core.corrective import DRef
from physreflect_ros.core.energy import FeasibilityScorer
from physreflect_ros.core.errors import CheckpointError, ConfigError, DatasetError
from physreflect_ros.core.evaluation import energy_auroc, evaluate_backbone
from physreflect_ros.core.guidance import augment
from physreflect_ros.core.phase1_config import RETIRED
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.core.toy import ToyConfig, make_toy_dataset, toy_segments, toy_state_spec
from physreflect_ros.core.training import Phase1Config, TransitionDataset, train_phase1

ROOT = Path(__file__).resolve().parents[2]

TOY = ToyConfig()


def small_config(**kw: object) -> Phase1Config:
    base = dict(
        horizon=4,
        batch_size=128,
        epochs_joint=5,
        epochs_refine=3,
        epochs_align=1,
        align_steps_per_epoch=5,
        hidden=(64, 64),
        policy_hidden=(64, 64),
        n_components=3,
        text_dim=16,
    )
    base.update(kw)
    return Phase1Config.from_dict(base)


@pytest.fixture(scope="module")
def toy_data() -> tuple[TransitionDataset, TransitionDataset]:
    rng = np.random.default_rng(0)
    return make_toy_dataset(160, TOY, rng, random_fraction=0.4), make_toy_dataset(100, TOY, rng)


@pytest.fixture(scope="module")
def trained(toy_data: tuple[TransitionDataset, TransitionDataset], tmp_path_factory: pytest.TempPathFactory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("run")
    return train_phase1(small_config(), toy_data[0], toy_data[1], toy_state_spec(), out, progress=False), out


def test_losses_decrease_and_artifacts(trained) -> None:
    res, out = trained
    hist = res.metrics["history"]
    joint = [r for r in hist if r["stage"] == "joint"]
    assert joint[-1]["dyn"] < joint[0]["dyn"] and joint[-1]["policy"] < joint[0]["policy"]
    assert joint[-1]["cyc"] < joint[0]["cyc"]
    assert [r["stage"] for r in hist] == ["joint"] * 5 + ["refine"] * 3 + ["align"]
    assert "feas" in hist[-1]
    assert (out / "loss_curves.png").stat().st_size > 0
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["final"]["variant"] == "full" and saved["final"]["tau_e"] == pytest.approx(res.tau_e)


def test_cycle_trained_energy_separates_feasible(trained) -> None:
    res, _ = trained
    rng = np.random.default_rng(5)
    sc = FeasibilityScorer(res.forward_model, res.inverse_model)
    ok, bad = toy_segments(200, 4, TOY, rng, feasible=True), toy_segments(200, 4, TOY, rng, feasible=False)
    assert energy_auroc(sc, ok, bad) > 0.95
    assert res.metrics["final"]["mix_energy_auroc"] > 0.9
    # tau_E sits above typical feasible energies and below infeasible ones
    e_ok, e_bad = sc.score(ok[0], ok[1]).energies, sc.score(bad[0], bad[1]).energies
    assert np.mean(e_ok <= res.tau_e) > 0.5 and np.mean(e_bad > res.tau_e) > 0.9


def test_checkpoint_round_trip_and_layout_refusal(trained, tmp_path: Path, toy_data) -> None:
    res, out = trained
    spec = toy_state_spec()
    b = load_checkpoint(out / "checkpoint.pt", spec, expected_variant="full")
    raw = torch.load(out / "checkpoint.pt", weights_only=True)
    assert raw["state_digest"] == spec.digest
    f, pol = b.build_forward(), b.build_policy()
    s = toy_data[1].states[:5]
    a = toy_data[1].actions[:5]
    with torch.no_grad():
        torch.testing.assert_close(
            f(torch.from_numpy(s), torch.from_numpy(a)), res.forward_model(torch.from_numpy(s), torch.from_numpy(a))
        )
    x = pol.sample(s[0], "move left", k=3, horizon=4, rng=np.random.default_rng(0))
    y = res.policy.sample(s[0], "move left", k=3, horizon=4, rng=np.random.default_rng(0))
    np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)
    assert b.tau_e == pytest.approx(res.tau_e) and b.tau_delta == res.tau_delta
    np.testing.assert_allclose(b.norm_stats.action_std, res.forward_model.a_std.numpy())
    # re-save / re-load keeps everything
    p2 = save_checkpoint(tmp_path / "again.pt", b)
    b2 = load_checkpoint(p2, spec)
    assert b2.metrics["final"]["variant"] == "full" and b2.policy_config == b.policy_config
    other = StateSpec(tuple(f"q{i}" for i in range(spec.dim)))
    with pytest.raises(CheckpointError, match="layout mismatch at field 0"):
        load_checkpoint(out / "checkpoint.pt", other)
    with pytest.raises(CheckpointError, match="'ct'"):
        load_checkpoint(out / "checkpoint.pt", spec, expected_variant="ct")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_ct_variant_resume_and_config_validation(toy_data, tmp_path: Path) -> None:
    cfg = small_config(lambda_cyc=0.0, epochs_joint=2, epochs_refine=1, epochs_align=0, max_steps_per_epoch=5)
    assert cfg.variant == "ct"
    spec = toy_state_spec()
    mix, hq = toy_data
    first = train_phase1(cfg, mix, hq, spec, tmp_path, progress=False)
    assert load_checkpoint(tmp_path / "checkpoint.pt", spec).variant == "ct"
    # a rerun finds every epoch done and continues (here: nothing left) without retraining
    again = train_phase1(cfg, mix, hq, spec, tmp_path, progress=False)
    assert again.metrics["history"] == first.metrics["history"]
    longer = small_config(lambda_cyc=0.0, epochs_joint=3, epochs_refine=1, epochs_align=0, max_steps_per_epoch=5)
    with pytest.raises(ConfigError, match="different config"):
        train_phase1(longer, mix, hq, spec, tmp_path, progress=False)
    with pytest.raises(ConfigError, match="unknown Phase1Config keys"):
        Phase1Config.from_dict({"epochs": 3})
    with pytest.raises(ConfigError, match="lr"):
        Phase1Config(lr=0.0)
    m = evaluate_backbone(first.forward_model, first.inverse_model, hq)
    assert set(m) == {"forward_mse", "inverse_mse", "cycle_error"}


def test_resume_after_interruption_matches(toy_data, tmp_path: Path) -> None:
    mix, hq = toy_data
    spec = toy_state_spec()
    full_cfg = small_config(epochs_joint=2, epochs_refine=0, epochs_align=0, max_steps_per_epoch=4)
    ref = train_phase1(full_cfg, mix, hq, spec, tmp_path / "ref", progress=False)
    # simulate a run killed after epoch 1: keep a state file that records one finished epoch
    part = small_config(epochs_joint=1, epochs_refine=0, epochs_align=0, max_steps_per_epoch=4)
    train_phase1(part, mix, hq, spec, tmp_path / "cut", progress=False)
    state = torch.load(tmp_path / "cut" / "train_state.pt", weights_only=True)
    # as written before options were retired: they name the values the code now always uses
    state["config"] = {**full_cfg.to_dict(), **RETIRED}
    torch.save(state, tmp_path / "cut" / "train_state.pt")
    resumed = train_phase1(full_cfg, mix, hq, spec, tmp_path / "cut", progress=False)
    assert len(resumed.metrics["history"]) == 2
    assert resumed.metrics["history"][1]["total"] == pytest.approx(ref.metrics["history"][1]["total"], rel=1e-4)


def test_dataset_segments_and_validation(tmp_path: Path) -> None:
    ds = TransitionDataset(
        states=np.arange(12, dtype=np.float32).reshape(6, 2),
        actions=np.zeros((6, 7)),
        next_states=np.arange(12, dtype=np.float32).reshape(6, 2) + 1,
        episode_ids=[0, 0, 0, 1, 1, 1],
        step_ids=[0, 1, 2, 0, 1, 3],
        instructions=("x",),
    )
    np.testing.assert_array_equal(ds.segment_starts(2), [0, 1, 3])  # 4->5 skips step 2
    s0, seg, _ = ds.segments(2)
    assert seg.shape == (3, 2, 7) and s0[2, 0] == 6
    ds.save_npz(tmp_path / "d.npz", StateSpec(("a", "b")))
    back, spec = ds.load_npz(tmp_path / "d.npz")
    assert spec is not None and spec.field_names == ("a", "b")
    np.testing.assert_array_equal(back.states, ds.states)
    with pytest.raises(DatasetError, match="actions must be"):
        TransitionDataset(np.zeros((3, 2)), np.zeros((2, 7)), np.zeros((3, 2)), [0, 0, 0], [0, 1, 2])


def test_policy_on_hq_with_ignored_fields(toy_data, tmp_path: Path) -> None:
    mix, hq = toy_data
    spec = toy_state_spec()
    field = spec.field_names[1]
    cfg = small_config(
        epochs_joint=1, epochs_refine=0, epochs_align=0, max_steps_per_epoch=3, policy_data="hq",
        policy_ignored_fields=[field],
    )
    res = train_phase1(cfg, mix, hq, spec, tmp_path, progress=False)
    assert res.policy.config.ignored_inputs == (1,)
    assert load_checkpoint(tmp_path / "checkpoint.pt", spec).build_policy().config.ignored_inputs == (1,)
    with pytest.raises(ConfigError, match="policy_data"):
        small_config(policy_data="expert")
    with pytest.raises(ConfigError, match="not StateSpec fields"):
        train_phase1(small_config(policy_ignored_fields=["nope"]), mix, hq, spec, None, progress=False)


def test_rollout_cycle_loss_option(toy_data, tmp_path: Path) -> None:
    """cycle_horizon > 1 changes what L_cyc measures; -CT ignores it, bit for bit."""
    with pytest.raises(ConfigError, match="cycle_horizon"):
        Phase1Config(cycle_horizon=0)
    mix, hq = toy_data
    spec = toy_state_spec()
    kw = dict(epochs_joint=2, epochs_refine=1, epochs_align=0, max_steps_per_epoch=6)
    one = train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "h1", progress=False)
    roll = train_phase1(small_config(cycle_horizon=4, **kw), mix, hq, spec, tmp_path / "h4", progress=False)
    assert roll.metrics["history"][0]["cyc"] != pytest.approx(one.metrics["history"][0]["cyc"], rel=1e-6)
    ct_kw = dict(lambda_cyc=0.0, **kw)
    ct1 = train_phase1(small_config(**ct_kw), mix, hq, spec, tmp_path / "c1", progress=False)
    ct4 = train_phase1(small_config(cycle_horizon=4, **ct_kw), mix, hq, spec, tmp_path / "c4", progress=False)
    for a, b in zip(ct1.forward_model.state_dict().values(), ct4.forward_model.state_dict().values(), strict=True):
        assert torch.equal(a, b)


def test_policy_ema_averages_the_policy_only_and_resumes(toy_data, tmp_path: Path) -> None:
    """policy_ema swaps in averaged policy weights after stage (a); F/G stay bit-identical; resume is exact."""
    with pytest.raises(ConfigError, match="policy_ema"):
        Phase1Config(policy_ema=1.0)
    mix, hq = toy_data
    spec = toy_state_spec()
    kw = dict(epochs_joint=2, epochs_refine=1, epochs_align=1, max_steps_per_epoch=6, align_steps_per_epoch=2)
    last = train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "last", progress=False)
    ema_cfg = small_config(policy_ema=0.9, **kw)
    avg = train_phase1(ema_cfg, mix, hq, spec, tmp_path / "ema", progress=False)
    for a, b in ((last.forward_model, avg.forward_model), (last.inverse_model, avg.inverse_model)):
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
            assert torch.equal(x, y)
    assert avg.tau_e == last.tau_e
    diff = [not torch.equal(x, y) for x, y in zip(last.policy.state_dict().values(), avg.policy.state_dict().values(),
                                                  strict=True)]
    assert any(diff)

    class Stop(Exception):
        pass

    def stop_after_first_epoch(msg: str) -> None:
        # said before an epoch's state is saved: stopping at epoch 2 leaves epoch 1's state file
        if msg.startswith("joint epoch 2/"):
            raise Stop

    with pytest.raises(Stop):
        train_phase1(ema_cfg, mix, hq, spec, tmp_path / "cut", progress=False, log=stop_after_first_epoch)
    assert "policy_ema" in torch.load(tmp_path / "cut" / "train_state.pt", weights_only=True)
    resumed = train_phase1(ema_cfg, mix, hq, spec, tmp_path / "cut", progress=False)
    for x, y in zip(avg.policy.state_dict().values(), resumed.policy.state_dict().values(), strict=True):
        assert torch.allclose(x, y, atol=1e-6)


def test_padded_label_segments_hold_past_the_episode_end() -> None:
    """A segment may start at any row; steps past its run's last step hold (zero motion, last gripper)."""
    acts = np.zeros((7, 7), dtype=np.float32)
    acts[:, 0] = np.arange(7) + 1.0
    acts[:, 6] = [1, 1, 1, 0, 1, 1, 1]
    labels = acts * 2.0  # the commanded actions are the targets, as in label_segments
    labels[:, 6] = [1, 1, 1, 0, 1, 1, 1]
    acts[:, 6] = 0.5  # executed gripper differs from the commanded: the padding must keep the label's
    ds = TransitionDataset(
        states=np.arange(14, dtype=np.float32).reshape(7, 2), actions=acts,
        next_states=np.zeros((7, 2)), episode_ids=[0, 0, 0, 0, 1, 1, 1], step_ids=[0, 1, 2, 3, 0, 1, 5],
        labels=labels,
    )
    # episode 1 skips steps 2-4: its rows 4-5 and row 6 are separate runs
    np.testing.assert_array_equal(ds.run_ends(), [3, 3, 3, 3, 5, 5, 6])
    s0, seg, _ = ds.padded_label_segments(3, np.array([0, 2, 3, 5, 6]), keep_dims=(6,))
    assert seg.shape == (5, 3, 7)
    np.testing.assert_array_equal(s0[:, 0], [0, 4, 6, 10, 12])
    np.testing.assert_array_equal(seg[0], labels[0:3])  # whole segments are label_segments' rows
    np.testing.assert_array_equal(seg[1, :2], labels[2:4])
    np.testing.assert_array_equal(seg[1, 2], [0, 0, 0, 0, 0, 0, 0])  # past the release: hold it open
    np.testing.assert_array_equal(seg[2, 1:], [[0] * 6 + [0]] * 2)
    np.testing.assert_array_equal(seg[3, 0], labels[5])
    np.testing.assert_array_equal(seg[3, 1:, :6], np.zeros((2, 6)))  # the run ends at row 5 (a gap)
    np.testing.assert_array_equal(seg[3, 1:, 6], [1, 1])  # gripper stays closed as commanded last
    np.testing.assert_array_equal(seg[4], [labels[6], [0] * 6 + [1], [0] * 6 + [1]])
    # but training starts no padded segment at a gap: rows 4-5 end at one, row 6 ends episode 1
    np.testing.assert_array_equal(ds.padded_starts(3), [0, 1, 2, 3, 6])
    np.testing.assert_array_equal(ds.padded_starts(2), [0, 1, 2, 3, 4, 6])
    assert ds.padded_starts(1).size == 7
    np.testing.assert_array_equal(ds.padded_starts(3, ds.run_ends()), [0, 1, 2, 3, 6])  # ends passed in
    np.testing.assert_array_equal(ds.padded_label_segments(1, np.arange(7))[1][:, 0], labels)
    # keeping every dim repeats the last step (policy_end_padding: repeat): a push goes on pushing
    rep = ds.padded_label_segments(3, np.array([5]), keep_dims=range(7))[1][0]
    np.testing.assert_array_equal(rep, labels[[5, 5, 5]])
    # precomputed run ends (what train_phase1 passes for every batch) give the same segments
    again = ds.padded_label_segments(3, np.array([0, 2, 3, 5, 6]), (6,), ds.run_ends())[1]
    np.testing.assert_array_equal(again, seg)
    with pytest.raises(DatasetError, match="ends must be run_ends"):
        ds.padded_label_segments(3, np.array([0]), ends=np.zeros(3, dtype=np.int64))
    with pytest.raises(DatasetError, match="segment starts must index"):
        ds.padded_label_segments(3, np.array([7]))
    with pytest.raises(DatasetError, match="keep_dims"):
        ds.padded_label_segments(3, np.array([0]), keep_dims=(7,))
    empty = TransitionDataset(np.zeros((0, 2)), np.zeros((0, 7)), np.zeros((0, 2)), [], [])
    assert empty.run_ends().size == 0 and empty.padded_starts(3).size == 0


def _ends_on_release(n_episodes: int) -> TransitionDataset:
    """Episodes of 10 steps: still and closed, then the last step opens where state 0 says "seated"."""
    rows = n_episodes * 10
    step = np.tile(np.arange(10), n_episodes)
    states = np.stack([step == 9, step / 9.0], axis=1).astype(np.float32)
    acts = np.zeros((rows, 7), dtype=np.float32)
    acts[:, :6] = np.random.default_rng(0).normal(0.0, 0.01, size=(rows, 6))  # small servo motions
    acts[:, 6] = (step < 9).astype(np.float32)
    return TransitionDataset(states, acts, states.copy(), np.repeat(np.arange(n_episodes), 10), step)


def test_policy_end_padding_teaches_the_last_step() -> None:
    """With hold padding the policy learns the release that only an episode's last step shows."""
    with pytest.raises(ConfigError, match="policy_end_padding"):
        Phase1Config(policy_end_padding="zeros")
    assert Phase1Config().policy_end_padding == "none"  # configs saved before the key trained so
    assert Phase1Config(policy_end_padding="repeat").policy_end_padding == "repeat"
    torch.set_num_threads(1)
    data = _ends_on_release(40)
    # without padding no 4-step segment starts at step 9, the only one that opens
    assert not np.any(data.step_ids[data.segment_starts(4)] == 9)
    cfg = small_config(
        epochs_joint=30, epochs_refine=0, epochs_align=0, policy_data="hq", policy_ema=0.0,
        policy_end_padding="hold", holdout_fraction=0.0, n_components=2, batch_size=64,
    )
    res = train_phase1(cfg, data, data, StateSpec(("seated", "progress")), None, progress=False)
    rng = np.random.default_rng(0)
    last = res.policy.sample(np.array([1.0, 1.0]), "", k=200, horizon=4, rng=rng)
    before = res.policy.sample(np.array([0.0, 8 / 9]), "", k=200, horizon=4, rng=rng)
    assert (last[:, 0, 6] < 0.5).mean() > 0.9  # opens at the release state
    assert (before[:, 0, 6] > 0.5).mean() > 0.9  # and not one step early


def test_end_padding_through_every_policy_stage(toy_data, tmp_path: Path) -> None:
    """hold/repeat padding runs through stage (a) with DART data and stage (c), on other policy batches than none."""
    mix, hq = toy_data
    spec = toy_state_spec()
    kw = dict(epochs_joint=1, epochs_refine=0, epochs_align=1, max_steps_per_epoch=3, align_steps_per_epoch=2,
              policy_data="hq")
    runs = {
        pad: train_phase1(small_config(policy_end_padding=pad, **kw), mix, hq, spec, tmp_path / pad,
                          progress=False, d_dart=hq)
        for pad in ("none", "hold", "repeat")
    }
    for pad in ("hold", "repeat"):
        assert [r["stage"] for r in runs[pad].metrics["history"]] == ["joint", "align"]
        assert load_checkpoint(tmp_path / pad / "checkpoint.pt", spec).config["policy_end_padding"] == pad
        assert runs[pad].metrics["history"][0]["policy"] != pytest.approx(
            runs["none"].metrics["history"][0]["policy"], rel=1e-9
        )


def test_init_from_warm_starts_and_refuses_a_mismatch(trained, toy_data, tmp_path: Path) -> None:
    """init_from starts every network and the normalization from a checkpoint; a shape or layout mismatch is refused."""
    res, out = trained
    mix, hq = toy_data
    spec = toy_state_spec()
    init = str(out / "checkpoint.pt")
    # no epochs: the run returns the init's weights, and calibrating them again gives its tau_E
    same = train_phase1(small_config(init_from=init, epochs_joint=0, epochs_refine=0, epochs_align=0), mix, hq, spec,
                        tmp_path / "same", progress=False)
    for a, b in ((res.policy, same.policy), (res.forward_model, same.forward_model),
                 (res.inverse_model, same.inverse_model)):
        for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
            assert torch.equal(x, y)
    assert same.tau_e == pytest.approx(res.tau_e, rel=1e-6)
    # continued on other data (D_hq as D_mix): the normalization stays the init's, and the first
    # epoch starts from a fitted policy, far below a fresh init's first epoch
    kw = dict(epochs_joint=1, epochs_refine=0, epochs_align=0)
    warm = train_phase1(small_config(init_from=init, **kw), hq, hq, spec, tmp_path / "warm", progress=False)
    cold = train_phase1(small_config(**kw), hq, hq, spec, tmp_path / "cold", progress=False)
    stats = load_checkpoint(warm.checkpoint_path).norm_stats.to_dict()
    assert json.dumps(stats, sort_keys=True) == json.dumps(load_checkpoint(init).norm_stats.to_dict(), sort_keys=True)
    assert warm.metrics["history"][0]["policy"] < cold.metrics["history"][0]["policy"] - 0.5
    with pytest.raises(ConfigError, match=r"init_from .*policy network"):
        train_phase1(small_config(init_from=init, policy_hidden=(32, 32), **kw), mix, hq, spec, progress=False)
    with pytest.raises(ConfigError, match=r"init_from .*F/G network"):
        train_phase1(small_config(init_from=init, hidden=(32,), **kw), mix, hq, spec, progress=False)
    with pytest.raises(ConfigError, match=r"init_from: checkpoint .*missing.pt does not exist"):
        train_phase1(small_config(init_from=str(tmp_path / "missing.pt"), **kw), mix, hq, spec, progress=False)


def test_retired_options_are_dropped_at_their_value_and_refused_at_another(trained, tmp_path: Path) -> None:
    """Retired keys load at the value the code always uses; at any other value they are refused by name."""
    cfg = Phase1Config.from_dict({**small_config().to_dict(), **RETIRED, "policy_tasks": ()})
    assert cfg == small_config() and not set(RETIRED) & set(cfg.to_dict())
    for key, value in (("lr_decay", "cosine"), ("policy_gripper_head", "bernoulli"), ("policy_task_balance", "task"),
                       ("policy_tasks", ["a"])):
        with pytest.raises(ConfigError, match=rf"Phase1Config\.{key} = .* was retired"):
            Phase1Config.from_dict({key: value})
    yaml_file = tmp_path / "old.yaml"
    yaml_file.write_text("phase1:\n  epochs_joint: 2\n  lr_decay: cosine\n")
    with pytest.raises(ConfigError, match=r"old\.yaml: Phase1Config\.lr_decay = 'cosine' was retired"):
        Phase1Config.from_yaml(yaml_file)
    assert not set(RETIRED) & set(Phase1Config.from_yaml(ROOT / "params/train.yaml").to_dict())
    # a checkpoint stores its config: retired keys at the adopted value are dropped, others refused
    _, out = trained
    raw = torch.load(out / "checkpoint.pt", weights_only=True)
    for value, ok in (("none", True), ("cosine", False)):
        raw["config"]["lr_decay"] = value
        torch.save(raw, tmp_path / f"{value}.pt")
        if ok:
            assert "lr_decay" not in load_checkpoint(tmp_path / f"{value}.pt").config
        else:
            with pytest.raises(CheckpointError, match=r"refusing .*cosine\.pt: Phase1Config\.lr_decay = 'cosine'"):
                load_checkpoint(tmp_path / f"{value}.pt")


@pytest.mark.parametrize("variant", ["full", "ct"])
def test_committed_checkpoints_still_load(variant: str) -> None:
    """models/full and models/ct were saved with retired keys (at the adopted values): they load and rebuild."""
    path = ROOT / "models" / variant / "checkpoint.pt"
    stored = torch.load(path, weights_only=True, map_location="cpu")["config"]
    assert {"lr_decay", "policy_gripper_head"} <= set(stored)  # what makes this test worth having
    b = load_checkpoint(path, expected_variant=variant)
    cfg = Phase1Config.from_dict(b.config)
    assert cfg.variant == variant and not set(RETIRED) & set(b.config)
    assert b.build_policy().config.gripper_head == "gaussian"


def _guided_corrections(hq: TransitionDataset, horizon: int, n: int = 64) -> DRef:
    """Corrections at D_hq states under realign: a distinctive segment (+x, gripper open) the expert never does."""
    rows = np.arange(0, len(hq), max(1, len(hq) // n))[:n]
    seg = np.zeros((rows.size, horizon, 7), dtype=np.float32)
    seg[:, :, 0], seg[:, :, 6] = 0.8, 1.0
    instr = list(hq.instruction_strings(hq.instruction_ids[rows]))
    return DRef(hq.states[rows].astype(np.float32), np.zeros((rows.size, 7), np.float32),
                np.zeros_like(hq.states[rows], dtype=np.float32), instr, ["realign"] * rows.size, seg,
                np.array([f"e{i // 8}" for i in range(rows.size)]), rows.astype(np.int64), toy_state_spec().digest)


def test_guided_corrections_are_learned_under_their_token_only(toy_data, tmp_path: Path) -> None:
    """--guided rows join the policy's batches under l (+) g: the token, not the plain instruction, asks for them."""
    mix, hq = toy_data
    spec = toy_state_spec()
    kw = dict(epochs_joint=4, epochs_refine=1, epochs_align=1, max_steps_per_epoch=20, align_steps_per_epoch=5)
    d_ref = _guided_corrections(hq, 4)
    plain = train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "plain", progress=False)
    said: list[str] = []
    guided = train_phase1(small_config(guided_share=0.3, **kw), mix, hq, spec, tmp_path / "guided", progress=False,
                          d_guided=d_ref, log=said.append)
    assert any("guided corrections: 64 rows, 30%" in m for m in said)
    s = torch.as_tensor(d_ref.s_t)
    seg = torch.as_tensor(d_ref.a_succ)
    with_token = [augment(li, g) for li, g in zip(d_ref.instructions, d_ref.tokens, strict=True)]
    with torch.no_grad():
        g_tok = float(guided.policy.nll(s, with_token, seg).mean())
        g_plain = float(guided.policy.nll(s, d_ref.instructions, seg).mean())
        p_tok = float(plain.policy.nll(s, with_token, seg).mean())
    assert g_tok < p_tok and g_tok < g_plain  # learned, and learned as what the token asks for
    assert np.isfinite(guided.tau_e)
    # the checkpoint says how it was trained
    assert load_checkpoint(tmp_path / "guided" / "checkpoint.pt", spec).config["guided_share"] == 0.3


def test_guided_corrections_that_do_not_fit_are_refused_by_name(toy_data, tmp_path: Path) -> None:
    mix, hq = toy_data
    spec = toy_state_spec()
    with pytest.raises(ConfigError, match="guided_share"):
        Phase1Config(guided_share=1.0)
    kw = dict(epochs_joint=1, epochs_refine=1, epochs_align=1, max_steps_per_epoch=2, align_steps_per_epoch=1)
    with pytest.raises(DatasetError, match=r"4-step segments"):
        train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "h", progress=False,
                     d_guided=_guided_corrections(hq, 8))
    bad = _guided_corrections(hq, 4)
    bad.a_succ[3, 1, 2] = np.nan
    with pytest.raises(DatasetError, match="non-finite"):
        train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "nan", progress=False, d_guided=bad)
    other = _guided_corrections(hq, 4)
    other.layout_digest = "0" * 16
    with pytest.raises(DatasetError, match="layout"):
        train_phase1(small_config(**kw), mix, hq, spec, tmp_path / "lay", progress=False, d_guided=other)
