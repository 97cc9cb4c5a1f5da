"""drawer_cycle: grasp the drawer handle, pull the drawer open, place an object inside, push it closed."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from physreflect_ros.sim.physics import Physics
from physreflect_ros.sim.tasks.base import (
    COLORS,
    Action,
    ExpertNoise,
    Task,
    TaskEnv,
    box,
    fmt,
    goto,
    guarded,
    hold,
    open_box,
    pick,
    set_down,
)

TRAVEL = 0.17  # m, slide range of the drawer
OPEN_ENOUGH = 0.12  # m opening that counts as open (object fits through)
HANDLE_LOCAL = np.array([-0.036, 0.0, 0.075])  # grasp point of the handle in the drawer frame
DRAWER_FLOOR = 0.02  # m, top of the drawer box floor above the drawer frame (box z0 0.012 + floor 0.008)
INNER = (0.095, 0.1)  # drawer interior half sizes (x, y), interior centred at x = 0.105 of the drawer frame


class DrawerCycle(Task):
    """Stages: align with the handle, open the drawer, place the object inside, close the drawer."""

    name = "drawer_cycle"
    stages = ("align_handle", "open_drawer", "place_object", "close_drawer")
    # about 4x the expert's episode (median 117 steps), the rule for every task (Task.max_steps); at
    # 220 (1.9x) every base failure was a timeout and successes took up to 217 steps (models/README.md)
    max_steps = 470
    templates = (
        "open the drawer, put the {color} block inside and close the drawer",
        "pull the drawer open, place the {color} cube in it, then shut the drawer",
    )

    def sample(self, rng: np.random.Generator) -> None:
        """Cabinet front pose, drawer friction, object pose/size/colour."""
        self.front = np.array([rng.uniform(0.56, 0.62), rng.uniform(-0.08, 0.08), 0.0])
        side = rng.choice([-1.0, 1.0])
        self.obj_half = np.array([rng.uniform(0.017, 0.021)] * 2 + [rng.uniform(0.018, 0.022)])
        self.obj0 = np.array([rng.uniform(0.42, 0.5), self.front[1] + side * rng.uniform(0.24, 0.27), self.obj_half[2]])
        self.color = str(rng.choice(list(COLORS)))
        self.friction = rng.uniform(1.0, 2.5)
        self.cab_color = rng.choice([0.45, 0.55, 0.65])

    def template_fields(self) -> dict[str, str]:
        """Object colour."""
        return {"color": self.color}

    def bodies_xml(self) -> str:
        """Cabinet (fixed shell), drawer on a slide joint with a handle, and the object."""
        c = self.cab_color
        col = f'rgba="{c:.2f} {c * 0.75:.2f} {c * 0.55:.2f} 1"'
        d, hy = 0.22, 0.12
        cab = [
            box("cab_top", (d / 2, 0, 0.11), (d / 2, hy + 0.01, 0.005), extra=col),
            box("cab_side_l", (d / 2, hy + 0.005, 0.055), (d / 2, 0.005, 0.055), extra=col),
            box("cab_side_r", (d / 2, -hy - 0.005, 0.055), (d / 2, 0.005, 0.055), extra=col),
            box("cab_back", (d + 0.005, 0, 0.055), (0.005, hy + 0.01, 0.055), extra=col),
        ]
        drawer = [
            open_box("drawer", INNER, 0.07, 0.008, 0.012, extra=f'{col} density="300"'),
            box("drawer_front", (0.0, 0, 0.055), (0.006, hy - 0.005, 0.045), extra=col),
            box(
                "handle",
                (-0.031, 0, 0.075),
                (0.025, 0.011, 0.01),
                extra='rgba="0.2 0.2 0.22 1" friction="1.2 0.01 0.0002"',
            ),
        ]
        # shift the open box so its interior starts 1 cm behind the front panel
        drawer[0] = f'<body name="drawer_box" pos="0.105 0 0">{drawer[0]}</body>'
        return (
            f'<body name="cabinet" pos="{fmt(self.front)}">' + "\n".join(cab) + "</body>\n"
            f'<body name="drawer" pos="{fmt(self.front)}">'
            f'<joint name="drawer_slide" type="slide" axis="-1 0 0" range="0 {TRAVEL}" damping="12" '
            f'frictionloss="{self.friction:.3f}" armature="0.2"/>'
            + "\n".join(drawer)
            + "</body>\n"
            + self.free_box("object", self.obj0, self.obj_half, self.color)
        )

    def extras_xml(self) -> str:
        """The drawer rides on its joint, not on the cabinet walls."""
        return (
            '<contact><exclude body1="cabinet" body2="drawer"/><exclude body1="cabinet" body2="drawer_box"/>'
            '<exclude body1="drawer" body2="drawer_box"/></contact>'
        )

    def bind(self, physics: Physics) -> None:
        """Joint handle of the slide."""
        super().bind(physics)
        self.slide_adr = physics.model.joint("drawer_slide").qposadr[0]
        self.drawer_geoms = self.geoms_of("drawer") | self.geoms_of("drawer_box")

    def opening(self) -> float:
        """Drawer opening (m)."""
        return float(self.physics.data.qpos[self.slide_adr])

    def handle_point(self) -> np.ndarray:
        """World grasp point of the handle."""
        return self.body_pos("drawer") + HANDLE_LOCAL

    def movable_bodies(self) -> tuple[str, ...]:
        """The object and the drawer."""
        return ("object", "drawer")

    def push_bodies(self) -> tuple[str, ...]:
        """The object and the articulated part."""
        return ("object", "drawer")

    def grasp_body(self) -> str | None:
        """The object once the drawer is open."""
        return "object"

    def _inside(self) -> bool:
        rel = self.body_pos("object") - self.body_pos("drawer")
        return bool(0.01 < rel[0] < 0.2 and abs(rel[1]) < INNER[1] and rel[2] < 0.02 + 2 * self.obj_half[2])

    def stage_done(self, k: int) -> bool:
        """align: tcp at the handle; open: >= 12 cm; place: object in drawer, released; close: < 1 cm."""
        if k == 0:
            return bool(np.linalg.norm(self.physics.tcp_pos() - self.handle_point()) < 0.012)
        if k == 1:
            return self.opening() >= OPEN_ENOUGH
        if k == 2:
            return self._inside() and not self.pad_touch("object")
        return self.opening() < 0.01 and self._inside()

    def failed(self) -> bool:
        """Object off the table."""
        return self.off_table("object")

    def object_slots(self) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Object -> drawer interior; handle -> its closed position."""
        goal = self.body_pos("drawer") + np.array([0.08, 0, 0.02 + self.obj_half[2]])
        return [(self.body_pos("object"), goal), (self.handle_point(), self.front + HANDLE_LOCAL)]

    def articulation(self) -> float | None:
        """Opening over full travel."""
        return self.opening() / TRAVEL

    def diagnostics(self) -> dict[str, float]:
        """Handle misalignment and drawer opening."""
        return {
            "misalignment": float(np.linalg.norm(self.physics.tcp_pos() - self.handle_point())),
            "drawer_opening": self.opening(),
        }

    def _stroke(
        self, env: TaskEnv, noise: ExpertNoise, target: np.ndarray, n_pinch: int, rise: np.ndarray
    ) -> Iterator[Action]:
        # grasp the handle from above, slide the drawer to target, let go and back off by rise
        up = np.array([0, 0, 0.08])
        yield from goto(env, lambda: self.handle_point() + up, 0.0, tol=0.01, noise=noise)
        yield from goto(env, self.handle_point, 0.0, tol=0.004, speed=0.03, noise=noise)
        yield from hold(env, 1.0, n_pinch, noise=noise)
        yield from goto(env, target, 1.0, tol=0.006, speed=0.03, max_steps=30, noise=noise)
        yield from hold(env, 0.0, 3, noise=noise)
        yield from goto(env, env.physics.tcp_pos() + rise, 0.0, tol=0.01, noise=noise)

    def _open(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        pulled = self.front + HANDLE_LOCAL - np.array([TRAVEL - 0.005, 0, 0])
        yield from self._stroke(env, noise, pulled, 4, np.array([-0.02, 0, 0.1]))

    def _close(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        closed = self.front + HANDLE_LOCAL + np.array([0.01, 0, 0])
        yield from self._stroke(env, noise, closed, 3, np.array([-0.03, 0, 0.12]))

    def _place(self, dz: float) -> np.ndarray:
        return self.body_pos("drawer") + np.array([0.08, 0, dz])

    def _place_inside(self, env: TaskEnv, noise: ExpertNoise,
                      ok: Callable[[], bool] = lambda: True) -> Iterator[Action]:
        # carry over the drawer, rest the object on its floor (DRAWER_FLOOR above the drawer body) and
        # let go there; the carry is abandoned once ok() fails (a drop)
        yield from guarded(goto(env, lambda: self._place(0.17), 1.0, tol=0.01, noise=noise), ok)
        yield from guarded(
            set_down(env, lambda: self.body_pos("object"), float(self.obj_half[2]),
                     lambda: self._place(DRAWER_FLOOR), noise=noise),
            ok,
        )
        if ok():
            yield from hold(env, 0.0, 4, noise=noise)
            yield from goto(env, lambda: self._place(0.2), 0.0, tol=0.01, noise=noise)

    def script(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Grasp handle, pull, release; pick object, drop in drawer; grasp handle, push, release."""
        yield from self._open(env, noise)
        yield from pick(env, lambda: self.body_pos("object"), 0.12, 0.0, noise=noise)
        yield from self._place_inside(env, noise)
        yield from self._close(env, noise)
        while True:
            yield from hold(env, 0.0, 1, noise=noise)

    def replan_phase(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Next phase from the state: open the drawer, (re-)grasp the object, place it, release, close."""
        held = lambda: self.pinched("object")  # noqa: E731
        if self._inside():
            if self.pad_touch("object"):
                yield from hold(env, 0.0, 4, noise=noise)
                yield from goto(env, lambda: self._place(0.2), 0.0, tol=0.01, noise=noise)
            elif self.opening() >= 0.01:
                yield from self._close(env, noise)
            else:
                yield from hold(env, 0.0, 1, noise=noise)
        elif self.opening() < OPEN_ENOUGH and not held():
            # drawer (still or again) closed: grasp the handle and pull it open
            yield from self._open(env, noise)
        elif held():
            tcp = env.physics.tcp_pos()
            # up first (the script lifts 14 cm from the grasp), so the carry clears the drawer's walls
            yield from guarded(goto(env, np.array([tcp[0], tcp[1], max(tcp[2], 0.16)]), 1.0, tol=0.01, noise=noise),
                               held)
            yield from self._place_inside(env, noise, held)
        else:
            # (re-)grasp wherever the object is: open and rise above it first, then descend and pinch
            yield from pick(env, lambda: self.body_pos("object"), 0.12, 0.0, noise=noise, ok=held)
