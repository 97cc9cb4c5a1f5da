"""Short-horizon consistency energy (paper eqs. 2-5), batched over K candidate segments.

Rollout (eq. 2):   s_hat_{t+h+1} = F(s_hat_{t+h}, a_{t+h}),  s_hat_t = s_t,  h = 0..H-1
Inverse (eq. 3):   a_hat_{t+h}   = G(s_hat_{t+h}, s_hat_{t+h+1})
Discrepancy (4):   delta_{t+h}   = a_{t+h} - a_hat_{t+h}
Energy (5):        E_feas        = sum_h ||delta_{t+h}||^2_{W_a} = sum_h sum_j W_a[j] * delta_{t+h,j}^2

delta is measured in *normalized action units* ((a - a_mean) / a_std, the statistics stored in G):
meters, radians and the [0,1] gripper then weigh in comparably and W_a (diagonal, default all ones)
only expresses preference, not unit conversion. The forward rollout runs H sequential steps, each one
batched over the K candidates; the inverse reconstruction is then a single batched pass over all K*H
predicted transitions.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch
import torch.nn.functional as tF
from torch import nn

from physreflect_ros.core.errors import ConfigError, ShapeError


class ForwardOperator(Protocol):
    """F_theta in raw units: (s (...,D), a (...,A)) -> s_hat' (...,D)."""

    def __call__(self, s: torch.Tensor, a: torch.Tensor) -> torch.Tensor: ...


