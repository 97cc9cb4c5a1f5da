"""Checkpoint bundle: policy, F, G, configs, StateSpec, normalization, thresholds, variant, metrics.

The file holds only tensors and plain containers/strings/numbers, so torch.load(weights_only=True)
reads it; loading refuses a checkpoint whose state layout differs from the caller's StateSpec, and one
whose stored Phase1Config sets a retired option to a value this code can no longer train (at the value
the code now always uses, the key is dropped: core/phase1_config.py, RETIRED).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.errors import CheckpointError, ConfigError
from physreflect_ros.core.models import ForwardModel, InverseModel, ModelConfig
from physreflect_ros.core.normalization import NormStats
from physreflect_ros.core.phase1_config import drop_retired
from physreflect_ros.core.state_spec import StateSpec, StateSpecError

FORMAT = "physreflect_ros.checkpoint"
FORMAT_VERSION = 1
VARIANT_KINDS = ("full", "ct")


@dataclass
class CheckpointBundle:
    """Everything a deployment needs to rebuild the models and thresholds."""

    state_spec: StateSpec
    model_config: ModelConfig
    policy_config: Any  # policies.builtin.PolicyConfig (imported lazily to keep core importable alone)
    norm_stats: NormStats
    forward_state: dict[str, torch.Tensor]
    inverse_state: dict[str, torch.Tensor]
    policy_state: dict[str, torch.Tensor] | None = None
    tau_e: float = math.inf
    tau_delta: TauDelta | None = None
    variant: str = "full"
    config: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, Any] = field(default_factory=dict)
    energy_weights: list[float] | None = None

    def __post_init__(self) -> None:
        if self.variant not in VARIANT_KINDS:
            msg = f"checkpoint variant must be one of {VARIANT_KINDS}, got {self.variant!r}"
            raise CheckpointError(msg)

    def build_forward(self) -> ForwardModel:
        """F_theta with the stored weights, in eval mode."""
        m = ForwardModel(self.model_config, self.norm_stats)
        m.load_state_dict(self.forward_state)
        return m.eval()

    def build_inverse(self) -> InverseModel:
        """G_psi with the stored weights, in eval mode."""
        m = InverseModel(self.model_config, self.norm_stats)
        m.load_state_dict(self.inverse_state)
        return m.eval()

    def build_policy(self) -> Any:
        """The built-in policy with the stored weights (CheckpointError if none was stored)."""
        from physreflect_ros.policies.builtin import BuiltinPolicy

        if self.policy_state is None or self.policy_config is None:
            msg = "this checkpoint holds no built-in policy weights"
            raise CheckpointError(msg)
        p = BuiltinPolicy(self.policy_config, self.norm_stats)
        p.load_state_dict(self.policy_state)
        return p.eval()

    def build_scorer(self, **kwargs: Any) -> Any:
        """FeasibilityScorer over the stored F and G with the stored W_a."""
        from physreflect_ros.core.energy import FeasibilityScorer

        return FeasibilityScorer(self.build_forward(), self.build_inverse(), self.energy_weights, **kwargs)


def _plain(x: Any, where: str) -> Any:
    """Check that x is made only of what weights_only unpickling accepts."""
    if x is None or isinstance(x, (bool, int, float, str, torch.Tensor)):
        return x
    if isinstance(x, (list, tuple)):
        return [_plain(v, where) for v in x]
    if isinstance(x, Mapping):
        return {str(k): _plain(v, where) for k, v in x.items()}
    msg = f"checkpoint field {where} holds a {type(x).__name__}; only tensors and plain data are stored"
    raise CheckpointError(msg)


def save_checkpoint(path: str | Path, bundle: CheckpointBundle) -> Path:
    """Write the bundle atomically to path."""
    p = Path(path)
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "state_spec": bundle.state_spec.to_dict(),
        "state_digest": bundle.state_spec.digest,
        "model_config": bundle.model_config.to_dict(),
        "policy_config": None if bundle.policy_config is None else bundle.policy_config.to_dict(),
        "norm_stats": bundle.norm_stats.to_dict(),
        "forward_state": dict(bundle.forward_state),
        "inverse_state": dict(bundle.inverse_state),
        "policy_state": None if bundle.policy_state is None else dict(bundle.policy_state),
        "tau_e": float(bundle.tau_e),
        "tau_delta": None if bundle.tau_delta is None else bundle.tau_delta.to_dict(),
        "variant": bundle.variant,
        "config": _plain(bundle.config, "config"),
        "metrics": _plain(bundle.metrics, "metrics"),
        "energy_weights": None if bundle.energy_weights is None else [float(w) for w in bundle.energy_weights],
    }
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    tmp.replace(p)
    return p


def load_checkpoint(
    path: str | Path, expected_spec: StateSpec | None = None, *, expected_variant: str | None = None
) -> CheckpointBundle:
    """Read a bundle; CheckpointError for a different state layout or variant, or a retired option's other value."""
    from physreflect_ros.policies.builtin import PolicyConfig

    p = Path(path)
    if not p.is_file():
        msg = f"checkpoint {p} does not exist"
        raise CheckpointError(msg)
    try:
        data = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as exc:  # torch raises several unrelated types for corrupt files
        msg = f"checkpoint {p} could not be read with weights_only=True: {exc}"
        raise CheckpointError(msg) from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        msg = f"{p} is not a {FORMAT} file (format={got})"
        raise CheckpointError(msg)
    if int(data.get("format_version", -1)) != FORMAT_VERSION:
        msg = f"{p}: expected format_version {FORMAT_VERSION}, got {data.get('format_version')}"
        raise CheckpointError(msg)
    spec = StateSpec.from_dict(data["state_spec"])
    if expected_spec is not None:
        try:
            expected_spec.check_same(spec, what=f"checkpoint {p.name} state")
        except StateSpecError as exc:
            msg = f"refusing {p}: {exc}"
            raise CheckpointError(msg) from exc
    if expected_variant is not None and data["variant"] != expected_variant:
        msg = f"refusing {p}: expected a '{expected_variant}' checkpoint, got '{data['variant']}'"
        raise CheckpointError(msg)
    try:
        config = drop_retired(data["config"], f"refusing {p}")
    except ConfigError as exc:
        raise CheckpointError(str(exc)) from exc
    return CheckpointBundle(
        state_spec=spec,
        model_config=ModelConfig.from_dict(data["model_config"]),
        policy_config=None if data["policy_config"] is None else PolicyConfig.from_dict(data["policy_config"]),
        norm_stats=NormStats.from_dict(data["norm_stats"]),
        forward_state=data["forward_state"],
        inverse_state=data["inverse_state"],
        policy_state=data["policy_state"],
        tau_e=float(data["tau_e"]),
        tau_delta=None if data["tau_delta"] is None else TauDelta.from_dict(data["tau_delta"]),
        variant=str(data["variant"]),
        config=config,
        metrics=dict(data["metrics"]),
        energy_weights=data["energy_weights"],
    )
