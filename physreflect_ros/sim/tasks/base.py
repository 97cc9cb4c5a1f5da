"""Task interface (dm_control style: the task owns scene content, stages and success; Physics owns MuJoCo)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Protocol

import numpy as np

from physreflect_ros.sim.physics import MAX_DPOS, R_DOWN, Physics, rotvec_from_mat, rpy_to_mat

COLORS: dict[str, tuple[float, float, float]] = {
    "red": (0.85, 0.15, 0.12),
    "green": (0.15, 0.7, 0.2),
    "blue": (0.15, 0.3, 0.85),
    "yellow": (0.95, 0.85, 0.1),
    "purple": (0.55, 0.2, 0.7),
    "orange": (0.95, 0.5, 0.1),
    "cyan": (0.1, 0.75, 0.8),
}

Vec = np.ndarray
Action = np.ndarray


class TaskEnv(Protocol):
    """What a task's scripts read of the env they run in (sim.env.Env): its physics.

    A protocol rather than an import of sim.env, which imports the tasks.
    """

    @property
    def physics(self) -> Physics: ...


def rgba(name: str, alpha: float = 1.0) -> str:
    """MJCF rgba string of a palette colour."""
    r, g, b = COLORS[name]
    return f"{r:.3f} {g:.3f} {b:.3f} {alpha:.2f}"


def fmt(v: Vec | tuple[float, ...] | list[float]) -> str:
    """Space-separated numbers for MJCF attributes."""
    return " ".join(f"{float(x):.5f}" for x in v)


def box(
    name: str, pos: Vec | tuple[float, ...], size: Vec | tuple[float, ...], cls: str = "fixture", extra: str = ""
) -> str:
    """A box geom element."""
    return f'<geom name="{name}" class="{cls}" pos="{fmt(pos)}" size="{fmt(size)}" {extra}/>'


def open_box(
    prefix: str,
    inner: tuple[float, float],
    height: float,
    wall: float,
    z0: float,
    *,
    cls: str = "fixture",
    extra: str = "",
    floor: bool = True,
) -> str:
    """Geoms of an open-top container (floor + 4 walls) centred at the body origin; inner = half sizes x, y."""
    ix, iy = inner
    parts = []
    if floor:
        parts.append(box(f"{prefix}_floor", (0, 0, z0 + wall / 2), (ix + wall, iy + wall, wall / 2), cls, extra))
    zc = z0 + height / 2
    parts.append(box(f"{prefix}_wall_xp", (ix + wall / 2, 0, zc), (wall / 2, iy + wall, height / 2), cls, extra))
    parts.append(box(f"{prefix}_wall_xn", (-ix - wall / 2, 0, zc), (wall / 2, iy + wall, height / 2), cls, extra))
    parts.append(box(f"{prefix}_wall_yp", (0, iy + wall / 2, zc), (ix, wall / 2, height / 2), cls, extra))
    parts.append(box(f"{prefix}_wall_yn", (0, -iy - wall / 2, zc), (ix, wall / 2, height / 2), cls, extra))
    return "\n".join(parts)


def free_box(name: str, pos: Vec, half: Vec, color: str, yaw: float = 0.0, *, tagged: bool = False) -> str:
    """A free-floating box object body (graspable); `tagged`: its faces carry the tags of sim/camera.py."""
    q = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
    # a tagged box's colour is in its texture (the tags' quiet zones must stay white); visual only
    look = f'material="{name}_tags" rgba="1 1 1 1"' if tagged else f'rgba="{rgba(color)}"'
    return (
        f'<body name="{name}" pos="{fmt(pos)}" quat="{fmt(q)}"><freejoint name="{name}_joint"/>'
        f'<geom name="{name}_geom" class="object" size="{fmt(half)}" {look}/></body>'
    )


class Task:
    """One long-horizon task: randomized scene, ordered stages with a detector, success, instruction."""

    name: str = "task"
    stages: tuple[str, ...] = ()
    # the episode's step budget; every task gives about 4x its scripted expert's median episode, so a
    # policy slower than the expert still has time (models/README.md, "Step budgets")
    max_steps: int = 200
    templates: tuple[str, ...] = ()

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.sample(rng)
        self.instruction = self.make_instruction(rng)

    # ---- scene --------------------------------------------------------------------------
    def sample(self, rng: np.random.Generator) -> None:
        """Draw the randomized scene parameters (poses, sizes, colours)."""
        raise NotImplementedError

    def bodies_xml(self) -> str:
        """Worldbody content of the task."""
        raise NotImplementedError

    def extras_xml(self) -> str:
        """Top-level MJCF sections (contact excludes, equality, ...)."""
        return ""

    def make_instruction(self, rng: np.random.Generator) -> str:
        """Language instruction from the task's templates."""
        return str(rng.choice(list(self.templates))).format(**self.template_fields())

    def template_fields(self) -> dict[str, str]:
        """Words the instruction templates fill in."""
        return {}

    def free_box(self, name: str, pos: Vec, half: Vec, color: str, yaw: float = 0.0) -> str:
        """A free box body whose faces carry tags for the camera (sim/camera.py); kept in `tagged_boxes`."""
        boxes: dict[str, tuple[Vec, tuple[float, float, float]]] = self.__dict__.setdefault("tagged_boxes", {})
        boxes[name] = (np.asarray(half, dtype=np.float64).copy(), COLORS[color])
        return free_box(name, pos, half, color, yaw, tagged=True)

    def slot_entities(self) -> list[str | None]:
        """The tagged body that fills each object slot now (None: the slot is a fixture point, not a free body)."""
        boxes = self.__dict__.get("tagged_boxes", {})
        return [next(iter(boxes), None), None]

    def entity_anchor(self, name: str) -> Vec | None:
        """A tagged body's reference position when several compete for slot 1 (its goal there), else None."""
        return None

    def bind(self, physics: Physics) -> None:
        """Cache named handles and initial poses after compilation/reset."""
        self.physics = physics

    # names of free bodies that disturbances may push / re-weigh
    def movable_bodies(self) -> tuple[str, ...]:
        """Free-body names that pushes and mass changes act on."""
        return ()

    def push_bodies(self) -> tuple[str, ...]:
        """Bodies random pushes act on: what the robot manipulates (a pushed distractor is not its fault)."""
        gb = self.grasp_body()
        return (gb,) if gb is not None else ()

    def grasp_body(self) -> str | None:
        """Name of the body the gripper is meant to carry now (for slip events)."""
        return None

    # ---- stages ---------------------------------------------------------------------------
    def stage_done(self, k: int) -> bool:
        """Whether stage k's condition holds now (checked only once stages < k are done)."""
        raise NotImplementedError

    def final_ok(self) -> bool:
        """Conditions that must hold at the end besides the stages (e.g. nothing knocked off)."""
        return True

    def failed(self) -> bool:
        """Irrecoverable failure (ends the episode early)."""
        return False

    # ---- observation -------------------------------------------------------------------------
    def object_slots(self) -> list[tuple[Vec, Vec] | None]:
        """Two object slots: (object position, goal position) in the base frame, or None."""
        raise NotImplementedError

    def articulation(self) -> float | None:
        """Normalized articulation state in [0, 1] (drawer opening, lid angle, press depth) or None."""
        return None

    def diagnostics(self) -> dict[str, float]:
        """Task-specific privileged diagnostics (misalignment, ...)."""
        return {}

    # ---- expert -----------------------------------------------------------------------------
    def script(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Scripted expert using privileged state; yields one action per control step."""
        raise NotImplementedError

    def replan_phase(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action] | None:
        """The expert's next phase chosen from the current state alone, or None if the task has none.

        script() is closed-loop only within a phase: after a drop it carries on carrying an empty
        gripper. A task that implements this lets the re-planning expert (DAgger's labeller) choose
        again after every phase, so its labels on a policy's off-script states are recoveries.
        """
        return None

    # ---- helpers ----------------------------------------------------------------------------
    def body_pos(self, name: str) -> Vec:
        """World position of a body."""
        return self.physics.data.body(name).xpos.copy()

    def body_mat(self, name: str) -> Vec:
        """World orientation of a body."""
        return self.physics.data.body(name).xmat.reshape(3, 3).copy()

    def touching(self, geom_a: set[int], geom_b: set[int]) -> bool:
        """Whether any active contact joins the two geom sets."""
        d = self.physics.data
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in geom_a and g2 in geom_b) or (g1 in geom_b and g2 in geom_a):
                return True
        return False

    def geoms_of(self, body: str) -> set[int]:
        """Geom ids of one body (cached per compiled model: stage checks call this every step)."""
        m = self.physics.model
        cache = self.__dict__.setdefault("_geom_cache", {})
        key = (id(m), body)
        if key not in cache:
            bid = m.body(body).id
            cache[key] = {i for i in range(m.ngeom) if m.geom_bodyid[i] == bid}
        return cache[key]

    def off_table(self, body: str) -> bool:
        """Body left the table top area (the table collides as a plane, so leaving means passing its edge)."""
        p = self.body_pos(body)
        return bool(p[2] < -0.05 or not (-0.15 < p[0] < 1.05) or abs(p[1]) > 0.65)

    def pinched(self, body: str) -> bool:
        """Both finger pads touch the body (a grasp)."""
        gs = self.geoms_of(body)
        left, right = self.physics.pad_ids
        return self.touching({left}, gs) and self.touching({right}, gs)

    def pad_touch(self, body: str) -> bool:
        """Either finger pad touches the body."""
        return self.touching(set(self.physics.pad_ids), self.geoms_of(body))


class ExpertNoise:
    """Per-episode perturbations of the scripted expert (zero for the clean expert)."""

    def __init__(self, rng: np.random.Generator | None, scale: float = 0.0) -> None:
        self.rng = rng
        self.scale = scale
        # a constant aiming bias per episode: the noisy expert consistently misjudges positions
        self.bias = rng.normal(0.0, 0.004 * scale, 3) if (rng is not None and scale > 0) else np.zeros(3)

    def perturb(self, action: Action) -> Action:
        """Add action noise (position, rotation) and occasional gripper glitches."""
        if self.rng is None or self.scale <= 0:
            return action
        a = action.copy()
        a[:3] += self.rng.normal(0.0, 0.006 * self.scale, 3)
        a[3:6] += self.rng.normal(0.0, 0.02 * self.scale, 3)
        if self.rng.random() < 0.01 * self.scale:
            a[6] = 1.0 - a[6]
        return a


class DartNoise:
    """Injected execution noise for DART data collection (Laskey et al., 2017).

    The clean expert chooses every action from the state it actually reaches; the arm executes
    that action plus temporally correlated noise. Recording the clean action as the label gives a
    behaviour-cloned policy examples of *correcting* the deviations it will make itself, which the
    clean expert's data never shows (its errors are always near zero). The noise is an
    Ornstein-Uhlenbeck process per position/rotation axis (correlation `rho` per step), so
    deviations build up over several steps the way a policy's do; the gripper is never perturbed.
    """

    def __init__(self, rng: np.random.Generator, scale: float = 1.0, rho: float = 0.8) -> None:
        if not 0.0 <= rho < 1.0 or scale < 0:
            msg = f"DartNoise needs 0 <= rho < 1 and scale >= 0, got rho={rho}, scale={scale}"
            raise ValueError(msg)
        self.rng = rng
        self.scale = float(scale)
        self.rho = float(rho)
        self._state = np.zeros(6)
        # stationary std per axis: 8 mm per step in position, 0.03 rad in rotation (at scale 1)
        self._sigma = np.array([0.008, 0.008, 0.008, 0.03, 0.03, 0.03]) * self.scale

    def perturb(self, action: Action) -> Action:
        """The action the arm executes: the clean action plus the current noise (gripper unchanged)."""
        innov = self.rng.standard_normal(6) * self._sigma * np.sqrt(1.0 - self.rho**2)
        self._state = self.rho * self._state + innov
        a = np.asarray(action, dtype=np.float64).copy()
        a[:6] += self._state
        return a


FUNNEL_START = 0.006  # m of lateral error below which the expert descends at full speed
FUNNEL_WIDTH = 0.02  # m: at FUNNEL_START + FUNNEL_WIDTH lateral error it does not descend at all


def move_action(
    env: TaskEnv, target: Vec, grip: float, *, yaw: float = 0.0, speed: float = 0.035, noise: ExpertNoise | None = None
) -> Action:
    """Action stepping the tcp toward target (m) with top-down orientation at yaw (rad)."""
    p = env.physics.tcp_pos()
    rot = env.physics.tcp_mat()
    tgt = np.asarray(target, dtype=np.float64) + (noise.bias if noise is not None else 0.0)
    d = tgt - p
    lateral = float(np.linalg.norm(d[:2]))
    if d[2] < 0.0 and lateral > FUNNEL_START:
        # descend only as fast as the tcp lines up laterally (a funnel): from any state a little off
        # the path the expert's action corrects first, so a cloned policy that starts a descent too
        # early still lands on its target instead of pushing the object aside
        d[2] *= max(0.0, 1.0 - (lateral - FUNNEL_START) / FUNNEL_WIDTH)
    n = float(np.linalg.norm(d))
    if n > speed:
        d *= speed / n
    r_des = rpy_to_mat(np.array([0.0, 0.0, yaw])) @ R_DOWN
    rv = rotvec_from_mat(r_des @ rot.T)
    a = np.concatenate([np.clip(d, -MAX_DPOS, MAX_DPOS), np.clip(rv, -0.25, 0.25), [grip]])
    return noise.perturb(a) if noise is not None else a


def goto(
    env: TaskEnv,
    target: Vec | Callable[[], Vec],
    grip: float,
    *,
    tol: float = 0.004,
    max_steps: int = 40,
    yaw: float = 0.0,
    speed: float = 0.035,
    noise: ExpertNoise | None = None,
) -> Iterator[Action]:
    """Yield actions until the tcp is within tol of target (a point or a callable giving one)."""
    for _ in range(max_steps):
        t = target() if callable(target) else target
        if np.linalg.norm(np.asarray(t) - env.physics.tcp_pos()) < tol:
            return
        yield move_action(env, t, grip, yaw=yaw, speed=speed, noise=noise)


def set_down(
    env: TaskEnv,
    obj_pos: Callable[[], Vec],
    half_z: float,
    spot: Callable[[], Vec],
    *,
    noise: ExpertNoise | None = None,
) -> Iterator[Action]:
    """Carry the grasped object over spot (x, y, floor z) and lower it until it rests on the floor.

    The expert lets go only once the floor has stopped the object (its bottom within 3 mm of the
    floor), not at a height in free air: a cloned policy hovered around such a mid-air release
    point and never let go, where the resting state (object stopped, fingers pressing) is one it
    reaches and stays in. The in-hand offset of the object is compensated, as in shelf_insert.
    """

    def tcp_for(bottom: float) -> np.ndarray:
        x, y, _ = spot()
        off = np.asarray(obj_pos()) - env.physics.tcp_pos()
        return np.array([x, y, bottom + half_z]) - off

    yield from goto(env, lambda: tcp_for(float(spot()[2]) + 0.03), 1.0, tol=0.008, speed=0.025, noise=noise)
    for _ in range(20):
        floor = float(spot()[2])
        if float(obj_pos()[2]) - half_z < floor + 0.003:
            break
        yield move_action(env, tcp_for(floor - 0.006), 1.0, speed=0.02, noise=noise)


def guarded(actions: Iterator[Action], ok: Callable[[], bool]) -> Iterator[Action]:
    """Yield from actions while ok() holds (checked before each step); stop at the first False."""
    for a in actions:
        if not ok():
            return
        yield a


def pick(
    env: TaskEnv,
    obj_pos: Callable[[], Vec],
    above: float,
    dz: float,
    *,
    noise: ExpertNoise | None = None,
    ok: Callable[[], bool] = lambda: True,
) -> Iterator[Action]:
    """Approach `above` m over the object with the gripper open, descend to dz over its centre,
    close, and lift 14 cm (the lift abandoned once ok() fails, e.g. the object is not pinched)."""
    yield from goto(env, lambda: obj_pos() + np.array([0, 0, above]), 0.0, tol=0.01, noise=noise)
    yield from goto(env, lambda: obj_pos() + np.array([0, 0, dz]), 0.0, tol=0.004, speed=0.03, noise=noise)
    yield from hold(env, 1.0, 4, noise=noise)
    yield from guarded(goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.14]), 1.0, tol=0.01, noise=noise), ok)


def hold(
    env: TaskEnv, grip: float, n: int, *, target: Vec | None = None, yaw: float = 0.0, noise: ExpertNoise | None = None
) -> Iterator[Action]:
    """Yield n actions holding the tcp (at target if given) while commanding the gripper."""
    for _ in range(n):
        t = env.physics.tcp_pos() if target is None else target
        yield move_action(env, t, grip, yaw=yaw, noise=noise)
