"""Disturbances that cause contact-rich failures; each has a strength knob, all off by default.

Per-step randomness is drawn from a generator keyed by (episode seed, step), so a restored state
replays the same disturbances bit for bit without carrying a generator state.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from physreflect_ros.sim.errors import ConfigError


@dataclass(frozen=True)
class DisturbanceConfig:
    """Strength of each disturbance (0 = off). Units are given per field."""

    # N, peak horizontal force of a random push (one control step) on what the robot manipulates
    push: float = 0.0
    push_prob: float = 0.05  # probability per control step that a push fires (when push > 0)
    friction: float = 0.0  # fraction in [0, 0.95]: object/finger friction scaled by U(1 - friction, 1)
    mass: float = 0.0  # fraction: object masses scaled by U(1, 1 + mass)
    actuator_noise: float = 0.0  # rad, std of Gaussian noise on each joint target per step
    actuator_bias: float = 0.0  # rad, per-episode constant joint-target bias drawn from U(-b, b)
    # N, downward pull on the grasped object when a slip event fires; during that control step the finger
    # pads also lose SLIP_FRICTION_SCALE of their friction (a momentarily slippery contact)
    slip: float = 0.0
    slip_prob: float = 0.08  # probability per grasped control step that a slip event fires (when slip > 0)
    sensor_noise: float = 0.0  # m std on perceived object positions; 100x this in N on the wrench
    tags: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name == "tags":
                continue
            v = getattr(self, f.name)
            if not np.isfinite(v) or v < 0:
                msg = f"disturbance {f.name} must be a finite non-negative number, got {v!r}"
                raise ConfigError(msg)
        if self.friction > 0.95:
            msg = f"disturbance friction must be <= 0.95 (a scale factor of at least 0.05), got {self.friction}"
            raise ConfigError(msg)
        if self.push_prob > 1 or self.slip_prob > 1:
            msg = "disturbance probabilities must be <= 1"
            raise ConfigError(msg)

    @property
    def active(self) -> bool:
        """True when any disturbance is switched on."""
        return any(getattr(self, k) > 0 for k in ACTIVE_KEYS)

    def to_dict(self) -> dict[str, object]:
        """Plain-data form for reports and bags."""
        return asdict(self)


SLIP_FRICTION_SCALE = 0.3
ACTIVE_KEYS = ("push", "friction", "mass", "actuator_noise", "actuator_bias", "slip", "sensor_noise")

LEVELS: dict[str, DisturbanceConfig] = {
    "none": DisturbanceConfig(),
    "mild": DisturbanceConfig(
        push=3.0, friction=0.25, mass=0.5, actuator_noise=0.0015, actuator_bias=0.002, slip=10.0, sensor_noise=0.0015
    ),
    "strong": DisturbanceConfig(
        push=6.0,
        push_prob=0.03,
        friction=0.5,
        mass=1.0,
        actuator_noise=0.003,
        actuator_bias=0.005,
        slip=20.0,
        slip_prob=0.08,
        sensor_noise=0.003,
    ),
}
# The measurement and actuation noise of a level without its failure causes (pushes, slips, friction,
# mass): successful runs under it calibrate tau_delta for that level (`train calibrate`), so sensor
# noise alone does not read as a failure.
NOISE_KEYS = ("actuator_noise", "actuator_bias", "sensor_noise")
for _name in ("mild", "strong"):
    LEVELS[f"{_name}_noise"] = DisturbanceConfig(**{k: getattr(LEVELS[_name], k) for k in NOISE_KEYS})
# strong's pushes alone: a failure that is plainly visible in the state (the object moves) and that a
# policy can recover from, without the noise and the friction/mass changes that make most of strong's
# failures unrecoverable for any sampling strategy
LEVELS["push"] = DisturbanceConfig(push=LEVELS["strong"].push, push_prob=LEVELS["strong"].push_prob)
LEVEL_NAMES: tuple[str, ...] = tuple(LEVELS)
DEFAULT_STRONG = "strong"


def resolve(disturbances: DisturbanceConfig | str | None) -> DisturbanceConfig:
    """Accept a config, a level name (LEVEL_NAMES) or None (off)."""
    if disturbances is None:
        return LEVELS["none"]
    if isinstance(disturbances, DisturbanceConfig):
        return disturbances
    if isinstance(disturbances, str):
        try:
            return LEVELS[disturbances]
        except KeyError:
            msg = f"unknown disturbance level {disturbances!r}; known: {sorted(LEVELS)}"
            raise ConfigError(msg) from None
    msg = f"disturbances must be DisturbanceConfig, a level name or None, got {type(disturbances).__name__}"
    raise ConfigError(msg)


def step_rng(episode_seed: int, step: int) -> np.random.Generator:
    """Generator for the disturbances of one control step, a pure function of (episode seed, step)."""
    return np.random.default_rng([int(episode_seed), int(step), 0xD15])