class InverseOperator(Protocol):
    """G_psi with the normalized-action interface the energy needs."""

    def normalized_action(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor: ...

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor: ...


@dataclass
class EnergyResult:
    """Energies and rollout of K scored candidates (numpy, float32)."""

    energies: np.ndarray  # (K,) E_feas per candidate
    predicted_states: np.ndarray  # (K,H,D) s_hat_{t+1..t+H}; [:, 0] is s_hat_{t+1}
    residuals: np.ndarray  # (K,H,A) delta_{t+h} in normalized action units
    step_energies: np.ndarray  # (K,H) ||delta_{t+h}||^2_{W_a}

    @property
    def best(self) -> int:
        """Index of the lowest-energy candidate."""
        return int(np.argmin(self.energies))


def energy_weights(action_dim: int, weights: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """Validated diagonal W_a (defaults to all ones)."""
    if weights is None:
        return np.ones(action_dim, dtype=np.float32)
    w = np.asarray(weights, dtype=np.float32).reshape(-1)
    if w.shape[0] != action_dim:
        msg = f"W_a must have {action_dim} entries (one per action dim), got {w.shape[0]}"
        raise ConfigError(msg)
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        msg = f"W_a must be finite and >= 0 (W_a is PSD diagonal), got {w.tolist()}"
        raise ConfigError(msg)
    return w


def rollout_energy(
    forward_model: ForwardOperator,
    inverse_model: InverseOperator,
    state: torch.Tensor,
    actions: torch.Tensor,
    weights: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Differentiable reference: returns (energies (B,), predicted states (B,H,D), residuals (B,H,A))."""
    if actions.dim() != 3:
        msg = f"actions must be (B,H,A), got shape {tuple(actions.shape)}"
        raise ShapeError(msg)
    b, h, a_dim = actions.shape
    if state.dim() == 1:
        state = state.unsqueeze(0).expand(b, -1)
    if state.dim() != 2 or state.shape[0] != b:
        msg = f"state must be (D,) or (B={b},D), got shape {tuple(state.shape)}"
        raise ShapeError(msg)
    s = state
    preds = []
    for step in range(h):
        s = forward_model(s, actions[:, step])
        preds.append(s)
    pred = torch.stack(preds, dim=1)  # (B,H,D)
    prev = torch.cat((state.unsqueeze(1), pred[:, :-1]), dim=1)
    a_hat_n = inverse_model.normalized_action(prev, pred)
    resid = inverse_model.normalize_action(actions) - a_hat_n
    w = torch.ones(a_dim, dtype=actions.dtype, device=actions.device) if weights is None else weights
    energies = (resid.square() * w).sum(dim=(1, 2))
    return energies, pred, resid


@dataclass
class _Dense:
    weight_t: torch.Tensor  # (in, out), pre-transposed for addmm
    bias: torch.Tensor
    ln_weight: torch.Tensor | None
    ln_bias: torch.Tensor | None
    ln_eps: float
    weight_bf16: torch.Tensor | None = None


def _split_mlp(mlp: nn.Module | None) -> list[tuple[nn.Linear, nn.LayerNorm | None]] | None:
    """(Linear, LayerNorm|None) pairs of an MLP made of Linear/LayerNorm/SiLU, or None if it is not one."""
    net = getattr(mlp, "net", None)
    if not isinstance(net, nn.Sequential):
        return None
    pairs: list[tuple[nn.Linear, nn.LayerNorm | None]] = []
    for m in net:
        if isinstance(m, nn.Linear):
            pairs.append((m, None))
        elif isinstance(m, nn.LayerNorm) and pairs and pairs[-1][1] is None:
            pairs[-1] = (pairs[-1][0], m)
        elif not isinstance(m, nn.SiLU):
            return None
    return pairs if len(pairs) >= 2 else None


def _dense(lin_w: torch.Tensor, lin_b: torch.Tensor, ln: nn.LayerNorm | None) -> _Dense:
    w_t = lin_w.detach().t().contiguous()
    return _Dense(
        w_t,
        lin_b.detach().clone(),
        None if ln is None else ln.weight.detach().clone(),
        None if ln is None else ln.bias.detach().clone(),
        1e-5 if ln is None else float(ln.eps),
        w_t.to(torch.bfloat16),
    )


def _hidden(x: torch.Tensor, layers: Sequence[_Dense], bf16: bool = False) -> torch.Tensor:
    """Apply LN+SiLU to an already affine-transformed x (its buffer is reused), then the remaining hidden layers."""
    first = layers[0]
    if first.ln_weight is not None:
        x = tF.layer_norm(x, (x.shape[-1],), first.ln_weight, first.ln_bias, first.ln_eps)
    x = tF.silu(x, inplace=True)  # in place: the callers pass a fresh intermediate, one allocation less
    for layer in layers[1:]:
        if bf16 and layer.weight_bf16 is not None:
            # hidden x hidden GEMM on bfloat16 tiles (AMX/AVX512-BF16), accumulated and re-normalized in fp32
            x = torch.mm(x.to(torch.bfloat16), layer.weight_bf16).float().add_(layer.bias)
        else:
            x = torch.addmm(layer.bias, x, layer.weight_t)
        if layer.ln_weight is not None:
            x = tF.layer_norm(x, (x.shape[-1],), layer.ln_weight, layer.ln_bias, layer.ln_eps)
        x = tF.silu(x, inplace=True)
    return x


class FeasibilityScorer:
    """Scores K candidate segments from one state with E_feas; numpy in, EnergyResult out.

    The fast path folds the stored normalizers into the first and last linear layers and runs the
    MLPs as plain addmm/layer_norm/silu calls; call refresh() after the models' weights change.
    bf16_hidden=True runs the hidden-to-hidden GEMMs in bfloat16 (about 2-7x faster on CPUs with
    AMX/AVX512-BF16, energies then agree with fp32 to ~1e-2 relative); it is off by default.
    """

    def __init__(
        self,
        forward_model: Any,
        inverse_model: Any,
        weights: Sequence[float] | np.ndarray | None = None,
        *,
        fast: bool = True,
        bf16_hidden: bool = False,
    ) -> None:
        # typed Any: the fast path reads the normalizer buffers and .mlp of ForwardModel/InverseModel
        self.forward_model: Any = forward_model
        self.inverse_model: Any = inverse_model
        a_dim = int(self.inverse_model.a_mean.shape[0])
        self.state_dim = int(self.forward_model.s_mean.shape[0])
        self.action_dim = a_dim
        self.weights = torch.as_tensor(energy_weights(a_dim, weights))
        self._want_fast = fast
        self._bf16 = bool(bf16_hidden)
        self.fast = False
        self.refresh()

    def refresh(self) -> None:
        """Re-extract the folded weights of the fast path from the current models."""
        f_layers = _split_mlp(getattr(self.forward_model, "mlp", None))
        g_layers = _split_mlp(getattr(self.inverse_model, "mlp", None))
        self.fast = bool(self._want_fast and f_layers and g_layers)
        if not self.fast or f_layers is None or g_layers is None:
            return
        fm, gm, d = self.forward_model, self.inverse_model, self.state_dim
        with torch.no_grad():
            # F first layer: W [(s - sm)/ss ; (a - am)/as] + b  ==  s Ws' + a Wa' + b'
            lin, ln = f_layers[0]
            w_s = lin.weight[:, :d] / fm.s_std
            w_a = lin.weight[:, d:] / fm.a_std
            b = lin.bias - w_s @ fm.s_mean - w_a @ fm.a_mean
            self._f_ws = _dense(w_s, b, ln)
            self._f_wa_t = w_a.t().contiguous()
            self._f_hidden = [self._f_ws] + [_dense(lw.weight, lw.bias, lln) for lw, lln in f_layers[1:-1]]
            # F last layer also de-normalizes the residual: s' = s + (W h + b) * ds + dm
            last, _ = f_layers[-1]
            self._f_out = _dense(last.weight * fm.d_std[:, None], last.bias * fm.d_std + fm.d_mean, None)
            # G first layer: W [(s - sm)/ss ; (s' - s - dm)/ds] + b  ==  s (Ws'-Wd') + s' Wd' + b'
            lin, ln = g_layers[0]
            g_s = lin.weight[:, :d] / gm.s_std
            g_d = lin.weight[:, d:] / gm.d_std
            gb = lin.bias - g_s @ gm.s_mean - g_d @ gm.d_mean
            self._g_prev = _dense(g_s - g_d, gb, ln)
            self._g_next_t = g_d.t().contiguous()
            self._g_hidden = [self._g_prev] + [_dense(lw.weight, lw.bias, lln) for lw, lln in g_layers[1:-1]]
            last, _ = g_layers[-1]
            # G's last layer is narrow (A = 7 outputs): MKL's (H*K, h) x (h, 7) GEMM runs at a tenth of
            # its usual rate here, (7, h) x (h, H*K) on the untransposed weight about 4x faster
            self._g_out_w = last.weight.detach().clone().contiguous()
            self._g_out_b = last.bias.detach().clone()
            self._a_mean = gm.a_mean.detach().clone()
            self._a_inv_std = (1.0 / gm.a_std).detach().clone()

    def _check(self, state: np.ndarray, actions: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        a = np.asarray(actions, dtype=np.float32)
        if a.ndim != 3 or a.shape[2] != self.action_dim or a.shape[0] < 1 or a.shape[1] < 1:
            msg = f"candidates must be (K,H,{self.action_dim}) with K,H >= 1, got shape {a.shape}"
            raise ShapeError(msg)
        s = np.asarray(state, dtype=np.float32)
        if s.shape not in ((self.state_dim,), (a.shape[0], self.state_dim)):
            msg = f"state must be ({self.state_dim},) or ({a.shape[0]},{self.state_dim}), got shape {s.shape}"
            raise ShapeError(msg)
        if not (np.all(np.isfinite(s)) and np.all(np.isfinite(a))):
            msg = "state and candidates must be finite, got NaN/inf"
            raise ShapeError(msg)
        st = torch.from_numpy(np.ascontiguousarray(s))
        if st.dim() == 1:
            st = st.unsqueeze(0).expand(a.shape[0], -1).contiguous()
        return st, torch.from_numpy(np.ascontiguousarray(a))

    def score(self, state: np.ndarray, candidates: np.ndarray) -> EnergyResult:
        """E_feas of candidates (K,H,A) from state (D,) (or per-candidate states (K,D))."""
        s0, acts = self._check(state, candidates)
        with torch.inference_mode():
            if self.fast:
                energies, step_e, pred, resid = self._score_fast(s0, acts)
            else:
                energies, pred, resid = rollout_energy(
                    self.forward_model,
                    self.inverse_model,
                    s0,
                    acts,
                    self.weights,
                )
                step_e = (resid.square() * self.weights).sum(-1)
        return EnergyResult(energies.numpy(), pred.numpy(), resid.numpy(), step_e.numpy())

    def _score_fast(
        self, s0: torch.Tensor, acts: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        k, h, a_dim = acts.shape
        d = self.state_dim
        acts_hk = acts.transpose(0, 1).reshape(h * k, a_dim)  # step-major: each step's K rows contiguous
        # every action's contribution to F's first layer (plus its folded bias) in one (H*K,A)x(A,h1) matmul
        a_proj = torch.addmm(self._f_ws.bias, acts_hk, self._f_wa_t).view(h, k, -1)
        states = torch.empty(h + 1, k, d)
        states[0] = s0
        ws_t, out = self._f_ws.weight_t, self._f_out
        for step in range(h):
            s = states[step]
            hid = _hidden(torch.addmm(a_proj[step], s, ws_t), self._f_hidden, self._bf16)
            nxt = states[step + 1]
            torch.addmm(out.bias, hid, out.weight_t, out=nxt)
            nxt.add_(s)
        flat = states.view((h + 1) * k, d)
        # G's first layer for prev=s_hat_{t+h} (rows 0..HK-1) and next=s_hat_{t+h+1} (rows K..): two
        # GEMMs into one buffer, a quarter faster than one over all H+1 states and adding its halves
        z = torch.addmm(self._g_prev.bias, flat[: h * k], self._g_prev.weight_t)
        z.addmm_(flat[k:], self._g_next_t)
        hid = _hidden(z, self._g_hidden, self._bf16)
        a_hat_n = torch.mm(self._g_out_w, hid.t()).t().add_(self._g_out_b)
        resid = (acts_hk - self._a_mean).mul_(self._a_inv_std).sub_(a_hat_n)
        step_e = (resid.square() @ self.weights).view(h, k)
        energies = step_e.sum(0)
        pred = states[1:].transpose(0, 1)
        return energies, step_e.t(), pred.contiguous(), resid.view(h, k, a_dim).transpose(0, 1).contiguous()
