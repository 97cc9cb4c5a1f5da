"""E_feas on hand-computed cases, W_a, rollout order, fast path and batching."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from physreflect_ros.core.energy import FeasibilityScorer, energy_weights, rollout_energy
from physreflect_ros.core.errors import ConfigError, ShapeError
from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig
from physreflect_ros.core.normalization import NormStats


class LinearF(nn.Module):
    """s' = A s + B a."""

    def __init__(self, a_mat: list[list[float]], b_mat: list[list[float]]) -> None:
        super().__init__()
        self.register_buffer("A", torch.tensor(a_mat, dtype=torch.float32))
        self.register_buffer("B", torch.tensor(b_mat, dtype=torch.float32))
        self.register_buffer("s_mean", torch.zeros(len(a_mat)))

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return s @ self.A.T + a @ self.B.T


class LinearG(nn.Module):
    """a_hat = C (s' - s), identity action normalization."""

    def __init__(self, c_mat: list[list[float]]) -> None:
        super().__init__()
        self.register_buffer("C", torch.tensor(c_mat, dtype=torch.float32))
        self.register_buffer("a_mean", torch.zeros(len(c_mat)))

    def normalized_action(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        return (s_next - s) @ self.C.T

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return a


def test_blocked_dimension_energy_by_hand() -> None:
    # the second action dim has no effect on the state, so it is unexplainable: delta = (0, a2)
    f = LinearF([[1, 0], [0, 1]], [[1, 0], [0, 0]])
    g = LinearG([[1, 0], [0, 0]])
    acts = np.array([[[1, 2], [3, 4]]], dtype=np.float32)
    res = FeasibilityScorer(f, g).score(np.zeros(2, np.float32), acts)
    assert res.energies[0] == pytest.approx(2**2 + 4**2)
    np.testing.assert_allclose(res.residuals[0], [[0, 2], [0, 4]])
    np.testing.assert_allclose(res.step_energies[0], [4, 16])
    weighted = FeasibilityScorer(f, g, weights=[1.0, 0.5]).score(np.zeros(2, np.float32), acts)
    assert weighted.energies[0] == pytest.approx(0.5 * (4 + 16))


def test_rollout_order_and_inverse_pairs() -> None:
    # s' = 2s + a from s0 = 1 with a = 1,2,3 gives 3, 8, 19; G(s,s') = s' - s reconstructs 2, 5, 11
    f = LinearF([[2.0]], [[1.0]])
    g = LinearG([[1.0]])
    res = FeasibilityScorer(f, g).score(np.ones(1, np.float32), np.array([[[1], [2], [3]]], np.float32))
    np.testing.assert_allclose(res.predicted_states[0, :, 0], [3, 8, 19])
    np.testing.assert_allclose(res.residuals[0, :, 0], [1 - 2, 2 - 5, 3 - 11])
    assert res.energies[0] == pytest.approx(1 + 9 + 64)


def _random_models(d: int = 10, hidden: int = 32) -> tuple[ForwardModel, InverseModel]:
    rng = np.random.default_rng(1)
    stats = NormStats(
        rng.normal(size=d),
        rng.uniform(0.5, 2, d),
        rng.normal(size=7),
        rng.uniform(0.5, 2, 7),
        0.1 * rng.normal(size=d),
        rng.uniform(0.1, 1, d),
    )
    torch.manual_seed(0)
    cfg = ModelConfig(d, 7, (hidden, hidden))
    return ForwardModel(cfg, stats).eval(), InverseModel(cfg, stats).eval()


def test_fast_path_matches_reference_and_weights() -> None:
    f, g = _random_models()
    rng = np.random.default_rng(2)
    s = rng.normal(size=10).astype(np.float32)
    a = rng.normal(size=(5, 4, 7)).astype(np.float32)
    w = rng.uniform(0, 2, 7)
    fast = FeasibilityScorer(f, g, weights=w)
    ref = FeasibilityScorer(f, g, weights=w, fast=False)
    assert fast.fast and not ref.fast
    r1, r2 = fast.score(s, a), ref.score(s, a)
    np.testing.assert_allclose(r1.energies, r2.energies, rtol=1e-4)
    np.testing.assert_allclose(r1.predicted_states, r2.predicted_states, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(r1.residuals, r2.residuals, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(r1.step_energies.sum(1), r1.energies, rtol=1e-5)
    # W_a: energy is the w-weighted sum of squared normalized residuals
    np.testing.assert_allclose(r1.energies, (r1.residuals**2 * w).sum((1, 2)), rtol=1e-4)
    with torch.no_grad():
        e, _, _ = rollout_energy(
            f, g, torch.from_numpy(s), torch.from_numpy(a), torch.as_tensor(w, dtype=torch.float32)
        )
    np.testing.assert_allclose(r1.energies, e.numpy(), rtol=1e-4)
    assert r1.best == int(np.argmin(r1.energies))


def test_batched_equals_loop_and_per_candidate_states() -> None:
    f, g = _random_models()
    rng = np.random.default_rng(3)
    s = rng.normal(size=10).astype(np.float32)
    a = rng.normal(size=(6, 3, 7)).astype(np.float32)
    sc = FeasibilityScorer(f, g)
    batched = sc.score(s, a)
    for i in range(6):
        single = sc.score(s, a[i : i + 1])
        np.testing.assert_allclose(single.energies[0], batched.energies[i], rtol=1e-4)
        np.testing.assert_allclose(single.predicted_states[0], batched.predicted_states[i], rtol=1e-4, atol=1e-5)
    per = sc.score(np.repeat(s[None], 6, 0), a)
    np.testing.assert_allclose(per.energies, batched.energies, rtol=1e-5)


def test_refresh_picks_up_new_weights() -> None:
    f, g = _random_models()
    sc = FeasibilityScorer(f, g)
    s, a = np.zeros(10, np.float32), np.ones((2, 2, 7), np.float32)
    before = sc.score(s, a).energies.copy()
    with torch.no_grad():
        g.mlp.net[-1].bias.add_(1.0)
    sc.refresh()
    after = sc.score(s, a).energies
    np.testing.assert_allclose(after, FeasibilityScorer(f, g, fast=False).score(s, a).energies, rtol=1e-4)
    assert not np.allclose(before, after)


def test_bad_inputs_are_refused() -> None:
    f, g = _random_models()
    sc = FeasibilityScorer(f, g)
    with pytest.raises(ShapeError, match="candidates must be"):
        sc.score(np.zeros(10), np.zeros((2, 7)))
    with pytest.raises(ShapeError, match="state must be"):
        sc.score(np.zeros(9), np.zeros((2, 3, 7)))
    with pytest.raises(ConfigError, match="W_a"):
        energy_weights(7, [1.0] * 6)
    with pytest.raises(ConfigError, match=">= 0"):
        energy_weights(2, [1.0, -1.0])
