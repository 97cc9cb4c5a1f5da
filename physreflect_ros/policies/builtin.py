"""Built-in small language-conditioned stochastic policy: a mixture over whole segments.

Architecture: hashed instruction embedding (policies.text) ++ normalized state -> MLP trunk ->
M mixture logits and, per component, a diagonal Gaussian over the flattened normalized segment.
The gripper (the last action dim, 0 open .. 1 closed) is either one more Gaussian dim
(gripper_head "gaussian", the default) or an open/closed Bernoulli logit per step and component
("bernoulli"). H is fixed when the model is built. Training minimizes the segment NLL (L_policy):
-log sum_m pi_m N_m(motion [, gripper]) [Bern_m(gripper)].

What the Bernoulli head does here (models/README.md, "Tried and not adopted"): it was tried when
a Gaussian-head policy opened at the expert's own shelf_insert release states with P = 0-3%, and
its commands between 0 and 1 loosened the squeeze on a held block. (Most of that P turned out to
be the training data: no segment started at the release, an episode's last step, until
Phase1Config.policy_end_padding; with it the Gaussian head opens there with P = 0.44-0.64.) The
Bernoulli head, on the unpadded data, raised base success (62.4% vs 57.6%, shelf_insert 34% vs
24%), but it learned the expert's
still hold while the gripper closes so sharply that argmin-E_feas selection kept picking segments
that start with that still step, and the arm stalled after its grasps (-R 7.6% vs 39.4%, full
14.2% vs 51.6%). Checkpoints saved before the field existed load as "gaussian".

Sampling at temperature T: mixture logits are divided by T (T<1 sharpens, T>1 flattens), the
component stds are multiplied by T, and gripper logits are divided by T; T=0 returns the mean of the
most likely component for every candidate (gripper closed where its probability is > 0.5).
Samples are de-normalized and clipped to the action bounds given at construction.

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
from typing import NamedTuple, Protocol

import numpy as np
import torch
import torch.nn.functional as tF
from torch import nn

from physreflect_ros.mlp import MLP
from physreflect_ros.policies.base import check_sample_args, check_state
from physreflect_ros.policies.errors import PolicyConfigError, PolicyInputError
from physreflect_ros.policies.text import HashedTextEncoder

# (K,D) states and (K,H,A) segments -> (K,D) predicted states after each segment
SegmentDynamics = Callable[[np.ndarray, np.ndarray], np.ndarray]

_LOG_2PI = float(np.log(2.0 * np.pi))
GRIPPER_HEADS = ("bernoulli", "gaussian")


class NormalizationStats(Protocol):
    """What the policy reads of the training data's normalization (core.normalization.NormStats).

    A protocol rather than an import: the method (core) imports the policies, so they may not import it.
    """

    @property
    def state_dim(self) -> int: ...

    @property
    def action_dim(self) -> int: ...

    @property
    def state_mean(self) -> np.ndarray: ...

    @property
    def state_std(self) -> np.ndarray: ...

    @property
    def action_mean(self) -> np.ndarray: ...

    @property
    def action_std(self) -> np.ndarray: ...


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
    # "gaussian": the gripper (last action dim) is one more Gaussian dim; "bernoulli": an open/closed
    # event per step. See the module docstring for what each does to this testbed.
    gripper_head: str = "gaussian"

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
        if self.gripper_head not in GRIPPER_HEADS:
            msg = f"PolicyConfig.gripper_head must be one of {GRIPPER_HEADS}, got {self.gripper_head!r}"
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
        if self.gripper_head == "bernoulli" and (self.action_low[-1], self.action_high[-1]) != (0.0, 1.0):
            msg = (
                "PolicyConfig.gripper_head 'bernoulli' needs the last action dim to be the gripper in [0, 1], "
                f"got bounds [{self.action_low[-1]}, {self.action_high[-1]}]"
            )
            raise PolicyConfigError(msg)

    @property
    def bernoulli_gripper(self) -> bool:
        """True when the last action dim is modelled as an open/closed event."""
        return self.gripper_head == "bernoulli"

    def to_dict(self) -> dict[str, object]:
        """Plain-data form (lists instead of tuples)."""
        d = asdict(self)
        for k in ("hidden", "action_low", "action_high", "ignored_inputs", "fine_inputs"):
            d[k] = list(d[k])
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, object]) -> PolicyConfig:
        """Inverse of to_dict; a config saved before gripper_head existed is the Gaussian head it was trained as."""
        d = dict(data)
        d.setdefault("gripper_head", "gaussian")
        return cls(**d)  # type: ignore[arg-type]


class Mixture(NamedTuple):
    """Per-row mixture parameters in normalized action units (see BuiltinPolicy.mixture)."""

    log_pi: torch.Tensor  # (B,M) mixture log-weights
    mean: torch.Tensor  # (B,M,H*Ac) Gaussian means over the continuous dims (Ac = A-1 with a Bernoulli gripper)
    std: torch.Tensor  # (B,M,H*Ac)
    grip_logit: torch.Tensor | None  # (B,M,H) logit of "closed" per step; None for the Gaussian head


class BuiltinPolicy(nn.Module):
    """Language-conditioned mixture segment policy (optionally a Bernoulli gripper); implements PolicyBackend."""

    s_mean: torch.Tensor
    s_std: torch.Tensor
    in_mask: torch.Tensor
    a_mean: torch.Tensor
    a_std: torch.Tensor

    def __init__(
        self,
        config: PolicyConfig,
        stats: NormalizationStats | None = None,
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
        # action dims the Gaussians cover: all of them, or all but the gripper (last) with a Bernoulli
        self._cont = list(range(c.action_dim - 1)) if c.bernoulli_gripper else list(range(c.action_dim))
        self._seg = c.horizon * len(self._cont)
        self._n_grip = c.horizon if c.bernoulli_gripper else 0
        self._fine = list(c.fine_inputs)
        n_in = c.state_dim + len(self._fine) + self.encoder.out_dim
        self.trunk = MLP(n_in, c.hidden[:-1] or c.hidden, c.hidden[-1])
        self.head = nn.Linear(c.hidden[-1], c.n_components * (1 + 2 * self._seg + self._n_grip))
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

    def set_normalization(self, stats: NormalizationStats) -> None:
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
        """Mixture log-weights (B,M), means and stds (B,M,H*Ac) of the Gaussian dims, normalized units."""
        mix = self.mixture(states, instructions)
        return mix.log_pi, mix.mean, mix.std

    def mixture(self, states: torch.Tensor, instructions: Sequence[str]) -> Mixture:
        """All mixture parameters of a batch: weights, Gaussians and (Bernoulli head) gripper logits."""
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
        rest = out[:, m:].view(-1, m, 2 * self._seg + self._n_grip)
        gauss = rest[:, :, : 2 * self._seg].view(-1, m, 2, self._seg)
        std = tF.softplus(gauss[:, :, 1] + 0.5) * 0.5 + self.config.min_std
        grip = rest[:, :, 2 * self._seg :] if self._n_grip else None
        return Mixture(torch.log_softmax(logits, dim=-1), gauss[:, :, 0], std, grip)

    def normalize_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """Raw actions (...,A) -> normalized units."""
        return (actions - self.a_mean) / self.a_std

    def nll(self, states: torch.Tensor, instructions: Sequence[str], segments: torch.Tensor) -> torch.Tensor:
        """Per-sample negative log-likelihood (B,) of raw expert segments (B,H,A): L_policy."""
        h, a = self.config.horizon, self.config.action_dim
        if segments.dim() != 3 or segments.shape[1:] != (h, a):
            msg = f"segments must be (B,{h},{a}), got {tuple(segments.shape)}"
            raise PolicyInputError(msg)
        mix = self.mixture(states, instructions)
        b = segments.shape[0]
        target = self.normalize_actions(segments)[..., self._cont].reshape(b, 1, -1)
        z = (target - mix.mean) / mix.std
        comp_ll = -0.5 * (z.square() + _LOG_2PI).sum(-1) - torch.log(mix.std).sum(-1)
        if mix.grip_logit is not None:
            # recorded commands are 0/1 (a soft label in between is a cross-entropy against it)
            g = segments[..., -1].clamp(0.0, 1.0).unsqueeze(1).expand_as(mix.grip_logit)
            comp_ll = comp_ll - tF.binary_cross_entropy_with_logits(mix.grip_logit, g, reduction="none").sum(-1)
        return -torch.logsumexp(mix.log_pi + comp_ll, dim=-1)

    def rsample_components(
        self, states: torch.Tensor, instructions: Sequence[str], n: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterized raw samples (B,M,n,H,A), n per component, and mixture log-weights (B,M).

        E_{a~pi}[f(a)] = sum_m pi_m E_{a~N_m}[f(a)]: sampling every component and weighting by pi_m
        keeps the expectation differentiable in the weights as well as in means and stds.
        """
        mix = self.mixture(states, instructions)
        b, m, seg = mix.mean.shape
        h = self.config.horizon
        eps = torch.randn((b, m, n, seg), generator=generator, dtype=mix.mean.dtype, device=mix.mean.device)
        a_n = mix.mean.unsqueeze(2) + mix.std.unsqueeze(2) * eps
        cont = a_n.view(b, m, n, h, len(self._cont)) * self.a_std[self._cont] + self.a_mean[self._cont]
        if mix.grip_logit is None:
            return cont, mix.log_pi
        # straight-through Bernoulli: the value is an exact 0/1 draw, the gradient that of its probability
        p = torch.sigmoid(mix.grip_logit).unsqueeze(2).expand(b, m, n, h)
        u = torch.rand((b, m, n, h), generator=generator, dtype=p.dtype, device=p.device)
        g = (u < p).to(p.dtype) + (p - p.detach())  # (p - p) first: the value stays exactly 0 or 1
        return torch.cat((cont, g.unsqueeze(-1)), dim=-1), mix.log_pi

    # ---------------------------------------------------------------- sampling
    @torch.no_grad()
    def _draw(self, states: np.ndarray, instruction: str, temperature: float, gen: np.random.Generator) -> np.ndarray:
        """One segment (K,H,A) per row of states (K,D), clipped to the bounds."""
        st = torch.from_numpy(np.ascontiguousarray(states, dtype=np.float32))
        mix = self.mixture(st, [instruction] * st.shape[0])
        lp, mu, sd = mix.log_pi.numpy(), mix.mean.numpy(), mix.std.numpy()
        k = st.shape[0]
        rows = np.arange(k)
        if temperature == 0.0:
            comp = lp.argmax(axis=1)
            a_n = mu[rows, comp]
        else:
            logits = lp / temperature
            logits -= logits.max(axis=1, keepdims=True)
            p = np.exp(logits)
            p /= p.sum(axis=1, keepdims=True)
            # inverse-CDF draw per row keeps everything driven by the caller's rng
            comp = (gen.random((k, 1)) > np.cumsum(p, axis=1)).sum(axis=1).clip(0, p.shape[1] - 1)
            a_n = mu[rows, comp] + temperature * sd[rows, comp] * gen.standard_normal((k, mu.shape[2])).astype(
                np.float32
            )
        h = self.config.horizon
        cont = a_n.reshape(k, h, len(self._cont)) * self.a_std.numpy()[self._cont] + self.a_mean.numpy()[self._cont]
        if mix.grip_logit is None:
            raw = cont
        else:
            logit = mix.grip_logit.numpy()[rows, comp]  # (K,H)
            if temperature == 0.0:
                closed = logit > 0.0
            else:
                closed = gen.random(logit.shape) < 1.0 / (1.0 + np.exp(-np.clip(logit / temperature, -60, 60)))
            raw = np.concatenate((cont, closed.astype(np.float32)[..., None]), axis=-1)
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
