"""graph.factory: load_bundle / load_controller pick models/full or models/ct per variant, one torch thread."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.checkpoint import CheckpointBundle, save_checkpoint
from physreflect_ros.core.controller import Controller, ExecutionConfig
from physreflect_ros.core.errors import CheckpointError
from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.state_spec import StateSpec
from physreflect_ros.graph.episode import run_episode
from physreflect_ros.graph.factory import checkpoint_path, load_bundle, load_controller
from physreflect_ros.policies.builtin import BuiltinPolicy, PolicyConfig
from physreflect_ros.sim.perception import STATE_SPEC


def _bundle(variant: str, spec: StateSpec = STATE_SPEC, tau_e: float = 5.0) -> CheckpointBundle:
    torch.manual_seed(0)
    d = spec.dim
    stats = NormStats.identity(d)
    mcfg = ModelConfig(d, 7, (16, 16))
    pcfg = PolicyConfig(d, 7, 8, 2, (16, 16), 8)
    blocks = {k: 1.0 for k in spec.blocks}
    return CheckpointBundle(
        spec, mcfg, pcfg, stats, ForwardModel(mcfg, stats).state_dict(), InverseModel(mcfg, stats).state_dict(),
        BuiltinPolicy(pcfg, stats).state_dict(), tau_e, TauDelta(2.0, blocks), variant,
    )


@pytest.fixture(scope="module")
def models_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("models")
    save_checkpoint(root / "full" / "checkpoint.pt", _bundle("full", tau_e=5.0))
    save_checkpoint(root / "ct" / "checkpoint.pt", _bundle("ct", tau_e=7.0))
    return root


def test_variant_picks_checkpoint_kind_and_sets_one_thread(models_dir: Path) -> None:
    torch.set_num_threads(2)
    c = load_controller(models_dir, ExecutionConfig(variant="full"))
    assert isinstance(c, Controller) and torch.get_num_threads() == 1
    assert c.tau_e == pytest.approx(5.0) and c.tau_delta is not None and c.reflector is not None
    ct = load_controller(models_dir, ExecutionConfig(variant="no_cycle_training"))
    assert ct.tau_e == pytest.approx(7.0)
    base = load_controller(models_dir, ExecutionConfig(variant="base", tau_e_scale=2.0))
    assert base.tau_e == pytest.approx(10.0) and base.reflector is None
    assert load_bundle(models_dir, "ct").variant == "ct"
    assert checkpoint_path(models_dir / "full", "full") == models_dir / "full" / "checkpoint.pt"


def test_controller_runs_an_episode_deterministically(models_dir: Path) -> None:
    def run() -> list[np.ndarray]:
        recs: list[np.ndarray] = []
        ctrl = load_controller(models_dir, ExecutionConfig(variant="full", k=4))
        run_episode("table_busy", 5, controller=ctrl, max_steps=4, sink=lambda t, n, p, s: recs.append(p["actions"]))
        return recs

    a, b = run(), run()
    assert len(a) == 4 and all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def test_refuses_missing_kind_wrong_variant_and_other_layout(tmp_path: Path, models_dir: Path) -> None:
    with pytest.raises(CheckpointError, match="no 'ct' checkpoint"):
        load_bundle(tmp_path, "ct")
    with pytest.raises(CheckpointError, match="kind"):
        load_bundle(models_dir, "nope")
    # a model dir holding a full checkpoint is not a ct checkpoint
    with pytest.raises(CheckpointError, match="expected a 'ct'"):
        load_bundle(models_dir / "full", "ct")
    other = StateSpec(tuple(f"x{i}" for i in range(STATE_SPEC.dim)))
    save_checkpoint(tmp_path / "full" / "checkpoint.pt", _bundle("full", other))
    with pytest.raises(CheckpointError, match="refusing"):
        load_controller(tmp_path, ExecutionConfig(variant="base"))


def test_every_variant_runs_the_same_policy_and_ct_differs_only_in_f_and_g() -> None:
    """Controlled ablations on the committed models: one policy for all five variants; -CT's F and G
    (and the thresholds calibrated on them) are its only difference from full."""
    root = Path(__file__).resolve().parents[2] / "models"
    if not (root / "ct" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    ctrls = {v: load_controller(root, ExecutionConfig(variant=v))
             for v in ("base", "no_reflection", "no_feasibility", "no_cycle_training", "full")}
    ref = ctrls["full"].policy.state_dict()
    for v, c in ctrls.items():
        sd = c.policy.state_dict()
        assert sd.keys() == ref.keys()
        assert all(torch.equal(sd[k], ref[k]) for k in ref), f"{v} runs other policy weights than full"
    full, ct = ctrls["full"].scorer, ctrls["no_cycle_training"].scorer
    f_full, f_ct = full.forward_model.state_dict(), ct.forward_model.state_dict()
    assert any(not torch.equal(f_full[k], f_ct[k]) for k in f_full), "-CT must have its own F"
    g_full, g_ct = full.inverse_model.state_dict(), ct.inverse_model.state_dict()
    assert any(not torch.equal(g_full[k], g_ct[k]) for k in g_full), "-CT must have its own G"
    assert ctrls["no_cycle_training"].tau_e == load_bundle(root, "ct").tau_e
    assert ctrls["full"].tau_e == load_bundle(root, "full").tau_e
