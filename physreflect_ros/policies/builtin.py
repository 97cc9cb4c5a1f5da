"""Built-in small language-conditioned stochastic policy: a Gaussian mixture over whole segments.

Architecture: hashed instruction embedding (policies.text) ++ normalized state -> MLP trunk ->
M mixture logits, M means and M diagonal stds over the flattened normalized segment (H*A values,
H fixed when the model is built). Training minimizes the segment NLL (L_policy).

Sampling at temperature T: mixture logits are divided by T (T<1 sharpens, T>1 flattens), and the
component stds are multiplied by T; T=0 returns the mean of the most likely component for every
candidate. Samples are de-normalized and clipped to the action bounds given at construction.

Horizon requests: horizon <= H truncates the predicted segment (the first steps are the ones the
model is most certain about). horizon > H extends it by `extend`:
  "repeat"  - repeat the last predicted step (for delta actions: keep moving the same way), or
  "requery" - predict the state at the end of the segment with the `dynamics` callable (e.g. the
              forward model F_theta rolled out) and sample one continuation per candidate from it;
              without a dynamics callable "requery" is refused.
Images are accepted for interface compatibility and ignored (the model sees the abstract state).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as tF
from torch import nn

from physreflect_ros.core.models import MLP
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.policies.base import check_sample_args, check_state
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.text import HashedTextEncoder

# (K,D) states and (K,H,A) segments -> (K,D) predicted states after each segment
SegmentDynamics = Callable[[np.ndarray, np.ndarray], np.ndarray]

_LOG_2PI = float(np.log(2.0 * np.pi))


@dataclass
class PolicyConfig:
    """Sizes, horizon and action bounds of the built-in mixture policy."""

    state_dim: int
    action_dim: int = 7
    horizon: int = 8
    n_components: int = 5
    hidden: tuple[int, ...] = (256, 256)
    text_dim: int = 64
    n_buckets: int = 4096
    min_std: float = 1e-3  # floor of component stds in normalized units, keeps the NLL bounded
    default_k: int = 16
    action_low: tuple[float, ...] = (-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0)
    action_high: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
    # state indices the policy does not see (their normalized value is zeroed). Used to hide features
    # that echo the previous action (tcp velocity, last gripper command): a behaviour-cloned policy
    # that sees them learns to copy its last action ("copycat") instead of reacting to the scene.
    ignored_inputs: tuple[int, ...] = ()
    # state indices (relative positions, m) that also enter as tanh(x / fine_scale): after the global
    # normalization a 1 cm alignment error is ~0.1 std, too small for the MLP to act on, so the cloned
    # policy ignored it and missed its grasps; the squashed copy resolves millimetres near zero
    fine_inputs: tuple[int, ...] = ()
    fine_scale: float = 0.02  # m

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        self.ignored_inputs = tuple(int(i) for i in self.ignored_inputs)
        self.fine_inputs = tuple(int(i) for i in self.fine_inputs)
        for name in ("ignored_inputs", "fine_inputs"):
            if any(not 0 <= i < self.state_dim for i in getattr(self, name)):
                msg = f"PolicyConfig.{name} must be in [0, {self.state_dim}), got {getattr(self, name)}"
                raise PolicyConfigError(msg)
        if not self.fine_scale > 0:
            msg = f"PolicyConfig.fine_scale must be > 0, got {self.fine_scale}"
            raise PolicyConfigError(msg)
        self.action_low = tuple(float(x) for x in self.action_low)
        self.action_high = tuple(float(x) for x in self.action_high)
        for name in ("state_dim", "action_dim", "horizon", "n_components", "text_dim", "n_buckets", "default_k"):
            v = getattr(self, name)
            if int(v) != v or v < 1:
                msg = f"PolicyConfig.{name} must be an integer >= 1, got {v!r}"
                raise PolicyConfigError(msg)
        if not self.hidden or any(h < 1 for h in self.hidden):
            msg = f"PolicyConfig.hidden must be non-empty positive sizes, got {self.hidden}"
            raise PolicyConfigError(msg)
        if not self.min_std > 0:
            msg = f"PolicyConfig.min_std must be > 0, got {self.min_std}"
            raise PolicyConfigError(msg)
        if len(self.action_low) != self.action_dim or len(self.action_high) != self.action_dim:
            msg = (
                f"action bounds must have action_dim={self.action_dim} entries, got "
                f"{len(self.action_low)} low and {len(self.action_high)} high"
            )
            raise PolicyConfigError(msg)
        if any(lo >= hi for lo, hi in zip(self.action_low, self.action_high, strict=True)):
            msg = f"action_low must be < action_high per dim, got {self.action_low} / {self.action_high}"
            raise PolicyConfigError(msg)

    def to_dict(self) -> dict[str, object]:
        """Plain-data form (lists instead of tuples)."""
        d = asdict(self)
        for k in ("hidden", "action_low", "action_high", "ignored_inputs", "fine_inputs"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> PolicyConfig:
        """Inverse of to_dict."""
        return cls(**dict(data))  # type: ignore[arg-type]


class BuiltinPolicy(nn.Module):
    """Language-conditioned Gaussian-mixture segment policy; implements PolicyBackend."""

    s_mean: torch.Tensor
    s_std: torch.Tensor
    in_mask: torch.Tensor
    a_mean: torch.Tensor
    a_std: torch.Tensor

    def __init__(
        self,
        config: PolicyConfig,
        stats: NormStats | None = None,
        *,
        dynamics: SegmentDynamics | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        c = config
        self.register_buffer("s_mean", torch.zeros(c.state_dim))
        self.register_buffer("s_std", torch.ones(c.state_dim))
        self.register_buffer("a_mean", torch.zeros(c.action_dim))
        self.register_buffer("a_std", torch.ones(c.action_dim))
        mask = torch.ones(c.state_dim)
        mask[list(c.ignored_inputs)] = 0.0
        self.register_buffer("in_mask", mask, persistent=False)  # rebuilt from the config on load
        if stats is not None:
            self.set_normalization(stats)
        self.encoder = HashedTextEncoder(c.text_dim, c.n_buckets)
        self._seg = c.horizon * c.action_dim
        self._fine = list(c.fine_inputs)
        n_in = c.state_dim + len(self._fine) + self.encoder.out_dim
        self.trunk = MLP(n_in, c.hidden[:-1] or c.hidden, c.hidden[-1])
        self.head = nn.Linear(c.hidden[-1], c.n_components * (1 + 2 * self._seg))
        with torch.no_grad():
            # small initial means/stds keep the first NLL steps stable; the logit rows keep their
            # default scale so the instruction can steer the mixture weights from the start
            self.head.weight[c.n_components :].mul_(0.1)
            self.head.bias.zero_()
        self.dynamics = dynamics
        self._low = np.asarray(c.action_low, dtype=np.float32)
        self._high = np.asarray(c.action_high, dtype=np.float32)

    # ---------------------------------------------------------------- PolicyBackend properties
    @property
    def action_dim(self) -> int:
        """Action dimension (7)."""
        return self.config.action_dim

    @property
    def default_k(self) -> int:
        """Default number of candidates."""
        return self.config.default_k

    @property
    def default_horizon(self) -> int:
        """Native segment length H."""
        return self.config.horizon

    def reset(self) -> None:
        """The policy is memoryless between calls; this only drops the instruction feature cache."""
        self.encoder._cache.clear()

    def set_normalization(self, stats: NormStats) -> None:
        """Copy state/action normalization (from the training data) into the buffers."""
        if stats.state_dim != self.config.state_dim or stats.action_dim != self.config.action_dim:
            msg = (
                f"NormStats dims (state {stats.state_dim}, action {stats.action_dim}) do not match the "
                f"policy (state {self.config.state_dim}, action {self.config.action_dim})"
            )
            raise PolicyConfigError(msg)
        self.s_mean.copy_(torch.as_tensor(stats.state_mean))
        self.s_std.copy_(torch.as_tensor(stats.state_std))
        self.a_mean.copy_(torch.as_tensor(stats.action_mean))
        self.a_std.copy_(torch.as_tensor(stats.action_std))

    # ---------------------------------------------------------------- distribution
    def distribution(
        self, states: torch.Tensor, instructions: Sequence[str]
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Mixture log-weights (B,M), means (B,M,H*A) and stds (B,M,H*A) in normalized action units."""
        if states.dim() != 2 or states.shape[1] != self.config.state_dim or len(instructions) != states.shape[0]:
            msg = (
                f"distribution expects states (B,{self.config.state_dim}) and B instructions, got "
                f"{tuple(states.shape)} and {len(instructions)}"
            )
            raise PolicyInputError(msg)
        parts = [(states - self.s_mean) / self.s_std * self.in_mask]
        if self._fine:
            parts.append(torch.tanh(states[:, self._fine] / self.config.fine_scale))
        x = torch.cat((*parts, self.encoder(instructions)), dim=-1)
        out = self.head(tF.silu(self.trunk(x)))
        m = self.config.n_components
        logits = out[:, :m]
        rest = out[:, m:].view(-1, m, 2, self._seg)
        std = tF.softplus(rest[:, :, 1] + 0.5) * 0.5 + self.config.min_std
        return torch.log_softmax(logits, dim=-1), rest[:, :, 0], std

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw actions (...,A) -> normalized units."""
        return (actions - self.a_mean) / self.a_std

    def nll(self, states: torch.Tensor, instructions: Sequence[str], segments: torch.Tensor) -> torch.Tensor:
        """Per-sample negative log-likelihood (B,) of raw expert segments (B,H,A): L_policy."""
        h, a = self.config.horizon, self.config.action_dim
        if segments.dim() != 3 or segments.shape[1:] != (h, a):
            msg = f"segments must be (B,{h},{a}), got {tuple(segments.shape)}"
            raise PolicyInputError(msg)
        log_pi, mean, std = self.distribution(states, instructions)
        target = self.normalize_actions(segments).reshape(segments.shape[0], 1, -1)
        z = (target - mean) / std
        comp_ll = -0.5 * (z.square() + _LOG_2PI).sum(-1) - torch.log(std).sum(-1)
        return -torch.logsumexp(log_pi + comp_ll, dim=-1)

    def rsample_components(
        self, states: torch.Tensor, instructions: Sequence[str], n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized raw samples (B,M,n,H,A), n per component, and mixture log-weights (B,M).

        E_{a~pi}[f(a)] = sum_m pi_m E_{a~N_m}[f(a)]: sampling every component and weighting by pi_m
        keeps the expectation differentiable in the weights as well as in means and stds.
        """
        log_pi, mean, std = self.distribution(states, instructions)
        b, m, seg = mean.shape
        eps = torch.randn((b, m, n, seg), generator=generator, dtype=mean.dtype, device=mean.device)
        a_n = mean.unsqueeze(2) + std.unsqueeze(2) * eps
        raw = a_n.view(b, m, n, self.config.horizon, self.config.action_dim) * self.a_std + self.a_mean
        return raw, log_pi

    # ---------------------------------------------------------------- sampling
    @torch.no_grad()
    def _draw(self, states: np.ndarray, instruction: str, temperature: float, gen: np.random.Generator) -> np.ndarray:
        """One segment (K,H,A) per row of states (K,D), clipped to the bounds."""
        st = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32))
        log_pi, mean, std = self.distribution(st, [instruction] * st.shape[0])
        lp, mu, sd = log_pi.numpy(), mean.numpy(), std.numpy()
        k = st.shape[0]
        if temperature == 0.0:
            comp = lp.argmax(axis=1)
            a_n = mu[np.arange(k), comp]
        else:
            logits = lp / temperature
            logits -= logits.max(axis=1, keepdims=True)
            p = np.exp(logits)
            p /= p.sum(axis=1, keepdims=True)
            # inverse-CDF draw per row keeps everything driven by the caller's rng
            comp = (gen.random((k, 1)) > np.cumsum(p, axis=1)).sum(axis=1).clip(0, p.shape[1] - 1)
            rows = np.arange(k)
            a_n = mu[rows, comp] + temperature * sd[rows, comp] * gen.standard_normal((k, mu.shape[2])).astype(
                np.float32
            )
        h, a = self.config.horizon, self.config.action_dim
        raw = a_n.reshape(k, h, a) * self.a_std.numpy() + self.a_mean.numpy()
        return np.clip(raw, self._low, self._high).astype(np.float32)

    def sample(
        self,
        state: np.ndarray,
        instruction: str,
        *,
        k: int,
        horizon: int,
        temperature: float = 1.0,
        images: Mapping[str, np.ndarray] | None = None,
        rng: np.random.Generator | None = None,
        extend: str = "repeat",
    ) -> np.ndarray:
        """K candidate segments (K,horizon,A) float32 for one state (D,) and an instruction."""
        check_sample_args(k, horizon, temperature)
        if not isinstance(instruction, str):
            msg = f"instruction must be a str, got {type(instruction).__name__}"
            raise PolicyInputError(msg)
        if extend not in ("repeat", "requery"):
            msg = f"extend must be 'repeat' or 'requery', got {extend!r}"
            raise PolicyInputError(msg)
        if extend == "requery" and horizon > self.config.horizon and self.dynamics is None:
            msg = "extend='requery' needs a dynamics callable (BuiltinPolicy(dynamics=...)), got None"
            raise PolicyInputError(msg)
        s = check_state(state, self.config.state_dim)
        dyn = self.dynamics
        gen = rng if rng is not None else np.random.default_rng()
        was_training = self.training
        self.eval()
        try:
            states = np.repeat(s[None], k, axis=0)
            seg = self._draw(states, instruction, float(temperature), gen)
            pieces = [seg]
            have = seg.shape[1]
            while have < horizon:
                if extend == "repeat":
                    pieces.append(np.repeat(pieces[-1][:, -1:], horizon - have, axis=1))
                    have = horizon
                    break
                if dyn is None:
                    msg = "extend='requery' needs a dynamics callable, got None"
                    raise PolicyInputError(msg)
                states = np.asarray(dyn(states, pieces[-1]), dtype=np.float32)
                if states.shape != (k, self.config.state_dim):
                    msg = f"dynamics returned shape {states.shape}, expected ({k}, {self.config.state_dim})"
                    raise PolicyInputError(msg)
                pieces.append(self._draw(states, instruction, float(temperature), gen))
                have += self.config.horizon
        finally:
            self.train(was_training)
        return np.concatenate(pieces, axis=1)[:, :horizon].astype(np.float32)
