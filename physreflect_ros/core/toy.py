"""A toy point-mass world with actuator saturation and a table contact, for tests and demos.

State: ee_pos(3) ee_rot(3) gripper(1) contact(1) extra(n_extra, constant per-episode distractors).
Action (7): commanded displacement/rotation in [-1,1] (scaled by step) and a gripper target in [0,1].
Displacements saturate at |a| = sat (an actuator limit), and z is clamped at the table (z >= 0):
commands beyond the limit, or pushing into the table, are physically not realized - exactly the
"infeasible" segments the consistency energy should flag. Expert motion depends on the instruction
("move left", ...) and the guidance token "[reduce_force]" scales the motion down.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from physreflect_ros.core.dataset import TransitionDataset
from physreflect_ros.core.errors import ConfigError
from physreflect_ros.core.state_spec import StateSpec

TOY_INSTRUCTIONS: dict[str, tuple[float, float, float]] = {
    "move left": (0.0, -1.0, 0.0),
    "move right": (0.0, 1.0, 0.0),
    "move forward": (1.0, 0.0, 0.0),
    "lift up": (0.0, 0.0, 1.0),
    "push down": (0.0, 0.0, -1.0),
}
REDUCE = "[reduce_force]"


@dataclass
class ToyConfig:
    """Parameters of the toy world."""

    n_extra: int = 4
    step: float = 0.05  # meters per unit of commanded displacement
    sat: float = 0.5  # actuator saturation in command units
    noise: float = 1e-3
    episode_len: int = 24
    expert_speed: float = 0.35
    reduce_scale: float = 0.3

    def __post_init__(self) -> None:
        if self.n_extra < 0 or self.episode_len < 2 or not 0 < self.sat <= 1 or self.step <= 0:
            msg = f"invalid ToyConfig: {self}"
            raise ConfigError(msg)

    @property
    def state_dim(self) -> int:
        """Length of the toy state."""
        return 8 + self.n_extra


def toy_state_spec(n_extra: int = 4) -> StateSpec:
    """StateSpec of the toy world."""
    names = ["x", "y", "z", "roll", "pitch", "yaw", "gripper", "contact"] + [f"extra{i}" for i in range(n_extra)]
    blocks = {"ee_pos": (0, 3), "ee_rot": (3, 6), "gripper": (6, 7), "contact": (7, 8)}
    if n_extra:
        blocks["extra"] = (8, 8 + n_extra)
    return StateSpec(tuple(names), blocks)


def toy_step(states: np.ndarray, actions: np.ndarray, cfg: ToyConfig, rng: np.random.Generator) -> np.ndarray:
    """One step of the toy dynamics for a batch (N,D), (N,7)."""
    s = np.array(states, dtype=np.float64, copy=True)
    a = np.asarray(actions, dtype=np.float64)
    eff = np.clip(a[:, :6], -cfg.sat, cfg.sat) * cfg.step
    s[:, :6] += eff + rng.normal(0.0, cfg.noise, size=eff.shape)
    s[:, 2] = np.maximum(s[:, 2], 0.0)
    s[:, 6] += 0.5 * (np.clip(a[:, 6], 0.0, 1.0) - s[:, 6])
    s[:, 7] = (s[:, 2] <= 1e-9).astype(np.float64)
    return s.astype(np.float32)


def toy_initial_states(n: int, cfg: ToyConfig, rng: np.random.Generator) -> np.ndarray:
    """Random start states (N,D)."""
    s = np.zeros((n, cfg.state_dim), dtype=np.float32)
    s[:, 0:2] = rng.uniform(-0.5, 0.5, size=(n, 2))
    s[:, 2] = rng.uniform(0.05, 0.3, size=n)
    s[:, 3:6] = rng.uniform(-0.3, 0.3, size=(n, 3))
    s[:, 6] = rng.integers(0, 2, size=n)
    s[:, 8:] = rng.normal(size=(n, cfg.n_extra))
    return s


def toy_expert_actions(instructions: list[str], horizon: int, cfg: ToyConfig, rng: np.random.Generator) -> np.ndarray:
    """Expert action segments (N,H,7) for episode instructions (within the actuator limits)."""
    out = np.zeros((len(instructions), horizon, 7), dtype=np.float32)
    for i, ins in enumerate(instructions):
        base = ins.replace(REDUCE, "").strip()
        d = np.asarray(TOY_INSTRUCTIONS[base]) * cfg.expert_speed
        if REDUCE in ins:
            d = d * cfg.reduce_scale
        out[i, :, :3] = d + rng.normal(0.0, 0.03, size=(horizon, 3))
        out[i, :, 3:6] = rng.normal(0.0, 0.05, size=(horizon, 3))
        out[i, :, 6] = 1.0 if "push" in base else 0.0
    return np.clip(out, -0.45, 0.45) * (np.arange(7) < 6) + out * (np.arange(7) == 6)


def make_toy_dataset(
    n_episodes: int,
    cfg: ToyConfig,
    rng: np.random.Generator,
    *,
    random_fraction: float = 0.0,
    random_range: float = 0.6,
    reduce_fraction: float = 0.25,
) -> TransitionDataset:
    """Episodes of expert transitions; random_fraction of the episodes use uniform random actions instead."""
    names = list(TOY_INSTRUCTIONS)
    instr_vocab = names + [f"{n} {REDUCE}" for n in names]
    t = cfg.episode_len
    ep_instr = rng.integers(0, len(names), size=n_episodes)
    ep_instr = ep_instr + len(names) * (rng.random(n_episodes) < reduce_fraction)
    is_random = rng.random(n_episodes) < random_fraction
    acts = toy_expert_actions([instr_vocab[i] for i in ep_instr], t, cfg, rng)
    rand = rng.uniform(-random_range, random_range, size=acts.shape).astype(np.float32)
    rand[:, :, 6] = rng.integers(0, 2, size=(n_episodes, t))
    acts = np.where(is_random[:, None, None], rand, acts)
    s = toy_initial_states(n_episodes, cfg, rng)
    states, nexts = [], []
    for step in range(t):
        sn = toy_step(s, acts[:, step], cfg, rng)
        states.append(s)
        nexts.append(sn)
        s = sn
    st = np.stack(states, 1).reshape(-1, cfg.state_dim)
    ns = np.stack(nexts, 1).reshape(-1, cfg.state_dim)
    return TransitionDataset(
        states=st,
        actions=acts.reshape(-1, 7),
        next_states=ns,
        episode_ids=np.repeat(np.arange(n_episodes), t),
        step_ids=np.tile(np.arange(t), n_episodes),
        instruction_ids=np.repeat(ep_instr, t),
        instructions=tuple(instr_vocab),
        feasible=np.repeat(~is_random, t) if random_fraction > 0 else None,
    )


def toy_segments(
    n: int, horizon: int, cfg: ToyConfig, rng: np.random.Generator, *, feasible: bool
) -> tuple[np.ndarray, np.ndarray]:
    """Start states (N,D) and segments (N,H,7): expert-like (feasible) or beyond the actuator limit."""
    names = list(TOY_INSTRUCTIONS)
    s = toy_initial_states(n, cfg, rng)
    if feasible:
        return s, toy_expert_actions([names[i] for i in rng.integers(0, len(names), n)], horizon, cfg, rng)
    mag = rng.uniform(0.8, 1.0, size=(n, horizon, 6)) * rng.choice([-1.0, 1.0], size=(n, 1, 6))
    seg = np.concatenate((mag, rng.integers(0, 2, size=(n, horizon, 1))), axis=2).astype(np.float32)
    return s, seg
