"""The guidance vocabulary: corrective tokens g that the Reflector emits (paper Sec. III-B).

Each token has the text appended to the instruction (l' = l (+) g, as "<l> [token] text") and the
temporary sampling adjustments it asks for (temperature scale, candidate count, horizon), which last
`active_steps` decision steps or until a stage is completed. The vocabulary is closed: a teacher or
reflector can only ever produce one of these tokens.
"""

from __future__ import annotations

from dataclasses import dataclass

from physreflect_ros.core.errors import ConfigError


@dataclass(frozen=True)
class GuidanceToken:
    """One entry of the vocabulary."""

    token: str
    text: str
    temperature_scale: float = 1.0  # multiply the sampling temperature while active
    k_scale: float = 1.0  # multiply K while active (more candidates = more exploration)
    horizon_scale: float = 1.0  # multiply H while active (shorter = more reactive)
    active_steps: int = 5  # decision steps the adjustment lasts (0 = until the next stage change)


VOCABULARY: tuple[GuidanceToken, ...] = (
    GuidanceToken("reduce_force", "reduce contact force and press more gently", 0.8, 1.5, 1.0, 6),
    GuidanceToken("modify_approach", "modify the approach direction toward the target", 1.3, 2.0, 1.0, 6),
    GuidanceToken("adjust_magnitude", "make smaller, more careful motions", 0.7, 1.5, 0.5, 5),
    GuidanceToken("adjust_height", "adjust the gripper height before moving on", 1.2, 1.5, 1.0, 5),
    GuidanceToken("regrasp", "release and re-grasp the object firmly", 1.3, 2.0, 1.0, 8),
    GuidanceToken("slow_down", "slow down and move steadily", 0.7, 1.0, 1.0, 5),
    GuidanceToken("realign", "re-align with the target before pushing", 1.2, 2.0, 0.5, 6),
)
TOKENS: tuple[str, ...] = tuple(g.token for g in VOCABULARY)
_BY_NAME = {g.token: g for g in VOCABULARY}


def lookup(token: str) -> GuidanceToken:
    """The vocabulary entry of a token; raises for anything outside the vocabulary."""
    try:
        return _BY_NAME[token]
    except KeyError:
        msg = f"guidance token {token!r} is not in the vocabulary {list(TOKENS)}"
        raise ConfigError(msg) from None


def token_id(token: str) -> int:
    """Index of a token in the vocabulary."""
    lookup(token)
    return TOKENS.index(token)


def augment(instruction: str, token: str | None) -> str:
    """l (+) g: the instruction with the guidance token and its text appended."""
    if not token:
        return instruction
    g = lookup(token)
    return f"{instruction} [{g.token}] {g.text}"


@dataclass
class GuidanceState:
    """The guidance in force for the sampler, and the sampling adjustments it implies."""

    token: str = ""
    remaining: int = 0  # decision steps left; -1 = until the next stage change

    def apply(self, token: str, active_steps: int | None = None) -> None:
        """Start (or replace) guidance; active_steps overrides the token's default duration."""
        g = lookup(token)
        steps = g.active_steps if active_steps is None else int(active_steps)
        self.token = g.token
        self.remaining = steps if steps > 0 else -1

    def tick(self, stage_advanced: bool) -> None:
        """Advance one executed decision step; guidance ends when it runs out or a stage completes."""
        if not self.token:
            return
        if stage_advanced:
            self.clear()
            return
        if self.remaining > 0:
            self.remaining -= 1
            if self.remaining == 0:
                self.clear()

    def clear(self) -> None:
        """Back to normal sampling."""
        self.token = ""
        self.remaining = 0

    def sampling(self, k: int, horizon: int, temperature: float, max_k: int = 256) -> tuple[int, int, float]:
        """(K, H, temperature) to sample with while this guidance is in force."""
        if not self.token:
            return k, horizon, temperature
        g = lookup(self.token)
        if temperature <= 0:
            msg = f"temperature must be > 0, got {temperature}"
            raise ConfigError(msg)
        k2 = min(max_k, max(1, round(k * g.k_scale)))
        h2 = max(1, round(horizon * g.horizon_scale))
        return k2, h2, temperature * g.temperature_scale
