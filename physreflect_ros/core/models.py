"""Bidirectional consistency models (paper eq. 1): forward F_theta(s,a)->s' and inverse G_psi(s,s')->a.

Both work in normalized units internally and expose raw-unit interfaces; the normalizers are
registered buffers so they travel with the state_dict and with checkpoints. feasibility_losses gives
their training terms (L_dyn, L_inv, L_cyc), which Phase I, the evaluation and the refit share.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from physreflect_ros.core.errors import ConfigError, ShapeError
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.mlp import MLP


@dataclass
class ModelConfig:
    """Sizes of F_theta and G_psi."""

    state_dim: int
    action_dim: int = 7
    hidden: tuple[int, ...] = (256, 256)
    layer_norm: bool = True

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if self.state_dim < 1:
            msg = f"ModelConfig.state_dim must be >= 1, got {self.state_dim}"
            raise ConfigError(msg)
        if self.action_dim < 1:
            msg = f"ModelConfig.action_dim must be >= 1, got {self.action_dim}"
            raise ConfigError(msg)
        if not self.hidden or any(h < 1 for h in self.hidden):
            msg = f"ModelConfig.hidden must be a non-empty list of positive sizes, got {self.hidden}"
            raise ConfigError(msg)

    def to_dict(self) -> dict[str, object]:
        """Plain-data form."""
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> ModelConfig:
        """Inverse of to_dict."""
        return cls(**dict(data))  # type: ignore[arg-type]


def _norm_arrays(stats: NormStats) -> tuple[tuple[str, np.ndarray], ...]:
    return (
        ("s_mean", stats.state_mean),
        ("s_std", stats.state_std),
        ("a_mean", stats.action_mean),
        ("a_std", stats.action_std),
        ("d_mean", stats.delta_mean),
        ("d_std", stats.delta_std),
    )


def _register_norm(module: nn.Module, stats: NormStats) -> None:
    for name, arr in _norm_arrays(stats):
        module.register_buffer(name, torch.as_tensor(arr, dtype=torch.float32).clone())


def _set_norm(module: nn.Module, stats: NormStats) -> None:
    for name, arr in _norm_arrays(stats):
        buf = getattr(module, name)
        new = torch.as_tensor(arr, dtype=torch.float32)
        if new.shape != buf.shape:
            msg = f"normalizer {name}: expected shape {tuple(buf.shape)}, got {tuple(new.shape)}"
            raise ShapeError(msg)
        buf.copy_(new)


def _check_dims(cfg: ModelConfig, stats: NormStats | None) -> NormStats:
    if stats is None:
        return NormStats.identity(cfg.state_dim, cfg.action_dim)
    if stats.state_dim != cfg.state_dim or stats.action_dim != cfg.action_dim:
        msg = (
            f"NormStats dims (state {stats.state_dim}, action {stats.action_dim}) do not match "
            f"ModelConfig (state {cfg.state_dim}, action {cfg.action_dim})"
        )
        raise ShapeError(msg)
    return stats


class NormalizedModule(nn.Module):
    """A model that carries its state/action/delta normalizers as buffers (saved with its weights)."""

    s_mean: torch.Tensor
    s_std: torch.Tensor
    a_mean: torch.Tensor
    a_std: torch.Tensor
    d_mean: torch.Tensor
    d_std: torch.Tensor

    def __init__(self, config: ModelConfig, stats: NormStats | None = None) -> None:
        super().__init__()
        self.config = config
        _register_norm(self, _check_dims(config, stats))

    def set_normalization(self, stats: NormStats) -> None:
        """Replace the stored normalizers (before training)."""
        _set_norm(self, _check_dims(self.config, stats))


class ForwardModel(NormalizedModule):
    """F_theta: predicts the normalized residual (s' - s - d_mean) / d_std from normalized (s, a)."""

    def __init__(self, config: ModelConfig, stats: NormStats | None = None) -> None:
        super().__init__(config, stats)
        self.mlp = MLP(
            config.state_dim + config.action_dim, config.hidden, config.state_dim, layer_norm=config.layer_norm
        )

    def normalized_delta(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Predicted normalized residual delta for raw-unit s (...,D) and a (...,A)."""
        x = torch.cat(((s - self.s_mean) / self.s_std, (a - self.a_mean) / self.a_std), dim=-1)
        return self.mlp(x)

    def forward(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """Predicted next state s_hat_{t+1} in raw units."""
        return s + self.normalized_delta(s, a) * self.d_std + self.d_mean

    def target_delta(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """The normalized residual the network is trained to predict."""
        return (s_next - s - self.d_mean) / self.d_std


class InverseModel(NormalizedModule):
    """G_psi: reconstructs the normalized action from normalized s and normalized delta (s' - s)."""

    def __init__(self, config: ModelConfig, stats: NormStats | None = None) -> None:
        super().__init__(config, stats)
        # the transition is fed as (s, s'-s): the delta carries the action's effect at a scale the
        # network sees directly, instead of a small difference of two large normalized states
        self.mlp = MLP(2 * config.state_dim, config.hidden, config.action_dim, layer_norm=config.layer_norm)

    def normalized_action(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """Reconstructed action in normalized units for raw-unit s, s' (...,D)."""
        x = torch.cat(((s - self.s_mean) / self.s_std, (s_next - s - self.d_mean) / self.d_std), dim=-1)
        return self.mlp(x)

    def forward(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        """Reconstructed action a_hat_t in raw units."""
        return self.normalized_action(s, s_next) * self.a_std + self.a_mean

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        """Raw action -> normalized units (those of the energy)."""
        return (a - self.a_mean) / self.a_std


def feasibility_losses(
    forward_model: Any, inverse_model: Any, s: torch.Tensor, a: torch.Tensor, s_next: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(L_dyn, L_inv, L_cyc) in normalized units for a batch of transitions."""
    l_dyn = (forward_model.normalized_delta(s, a) - forward_model.target_delta(s, s_next)).square().mean()
    a_n = inverse_model.normalize_action(a)
    l_inv = (inverse_model.normalized_action(s, s_next) - a_n).square().mean()
    l_cyc = (inverse_model.normalized_action(s, forward_model(s, a)) - a_n).square().mean()
    return l_dyn, l_inv, l_cyc
