"""make_backend(name, params): the policy_sampler's one entry point to the server backends.

Greedy servers (openvla, openvla_oft, http with returns action/chunk) are DeterministicPolicies
and are wrapped in PerturbedPolicy for the K candidates, with noise std perturb_sigma_m (m) on
dx,dy,dz, perturb_sigma_rad (rad) on the rotations, perturb_sigma_gripper before the vote, all
times the sampling temperature, and candidates clipped to the arm driver's command bounds. An http
server that samples K itself (returns candidates) is used as it is.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from physreflect_ros.policies.base import ACTION_DIM, PolicyBackend
from physreflect_ros.policies.errors import PolicyConfigError
from physreflect_ros.policies.perturbed import PerturbationConfig, PerturbedPolicy
from physreflect_ros.policies.remote.actions import COMMAND_HIGH, COMMAND_LOW, ActionMapping, check_finite
from physreflect_ros.policies.remote.config import BACKENDS, RemoteConfig
from physreflect_ros.policies.remote.errors import PolicyServerError, ReplyError
from physreflect_ros.policies.remote.generic import GenericChunkPolicy, GenericSamplingPolicy, HttpMapping
from physreflect_ros.policies.remote.http import ClientConfig, HttpJsonClient
from physreflect_ros.policies.remote.openvla import OpenVLAPolicy
from physreflect_ros.policies.remote.openvla_oft import OpenVLAOFTPolicy
from physreflect_ros.policies.remote.server import ServerPolicy
from physreflect_ros.state_spec import STATE_SPEC, StateSpec


class RemotePolicy:
    """A PolicyBackend over a policy server, with what the node needs: image keys, health, latency."""

    def __init__(self, name: str, policy: PolicyBackend, server: ServerPolicy) -> None:
        self.name = name
        self.policy = policy
        self.server = server
        self.client: HttpJsonClient = server.client

    @property
    def image_keys(self) -> tuple[str, ...]:
        """Camera names the server needs in `images` ('overhead', 'wrist')."""
        return tuple(self.server.image_keys)

    @property
    def image_size(self) -> int:
        """Side of the square images sent (px)."""
        return self.server.image_size

    @property
    def action_dim(self) -> int:
        """7."""
        return ACTION_DIM

    @property
    def default_k(self) -> int:
        """Default number of candidates."""
        return int(self.policy.default_k)

    @property
    def default_horizon(self) -> int:
        """Default horizon."""
        return int(self.policy.default_horizon)

    def reset(self) -> None:
        """New episode: forget the cached reply."""
        self.policy.reset()

    def sample(self, state: np.ndarray, instruction: str, *, k: int, horizon: int, temperature: float = 1.0,
               images: Mapping[str, np.ndarray] | None = None, rng: np.random.Generator | None = None) -> np.ndarray:
        """K candidates (K,H,7) float32 within the command bounds; PolicyServerError when the server fails."""
        out = np.asarray(self.policy.sample(state, instruction, k=k, horizon=horizon, temperature=temperature,
                                            images=images, rng=rng), dtype=np.float32)
        # defence in depth: whatever path produced them, nothing malformed leaves this object
        if out.shape != (k, horizon, ACTION_DIM):
            msg = f"policy server {self.client.url}: candidates of shape {out.shape}, expected ({k}, {horizon}, 7)"
            raise PolicyServerError(msg, url=self.client.url, kind="shape")
        try:
            check_finite(out, "candidates")
        except ReplyError as exc:
            raise PolicyServerError(f"policy server {self.client.url}: {exc}", url=self.client.url,
                                    kind="nan") from None
        return np.clip(out, COMMAND_LOW, COMMAND_HIGH)

    def health(self) -> dict[str, Any]:
        """The client's counters and breaker state, plus the backend name and clipped values."""
        return {"backend": self.name, **self.client.health(), "clipped_values": self.server.clipped}


def _spec(spec: StateSpec | None) -> StateSpec:
    return spec if spec is not None else STATE_SPEC


def make_backend(name: str, params: Mapping[str, Any], *, spec: StateSpec | None = None) -> RemotePolicy | None:
    """The backend named by the policy_backend parameter; None for 'builtin' (the checkpoint's policy)."""
    if name not in BACKENDS:
        msg = f"policy_backend must be one of {list(BACKENDS)}, got {name!r}"
        raise PolicyConfigError(msg)
    if name == "builtin":
        return None
    cfg = RemoteConfig.from_params(params)
    client = HttpJsonClient(ClientConfig(
        url=cfg.policy_url, timeout_s=cfg.policy_timeout_s, retries=cfg.policy_retries, backoff_s=cfg.policy_backoff_s,
        breaker_failures=cfg.breaker_failures, breaker_cooldown_s=cfg.breaker_cooldown_s,
    ))
    mapping = ActionMapping(cfg.action_scale_pos, cfg.action_scale_rot, cfg.gripper_convention)
    common: dict[str, Any] = {"mapping": mapping, "horizon": cfg.horizon, "image_size": cfg.image_size,
                              "segment_fill": cfg.segment_fill}
    server: ServerPolicy
    if name == "openvla":
        server = OpenVLAPolicy(client, unnorm_key=cfg.unnorm_key, **common)
    elif name == "openvla_oft":
        blocks = [b for b in cfg.proprio_blocks.split(",") if b.strip()]
        server = OpenVLAOFTPolicy(client, spec=_spec(spec), proprio_blocks=blocks, wrist_source=cfg.oft_wrist_source,
                                  **common)
    else:
        http = HttpMapping(cfg.http_request_template, cfg.http_response_path, cfg.http_encoding, cfg.http_returns)
        common["path"] = cfg.http_path
        if http.returns == "candidates":
            sampler = GenericSamplingPolicy(client, http=http, default_k=cfg.k, **common)
            return RemotePolicy(name, sampler, sampler)
        server = GenericChunkPolicy(client, http=http, **common)
    s_pos, s_rot = cfg.perturb_sigma_m, cfg.perturb_sigma_rad
    perturb = PerturbationConfig(
        sigma=(s_pos, s_pos, s_pos, s_rot, s_rot, s_rot, cfg.perturb_sigma_gripper),
        low=tuple(COMMAND_LOW.tolist()), high=tuple(COMMAND_HIGH.tolist()), gripper_index=6, default_k=cfg.k,
    )
    return RemotePolicy(name, PerturbedPolicy(server, perturb), server)
