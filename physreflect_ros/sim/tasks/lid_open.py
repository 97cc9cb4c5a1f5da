"""lid_open: swing a hinged container lid open by its fin handle, take the object out, close the lid."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from physreflect_ros.sim.physics import Physics, rpy_to_mat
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
)

OPEN_STOP = 1.85  # rad, hinge stop past vertical: an opened lid rests there under gravity
FIN_LOCAL = np.array([-0.118, 0.0, 0.027])  # grasp point of the fin in the lid (hinge) frame
BOX_HALF = (0.06, 0.07)  # inner half sizes of the container
WALL = 0.008
HEIGHT = 0.08


class LidOpen(Task):
    """Stages: open the lid, grasp the object inside, place it on the goal mark, close the lid."""

    name = "lid_open"
    stages = ("open_lid", "grasp_object", "retrieve", "close_lid")
    # about 4x the expert's episode (median 151 steps), the rule for every task (Task.max_steps); at
    # 240 (1.6x) every base failure was a timeout and successes took up to 233 steps (models/README.md)
    max_steps = 600
    templates = (
        "open the lid, take out the {color} block, put it on the green mark and close the lid",
        "lift the lid of the box, retrieve the {color} cube onto the mark, then close the lid",
    )

    def sample(self, rng: np.random.Generator) -> None:
        """Container pose, object size/colour, goal mark."""
        self.center = np.array([rng.uniform(0.52, 0.58), rng.uniform(-0.1, 0.1), 0.0])
        self.obj_half = np.array([rng.uniform(0.018, 0.021)] * 2 + [rng.uniform(0.028, 0.032)])
        side = rng.choice([-1.0, 1.0])
        self.goal = np.array([rng.uniform(0.42, 0.48), self.center[1] + side * rng.uniform(0.19, 0.23), 0.0])
        self.color = str(rng.choice([c for c in COLORS if c != "green"]))
        self.box_color = rng.uniform(0.3, 0.6, 3)
        self.hinge = self.center + np.array([BOX_HALF[0] + WALL, 0.0, HEIGHT + 0.005])

    def template_fields(self) -> dict[str, str]:
        """Object colour."""
        return {"color": self.color}

    def bodies_xml(self) -> str:
        """Container, lid on a hinge with a fin handle, object inside, goal mark."""
        col = f'rgba="{fmt(self.box_color)} 1"'
        obj = self.center + np.array([0, 0, WALL + self.obj_half[2]])
        lid = (
            f'<body name="lid" pos="{fmt(self.hinge)}">'
            f'<joint name="lid_hinge" type="hinge" axis="0 1 0" range="0 {OPEN_STOP}" damping="0.15" '
            'frictionloss="0.02" armature="0.002"/>'
            + box("lid_plate", (-0.074, 0, 0), (0.074, BOX_HALF[1] + WALL, 0.005), extra=f'{col} density="500"')
            + box(
                "lid_fin",
                (FIN_LOCAL[0], 0, 0.02),
                (0.02, 0.0075, 0.015),
                extra='rgba="0.2 0.2 0.22 1" density="500" friction="1.2 0.01 0.0002"',
            )
            + "</body>"
        )
        return (
            f'<body name="container" pos="{fmt(self.center)}">'
            + open_box("box", BOX_HALF, HEIGHT, WALL, 0.0, extra=col)
            + "</body>\n"
            + lid
            + "\n"
            + self.free_box("object", obj, self.obj_half, self.color)
            + "\n"
            f'<body name="goal_mark" pos="{fmt(self.goal + np.array([0, 0, 0.001]))}">'
            '<geom class="marker" size="0.035 0.001"/></body>'
        )

    def extras_xml(self) -> str:
        """The lid's hinge side never touches the back wall (the hinge joint holds it)."""
        return '<contact><exclude body1="container" body2="lid"/></contact>'

    def bind(self, physics: Physics) -> None:
        """Hinge handle."""
        super().bind(physics)
        self.hinge_adr = physics.model.joint("lid_hinge").qposadr[0]

    def angle(self) -> float:
        """Lid angle (rad), 0 closed."""
        return float(self.physics.data.qpos[self.hinge_adr])

    def fin_point(self, angle: float | None = None) -> np.ndarray:
        """World grasp point of the fin at a lid angle (current angle by default)."""
        a = self.angle() if angle is None else angle
        return self.hinge + rpy_to_mat(np.array([0.0, a, 0.0])) @ FIN_LOCAL

    def movable_bodies(self) -> tuple[str, ...]:
        """Object and lid."""
        return ("object", "lid")

    def push_bodies(self) -> tuple[str, ...]:
        """The object and the articulated part."""
        return ("object", "lid")

    def grasp_body(self) -> str | None:
        """The object."""
        return "object"

    def _at_goal(self) -> bool:
        p = self.body_pos("object")
        return bool(np.linalg.norm(p[:2] - self.goal[:2]) < 0.035 and p[2] < self.obj_half[2] + 0.01)

    def _in_box(self) -> bool:
        rel = self.body_pos("object") - self.center
        return bool(abs(rel[0]) < BOX_HALF[0] + WALL and abs(rel[1]) < BOX_HALF[1] + WALL and rel[2] < HEIGHT)

    def stage_done(self, k: int) -> bool:
        """open: > 1.2 rad; grasp: object pinched and lifted; retrieve: on the mark, released; close: < 0.06 rad."""
        if k == 0:
            return self.angle() > 1.2
        if k == 1:
            return self.pinched("object") and self.body_pos("object")[2] > WALL + self.obj_half[2] + 0.03
        if k == 2:
            return self._at_goal() and not self.pad_touch("object")
        return self.angle() < 0.06 and self._at_goal()

    def failed(self) -> bool:
        """Object off the table."""
        return self.off_table("object")

    def object_slots(self) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Object -> goal mark; fin -> its closed position."""
        return [
            (self.body_pos("object"), self.goal + np.array([0, 0, self.obj_half[2]])),
            (self.fin_point(), self.fin_point(0.0)),
        ]

    def articulation(self) -> float | None:
        """Lid angle over the stop angle."""
        return self.angle() / OPEN_STOP

    def diagnostics(self) -> dict[str, float]:
        """Fin misalignment (tcp to fin grasp point) and lid angle."""
        return {
            "misalignment": float(np.linalg.norm(self.physics.tcp_pos() - self.fin_point())),
            "lid_angle": self.angle(),
        }

    def _arc(self, env: TaskEnv, a0: float, a1: float, n: int, noise: ExpertNoise) -> Iterator[Action]:
        # follow the fin's circle around the hinge; the pinch lets the fin pivot between the pads
        for a in np.linspace(a0, a1, n):
            yield from goto(env, self.fin_point(float(a)), 1.0, tol=0.008, max_steps=3, speed=0.04, noise=noise)

    def _swing(
        self, env: TaskEnv, noise: ExpertNoise, start: Callable[[], float], end: float, pinch_tol: float,
        *, track: bool = True,
    ) -> Iterator[Action]:
        # pinch the fin from above, swing the lid along its arc from start() to end, let go and rise;
        # track=False aims the approach at where the fin was when it began, as the script's opening
        # always did (the fin moves by ~1e-9 m meanwhile, and the recorded data came from that)
        up = np.array([0, 0, 0.08])
        approach = (lambda: self.fin_point() + up) if track else self.fin_point() + up
        yield from goto(env, approach, 0.0, tol=0.01, noise=noise)
        yield from goto(env, self.fin_point, 0.0, tol=pinch_tol, speed=0.03, noise=noise)
        yield from hold(env, 1.0, 3, noise=noise)
        yield from self._arc(env, start(), end, 16, noise)
        yield from hold(env, 0.0, 3, noise=noise)
        yield from goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.1]), 0.0, tol=0.01, noise=noise)

    def _place_on_mark(self, env: TaskEnv, noise: ExpertNoise,
                       ok: Callable[[], bool] = lambda: True) -> Iterator[Action]:
        # carry over the mark, lower, let go and rise; the carry is abandoned once ok() fails (a drop)
        yield from guarded(goto(env, self.goal + np.array([0, 0, 0.15]), 1.0, tol=0.01, noise=noise), ok)
        low = self.goal + np.array([0, 0, 0.012 + 2 * self.obj_half[2] - 0.02])
        yield from guarded(goto(env, low, 1.0, tol=0.006, speed=0.025, noise=noise), ok)
        if ok():
            yield from hold(env, 0.0, 4, noise=noise)
            yield from goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.12]), 0.0, tol=0.01, noise=noise)

    def script(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Pinch fin, swing lid open along its arc, release; pick object onto mark; pinch fin, swing closed."""
        yield from self._swing(env, noise, lambda: 0.1, OPEN_STOP - 0.05, 0.004, track=False)
        yield from pick(env, lambda: self.body_pos("object"), 0.2, 0.01, noise=noise)
        yield from self._place_on_mark(env, noise)
        yield from self._swing(env, noise, lambda: self.angle() - 0.1, -0.05, 0.005)
        while True:
            yield from hold(env, 0.0, 1, noise=noise)

    def replan_phase(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Next phase from the state: open the lid, (re-)grasp the object, carry it, release, close the lid."""
        held = lambda: self.pinched("object")  # noqa: E731
        if self._at_goal():
            if self.pad_touch("object"):
                # resting on the mark, still in the fingers: let go and rise
                yield from hold(env, 0.0, 4, noise=noise)
                yield from goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.12]), 0.0, tol=0.01, noise=noise)
            elif self.angle() >= 0.06:
                yield from self._swing(env, noise, lambda: self.angle() - 0.1, -0.05, 0.005)
            else:
                yield from hold(env, 0.0, 1, noise=noise)
        elif held() and self.angle() > 1.0:
            tcp = env.physics.tcp_pos()
            # lift clear of the box walls first (the script lifts 14 cm from the grasp, to ~0.22 m)
            yield from guarded(goto(env, np.array([tcp[0], tcp[1], max(tcp[2], 0.22)]), 1.0, tol=0.01, noise=noise),
                               held)
            yield from self._place_on_mark(env, noise, held)
        elif self.angle() < 1.2 and self._in_box():
            # lid (still or again) closed over the object: swing it open from where it is
            yield from self._swing(env, noise, lambda: self.angle() + 0.1, OPEN_STOP - 0.05, 0.004)
        else:
            # (re-)grasp wherever the object is: open and rise above it first, then descend and pinch
            yield from pick(env, lambda: self.body_pos("object"), 0.2, 0.01, noise=noise, ok=held)
