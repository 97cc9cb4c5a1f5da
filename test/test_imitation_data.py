"""DART and DAgger data: the recorded (commanded) action is the clean expert's label, the executed one is not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from physreflect_ros.bag.dataset import load_bags
from physreflect_ros.cli.main import main
from physreflect_ros.core.controller import ExecutionConfig
from physreflect_ros.graph.episode import run_episode
from physreflect_ros.graph.factory import load_controller
from physreflect_ros.sim.perception import STATE_SPEC
from physreflect_ros.sim.tasks.base import DartNoise


def test_dart_noise_is_correlated_bounded_and_leaves_the_gripper() -> None:
    rng = np.random.default_rng(0)
    noise = DartNoise(rng, scale=1.0, rho=0.8)
    clean = np.array([0.01, 0.0, -0.02, 0.0, 0.0, 0.0, 1.0])
    out = np.stack([noise.perturb(clean) for _ in range(4000)])
    dev = out[:, :6] - clean[:6]
    assert np.all(out[:, 6] == 1.0)
    # stationary std 8 mm / 0.03 rad per axis, lag-1 autocorrelation rho
    np.testing.assert_allclose(dev.std(0), [0.008] * 3 + [0.03] * 3, rtol=0.15)
    lag1 = np.corrcoef(dev[:-1, 0], dev[1:, 0])[0, 1]
    assert 0.7 < lag1 < 0.9
    assert np.allclose(DartNoise(rng, scale=0.0).perturb(clean), clean)
    with pytest.raises(ValueError, match="rho"):
        DartNoise(rng, rho=1.0)


def _records(**kw: object) -> list[dict]:
    recs: list[dict] = []
    run_episode("part_assembly", 3, max_steps=25, record_sim_state=False,
                sink=lambda t, n, p, st: recs.append(p), **kw)  # type: ignore[arg-type]
    return recs


def test_dart_records_expert_labels_and_executes_noisy_actions() -> None:
    clean = _records(source="expert")
    dart = _records(source="dart", dart_scale=1.0)
    assert dart[0]["source"] == "dart"
    # the first step starts from the same state: the label equals the clean expert's action
    np.testing.assert_allclose(dart[0]["commanded_actions"], clean[0]["commanded_actions"], atol=1e-6)
    applied = np.array([r["actions"][:6] for r in dart])
    labels = np.array([r["commanded_actions"][:6] for r in dart])
    assert np.abs(applied - labels).max() > 1e-3  # noise reached the arm
    # the expert is closed-loop: later labels differ from the clean run's because the states do
    assert not np.allclose([r["commanded_actions"] for r in dart[5:]], [r["commanded_actions"] for r in clean[5:]])


def test_dagger_mixes_policy_steps_and_labels_every_step(tmp_path: Path) -> None:
    ctrl = load_controller(Path("models"), ExecutionConfig(variant="base", temperature=0.3))
    all_expert = _records(source="dagger", controller=ctrl, dagger_beta=1.0)
    clean = _records(source="expert")
    np.testing.assert_allclose([r["actions"] for r in all_expert], [r["actions"] for r in clean], atol=1e-6)
    mixed = _records(source="dagger", controller=ctrl, dagger_beta=0.3)
    differs = [not np.allclose(r["actions"][:6], r["commanded_actions"][:6], atol=1e-6) for r in mixed]
    assert 0 < sum(differs) < len(mixed)  # some steps were the policy's, some the expert's
    assert all(r["variant"] == "dagger" and r["energy"] != r["energy"] for r in mixed)  # no decision recorded
    with pytest.raises(ValueError, match="Controller"):
        run_episode("part_assembly", 3, source="dagger", max_steps=2)


def test_dagger_labels_come_from_the_replanning_expert() -> None:
    """On lid_open the DAgger labeller is Expert(replan=True): with beta 1 (the expert executes every
    step) the episode is the re-planning expert's own, step for step, and it succeeds."""
    from physreflect_ros.sim import make_env

    ctrl = load_controller(Path("models"), ExecutionConfig(variant="base"))
    recs: list[dict] = []
    res = run_episode("lid_open", 5, source="dagger", controller=ctrl, dagger_beta=1.0, record_sim_state=False,
                      sink=lambda t, n, p, st: recs.append(p))
    env = make_env("lid_open", 5)
    env.reset()
    expert = env.expert(rng=np.random.default_rng(5), replan=True)
    for r in recs:
        np.testing.assert_allclose(r["commanded_actions"][:7], np.float32(expert.act(env)), atol=1e-6)
        env.step(np.asarray(r["actions"][:7], dtype=np.float64))
    assert res.success and len(recs) == env.step_count


def test_dataset_labels_come_from_commanded_actions(tmp_path: Path) -> None:
    out = tmp_path / "dart"
    assert main(["collect", "--task", "part_assembly", "--kind", "dart", "--episodes", "1", "--out", str(out),
                 "--dart-scale", "0.5", "--no-progress"]) == 0
    ds, _ = load_bags([out], STATE_SPEC)
    assert ds.labels is not None and ds.labels.shape == ds.actions.shape
    assert np.abs(ds.labels - ds.actions).max() > 1e-3
    _s0, segs, _ = ds.label_segments(4)
    _, executed, _ = ds.segments(4)
    assert segs.shape == executed.shape and not np.allclose(segs, executed)
    sub = ds.subset(np.arange(5))
    np.testing.assert_array_equal(sub.labels, ds.labels[:5])
    p = tmp_path / "d.npz"
    ds.save_npz(p)
    back, _ = type(ds).load_npz(p)
    np.testing.assert_array_equal(back.labels, ds.labels)
    assert main(["collect", "--task", "part_assembly", "--kind", "dagger", "--episodes", "1",
                 "--out", str(tmp_path / "x"), "--no-progress"]) == 2  # dagger needs --policy
