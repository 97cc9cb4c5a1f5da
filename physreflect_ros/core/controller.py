"""One decision step of Algorithm 2, split into the pieces the nodes own, for in-process and graph runs.

  sample_request(step, attempt)  policy_sampler: instruction l (+) g, K, H, temperature and the seed
                                 of this attempt (a pure function of episode seed, step, attempt)
  sample(state, request)         policy_sampler: K candidates
  new_selector() / score(...)    feasibility_scorer: energies and the Selector's decision
  reflect(...)                   reflector: delta_t vs tau_delta, guidance g when exceeded
  after_step(...)                policy_sampler: the guidance in force for the next step

`Controller.decide` and `Controller.reflect` run them back to back for the in-process runner; the
nodes call the same methods on messages. Torch runs on one thread in both, so the same seed gives
the same transitions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from physreflect_ros.core.calibration import TauDelta
from physreflect_ros.core.energy import EnergyResult
from physreflect_ros.core.errors import ConfigError
from physreflect_ros.core.guidance import GuidanceState, augment
from physreflect_ros.core.reflection import Discrepancy, Reflection, Reflector, RuleReflector, discrepancy
from physreflect_ros.core.selection import Fallback, Rule, SelectionResult, Selector, VariantConfig, variant_config
from physreflect_ros.core.state_spec import StateSpec


@dataclass
class ExecutionConfig:
    """Execution-time knobs of Algorithm 2 (defaults match params/*.yaml)."""

    variant: str = "full"
    k: int = 16  # candidates per attempt
    horizon: int = 8  # H, actions per candidate segment
    execute_steps: int = 1  # actions executed per decision (receding horizon)
    temperature: float = 1.0
    max_resamples: int = 2
    # the policy's own first candidate when nothing passes: argmin E over every attempt (relax)
    # picked the smallest motion, the hesitation this policy already has (models/README.md)
    fallback: str = "policy"
    max_k: int = 128  # cap when guidance raises K
    tau_e_scale: float = 1.0  # multiply the checkpoint's tau_E (1.0 = as calibrated)
    # which feasible candidate: first_feasible keeps the policy's order (the filter only removes what
    # E rejects), argmin is Algorithm 2's; on this policy's candidates E does not rank outcomes
    selection: str = "first_feasible"

    def __post_init__(self) -> None:
        self.variant_cfg: VariantConfig = variant_config(self.variant)
        checks = {
            "k": 1 <= self.k <= 1024, "horizon": 1 <= self.horizon <= 64,
            "execute_steps": 1 <= self.execute_steps <= self.horizon,
            "temperature": 0 < self.temperature <= 10, "max_resamples": 0 <= self.max_resamples <= 20,
            "max_k": self.max_k >= 1, "tau_e_scale": self.tau_e_scale > 0,
        }
        for name, ok in checks.items():
            if not ok:
                msg = f"ExecutionConfig.{name} is out of range: {getattr(self, name)!r}"
                raise ConfigError(msg)
        Fallback(self.fallback)
        if self.selection not in [r.value for r in Rule]:
            msg = f"ExecutionConfig.selection must be one of {[r.value for r in Rule]}, got {self.selection!r}"
            raise ConfigError(msg)


@dataclass(frozen=True)
class SampleRequest:
    """What policy_sampler draws for one attempt (all of it goes into the CandidateSet message)."""

    step: int
    attempt: int
    k: int
    horizon: int
    temperature: float
    instruction: str  # l (+) g
    guidance_token: str
    seed: int


def sample_seed(episode_seed: int, step: int, attempt: int) -> int:
    """Seed of one sampling attempt: the same in every process for the same (episode, step, attempt)."""
    return int(np.random.SeedSequence([int(episode_seed) & 0xFFFFFFFF, int(step), int(attempt)]).generate_state(1)[0])


@dataclass
class Decision:
    """The selected segment with every attempt that led to it."""

    selection: SelectionResult
    requests: list[SampleRequest]
    candidates: list[np.ndarray]
    energies: list[EnergyResult | None]

    @property
    def predicted_after(self) -> np.ndarray | None:
        """(H,D) predicted states of the executed segment."""
        return self.selection.predicted_states


class Controller:
    """Policy + feasibility backbone + reflector, stepping through Algorithm 2."""

    def __init__(
        self,
        policy: Any,
        scorer: Any | None,
        config: ExecutionConfig,
        *,
        spec: StateSpec,
        tau_e: float = math.inf,
        tau_delta: TauDelta | None = None,
        reflector: Reflector | None = None,
    ) -> None:
        self.policy = policy
        self.scorer = scorer
        self.config = config
        self.spec = spec
        self.variant = config.variant_cfg
        self.tau_e = float(tau_e) * config.tau_e_scale
        self.tau_delta = tau_delta
        if self.variant.reflection and tau_delta is None:
            msg = f"variant {config.variant} reflects, so it needs tau_delta (calibrated with the checkpoint)"
            raise ConfigError(msg)
        if self.variant.feasibility_selection and scorer is None:
            msg = f"variant {config.variant} selects by energy, so it needs the F/G scorer"
            raise ConfigError(msg)
        self.reflector: Reflector | None = None
        if self.variant.reflection and tau_delta is not None:
            self.reflector = reflector or RuleReflector(spec, tau_delta)
        self.selection_config = self.variant.selection_config(
            self.tau_e, config.max_resamples, config.fallback, config.selection
        )
        self.guidance = GuidanceState()
        self.episode_seed = 0
        self.instruction = ""

    # episode --------------------------------------------------------------------------------------
    def start_episode(self, episode_seed: int, instruction: str) -> None:
        """Reset the policy and the guidance for a new episode."""
        self.episode_seed = int(episode_seed)
        self.instruction = instruction
        self.guidance.clear()
        self.policy.reset()

    # sampling (policy_sampler) -----------------------------------------------------------------
    def sample_request(self, step: int, attempt: int) -> SampleRequest:
        """Instruction, K, H, temperature and seed for one attempt, with the guidance in force."""
        cfg = self.config
        k, h, temp = self.guidance.sampling(cfg.k, cfg.horizon, cfg.temperature, cfg.max_k)
        if self.variant.single_candidate:
            k = 1
        h = max(h, cfg.execute_steps)
        return SampleRequest(
            step, attempt, k, h, temp, augment(self.instruction, self.guidance.token), self.guidance.token,
            sample_seed(self.episode_seed, step, attempt),
        )

    def sample(
        self, state: np.ndarray, req: SampleRequest, images: Mapping[str, np.ndarray] | None = None
    ) -> np.ndarray:
        """K candidate segments (K,H,7) for the request (deterministic given req.seed and the images)."""
        rng = np.random.default_rng(req.seed)
        # images only when there are some: policies written before the camera path need not take them
        extra = {"images": images} if images is not None else {}
        out = self.policy.sample(
            state, req.instruction, k=req.k, horizon=req.horizon, temperature=req.temperature, rng=rng, **extra
        )
        return np.asarray(out, dtype=np.float32)

    # scoring and selection (feasibility_scorer) ------------------------------------------------
    def new_selector(self) -> Selector:
        """A Selector for one decision step."""
        return Selector(self.selection_config)

    def score(self, state: np.ndarray, candidates: np.ndarray, selector: Selector) -> EnergyResult | None:
        """Energies of what the selector needs scored (all K, or only the first when selection is off)."""
        if self.scorer is None:
            return None
        scored = candidates if selector.scores_all else candidates[:1]
        return self.scorer.score(state, scored)

    def finish_hold(self, state: np.ndarray, selector: Selector, horizon: int, action_dim: int) -> SelectionResult:
        """Score and decide the hold fallback."""
        seg = selector.hold_segment_for(horizon, action_dim)
        return selector.offer_hold(seg, self.scorer.score(state, seg[None]))  # type: ignore[union-attr]

    def decide(self, state: np.ndarray, step: int) -> Decision:
        """Sample, score and resample until the Selector decides (the in-process path)."""
        selector = self.new_selector()
        requests: list[SampleRequest] = []
        cands_all: list[np.ndarray] = []
        results: list[EnergyResult | None] = []
        attempt = 0
        while True:
            req = self.sample_request(step, attempt)
            cands = self.sample(state, req)
            res = self.score(state, cands, selector)
            requests.append(req)
            cands_all.append(cands)
            results.append(res)
            decided = selector.offer(cands, res)
            if decided is None and selector.needs_hold:
                decided = self.finish_hold(state, selector, cands.shape[1], cands.shape[2])
            if decided is not None:
                return Decision(decided, requests, cands_all, results)
            attempt += 1

    # reflection (reflector) ---------------------------------------------------------------------
    def predicted_next(self, predicted_states: np.ndarray | None) -> np.ndarray | None:
        """s_hat after the executed actions: row execute_steps-1 of the segment's rollout."""
        if predicted_states is None or len(predicted_states) == 0:
            return None
        n = min(self.config.execute_steps, len(predicted_states))
        return np.asarray(predicted_states[n - 1], dtype=np.float32)

    def reflect(
        self, s_t: np.ndarray, segment: np.ndarray, s_next: np.ndarray, s_hat_next: np.ndarray | None,
        instruction: str,
    ) -> tuple[Discrepancy | None, Reflection | None]:
        """delta_t against tau_delta, and the guidance when it is exceeded and the variant reflects."""
        if s_hat_next is None or self.tau_delta is None:
            return None, None
        d = discrepancy(s_next, s_hat_next, self.tau_delta, self.spec)
        if not d.exceeded or self.reflector is None:
            return d, None
        return d, self.reflector.reflect(s_t, segment, d, instruction)

    def after_step(self, stage_advanced: bool, reflection: Reflection | None) -> None:
        """Update the guidance in force for the next decision step."""
        self.guidance.tick(stage_advanced)
        if reflection is not None:
            self.guidance.apply(reflection.token)
