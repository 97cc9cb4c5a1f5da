"""PerturbedPolicy: K diverse candidates from a deterministic policy, gripper majority vote."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest

from physreflect_ros.policies.base import PolicyBackend
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.perturbed import PerturbationConfig, PerturbedPolicy


class Const:
    action_dim = 7
    default_horizon = 3

    def __init__(self, grip: float = 0.45) -> None:
        self.grip = grip
        self.resets = 0

    def act(
        self, state: np.ndarray, instruction: str, *, horizon: int, images: Mapping[str, np.ndarray] | None = None
    ) -> np.ndarray:
        a = np.zeros((horizon, 7), np.float32)
        a[:, 0] = 0.1
        a[:, 6] = self.grip
        return a

    def reset(self) -> None:
        self.resets += 1


def test_candidates_and_vote() -> None:
    inner = Const(grip=0.45)
    pol = PerturbedPolicy(inner, PerturbationConfig(sigma=(0.02,) * 6 + (0.01,)))
    assert isinstance(pol, PolicyBackend)
    out = pol.sample(np.zeros(4), "x", k=32, horizon=3, rng=np.random.default_rng(0))
    assert out.shape == (32, 3, 7)
    np.testing.assert_allclose(out[0, :, :6], inner.act(np.zeros(4), "x", horizon=3)[:, :6])
    assert out[1:, :, 0].std() > 0.005  # diverse continuous dims
    # nearly all noisy grippers stay below 0.5, so the vote is "open" for every candidate
    assert np.all(out[:, :, 6] == 0.0)
    pol.reset()
    assert inner.resets == 1


def test_temperature_zero_is_nominal_and_vote_flips() -> None:
    pol = PerturbedPolicy(Const(grip=0.45), PerturbationConfig(sigma=(0.02,) * 6 + (0.01,)))
    out = pol.sample(np.zeros(4), "x", k=5, horizon=3, temperature=0.0, rng=np.random.default_rng(0))
    np.testing.assert_allclose(out[:, :, 0], 0.1)
    pol2 = PerturbedPolicy(Const(grip=0.55), PerturbationConfig(sigma=(0.0,) * 6 + (0.01,)))
    assert np.all(pol2.sample(np.zeros(4), "x", k=9, horizon=3, rng=np.random.default_rng(0))[:, :, 6] == 1.0)


def test_validation() -> None:
    with pytest.raises(PolicyConfigError, match="equal lengths"):
        PerturbationConfig(sigma=(0.1,))
    with pytest.raises(PolicyConfigError, match="dims"):
        PerturbedPolicy(Const(), PerturbationConfig(sigma=(0.1,) * 3, low=(0,) * 3, high=(1,) * 3, gripper_index=None))
    with pytest.raises(PolicyInputError, match="horizon"):
        PerturbedPolicy(Const()).sample(np.zeros(4), "x", k=2, horizon=0)
