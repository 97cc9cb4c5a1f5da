"""F and G refitted on the policy's transitions: only F and G change, -CT keeps lambda_cyc = 0, metrics reported."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from physreflect_ros.core.errors import ConfigError
from physreflect_ros.core.refit import RefitConfig, refit_backbone
from physreflect_ros.core.training import TransitionDataset

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def policy_data() -> TransitionDataset:
    if not (ROOT / "models" / "full" / "checkpoint.pt").is_file():
        pytest.skip("the committed models are missing")
    from physreflect_ros.core.controller import ExecutionConfig
    from physreflect_ros.eval.policy_calibration import collect_policy_steps
    from physreflect_ros.graph.factory import load_controller

    ctrl = load_controller(ROOT / "models", ExecutionConfig(variant="no_reflection", k=2))
    data = collect_policy_steps(ctrl, ("table_busy", "drawer_cycle"), 5, 3, max_steps=25)
    a = data.arrays()
    return TransitionDataset(a["states"], a["applied"], a["next_states"], a["episode"], a["step"])


def test_refit_changes_f_and_g_only_and_reports_held_out_errors(policy_data: TransitionDataset) -> None:
    from physreflect_ros.graph.factory import load_bundle

    for kind, lam in (("full", 1.0), ("ct", 0.0)):
        bundle = load_bundle(ROOT / "models", kind)
        f0, g0 = dict(bundle.forward_state), dict(bundle.inverse_state)
        p0 = {k: v.clone() for k, v in bundle.policy_state.items()}
        m = refit_backbone(bundle, policy_data, RefitConfig(epochs=2, batch_size=16, holdout_every=3))
        assert m["lambda_cyc"] == lam and m["held_out_episodes"] == 2
        assert m["after"]["forward_mse_normalized"] < m["before"]["forward_mse_normalized"] * 1.5
        assert any(not torch.equal(f0[k], bundle.forward_state[k]) for k in f0)
        assert any(not torch.equal(g0[k], bundle.inverse_state[k]) for k in g0)
        assert all(torch.equal(p0[k], bundle.policy_state[k]) for k in p0), "the policy must not move"
        e = bundle.build_scorer().score(policy_data.states[0], policy_data.actions[None, :8]).energies
        assert np.isfinite(e).all()


def test_refit_refuses_bad_config_and_too_little_data(policy_data: TransitionDataset) -> None:
    from physreflect_ros.graph.factory import load_bundle

    with pytest.raises(ConfigError, match="epochs"):
        RefitConfig(epochs=0)
    tiny = policy_data.subset(np.arange(10))
    with pytest.raises(ConfigError, match="too few transitions"):
        refit_backbone(load_bundle(ROOT / "models", "full"), tiny, RefitConfig(batch_size=64))
