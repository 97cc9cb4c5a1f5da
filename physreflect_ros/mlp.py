"""The MLP block of F_theta, G_psi (core.models) and the built-in policy's trunk (policies.builtin).

On the floor below every folder (docs/layout.md): the policies, which the method imports, use it too.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class MLP(nn.Module):
    """Linear -> [LayerNorm] -> SiLU blocks followed by a linear output layer."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int, *, layer_norm: bool = True) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        prev = in_dim
        for h in hidden:
            layers.append(nn.Linear(prev, h))
            if layer_norm:
                layers.append(nn.LayerNorm(h))
            layers.append(nn.SiLU())
            prev = h
        layers.append(nn.Linear(prev, out_dim))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Apply the network."""
        return self.net(x)
