"""table_busy: pick the named target out of clutter and place it into a container, knocking nothing over."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from physreflect_ros.sim.physics import Physics
from physreflect_ros.sim.tasks.base import (
    COLORS,
    Action,
    ExpertNoise,
    Task,
    TaskEnv,
    fmt,
    goto,
    hold,
    open_box,
    set_down,
)

N_CLUTTER = 3
KNOCK_DIST = 0.05  # m: a distractor moved further than this counts as knocked
FLOOR = 0.008  # m, container floor thickness (open_box wall)


class TableBusy(Task):
    """Stages: grasp the target, lift it clear of the clutter, carry it over the container, place it."""

    name = "table_busy"
    stages = ("grasp", "lift", "transport", "place")
    max_steps = 200  # about 4x the expert's episode (median 50 steps), as for every task
    templates = (
        "put the {color} block into the container",
        "clear the {color} block off the cluttered table and drop it in the container",
        "pick up the {color} cube and place it in the container without knocking anything over",
    )

    def sample(self, rng: np.random.Generator) -> None:
        """Container on one side, target among clutter on the other."""
        side = rng.choice([-1.0, 1.0])
        self.container = np.array([rng.uniform(0.5, 0.6), side * rng.uniform(0.2, 0.26), 0.0])
        self.cont_inner = 0.065
        self.target = np.array([rng.uniform(0.45, 0.58), -side * rng.uniform(0.02, 0.12), 0.0])
        self.target_half = np.array([rng.uniform(0.018, 0.022), rng.uniform(0.018, 0.022), rng.uniform(0.022, 0.028)])
        self.target[2] = self.target_half[2]
        colors = list(rng.permutation(list(COLORS)))
        self.color = str(colors[0])
        self.clutter: list[tuple[np.ndarray, np.ndarray, str]] = []
        placed = [self.target]
        k = 0
        # rejection-sample clutter around the target, clear of the finger sweep (y) and each other
        while len(self.clutter) < N_CLUTTER and k < 500:
            k += 1
            ang = rng.uniform(0, 2 * np.pi)
            r = rng.uniform(0.085, 0.14)
            p = self.target + np.array([r * np.cos(ang), r * np.sin(ang), 0.0])
            if abs(np.sin(ang)) > 0.8 and r < 0.11:
                continue
            if not (0.35 < p[0] < 0.68) or any(np.linalg.norm((p - q)[:2]) < 0.075 for q in placed):
                continue
            if np.linalg.norm((p - self.container)[:2]) < 0.14:
                continue
            half = np.array([rng.uniform(0.016, 0.024), rng.uniform(0.016, 0.024), rng.uniform(0.02, 0.035)])
            p[2] = half[2]
            self.clutter.append((p, half, str(colors[1 + len(self.clutter)])))
            placed.append(p)

    def template_fields(self) -> dict[str, str]:
        """Target colour."""
        return {"color": self.color}

    def bodies_xml(self) -> str:
        """Container (static), target and clutter (free boxes)."""
        parts = [
            f'<body name="container" pos="{fmt(self.container)}">'
            + open_box(
                "container", (self.cont_inner, self.cont_inner), 0.05, FLOOR, 0.0, extra='rgba="0.35 0.35 0.4 1"'
            )
            + "</body>"
        ]
        parts.append(self.free_box("target", self.target, self.target_half, self.color))
        for i, (p, h, c) in enumerate(self.clutter):
            parts.append(self.free_box(f"clutter{i}", p, h, c))
        return "\n".join(parts)

    def bind(self, physics: Physics) -> None:
        """Remember the clutter's initial poses (knock detection)."""
        super().bind(physics)
        self.clutter0 = [self.body_pos(f"clutter{i}") for i in range(len(self.clutter))]
        if not hasattr(self, "_z0"):
            self._z0 = float(self.body_pos("target")[2])

    def movable_bodies(self) -> tuple[str, ...]:
        """Target and clutter."""
        return ("target", *(f"clutter{i}" for i in range(len(self.clutter))))

    def grasp_body(self) -> str | None:
        """The target."""
        return "target"

    def _in_container(self) -> bool:
        p = self.body_pos("target")
        d = np.abs(p[:2] - self.container[:2])
        return bool(np.all(d < self.cont_inner) and p[2] < 0.06)

    def knocked(self) -> list[int]:
        """Indices of clutter moved more than KNOCK_DIST from where they started."""
        out = []
        for i, p0 in enumerate(self.clutter0):
            p = self.body_pos(f"clutter{i}")
            if np.linalg.norm(p - p0) > KNOCK_DIST or self.off_table(f"clutter{i}"):
                out.append(i)
        return out

    def stage_done(self, k: int) -> bool:
        """grasp: pinched; lift: 4 cm up; transport: above container; place: inside, released."""
        p = self.body_pos("target")
        if k == 0:
            return self.pinched("target")
        if k == 1:
            return self.pinched("target") and p[2] > self._z0 + 0.04
        if k == 2:
            return bool(np.all(np.abs(p[:2] - self.container[:2]) < self.cont_inner))
        return self._in_container() and not self.pad_touch("target")

    def final_ok(self) -> bool:
        """No distractor knocked."""
        return not self.knocked()

    def failed(self) -> bool:
        """Target off the table."""
        return self.off_table("target")

    def object_slots(self) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Target -> container centre; nearest clutter -> its start pose."""
        tgt = self.body_pos("target")
        goal = self.container + np.array([0, 0, FLOOR + self.target_half[2]])
        slots: list[tuple[np.ndarray, np.ndarray] | None] = [(tgt, goal)]
        if self.clutter0:
            i = int(np.argmin([np.linalg.norm(p0 - tgt) for p0 in self.clutter0]))
            slots.append((self.body_pos(f"clutter{i}"), self.clutter0[i]))
        else:
            slots.append(None)
        return slots

    def slot_entities(self) -> list[str | None]:
        """The target, and the clutter block object_slots puts in slot 1 (nearest start pose to the target)."""
        if not self.clutter0:
            return ["target", None]
        tgt = self.body_pos("target")
        return ["target", f"clutter{int(np.argmin([np.linalg.norm(p0 - tgt) for p0 in self.clutter0]))}"]

    def entity_anchor(self, name: str) -> np.ndarray | None:
        """A clutter block's start pose: object_slots' choice of slot 1 and that slot's goal."""
        if name.startswith("clutter"):
            return self.clutter0[int(name[len("clutter"):])].copy()
        return None

    def diagnostics(self) -> dict[str, float]:
        """Clutter displacement and target-container misalignment."""
        disp = max(
            [float(np.linalg.norm(self.body_pos(f"clutter{i}") - p0)) for i, p0 in enumerate(self.clutter0)] or [0.0]
        )
        mis = float(np.linalg.norm(self.body_pos("target")[:2] - self.container[:2]))
        return {"clutter_max_displacement": disp, "misalignment": mis, "knocked": float(len(self.knocked()))}

    def script(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Top-down pick of the target, carry high, lower into the container, release, retreat."""

        def tgt() -> np.ndarray:
            return self.body_pos("target")

        above = lambda dz: tgt() + np.array([0, 0, dz])  # noqa: E731
        yield from goto(env, lambda: above(0.12), 0.0, tol=0.01, noise=noise)
        yield from goto(env, lambda: above(0.0), 0.0, tol=0.004, speed=0.03, noise=noise)
        yield from hold(env, 1.0, 4, noise=noise)
        lift = env.physics.tcp_pos() + np.array([0, 0, 0.14])
        yield from goto(env, lift, 1.0, tol=0.01, noise=noise)
        over = self.container + np.array([0, 0, 0.16])
        yield from goto(env, over, 1.0, tol=0.01, noise=noise)
        # rest the block on the container floor and let go there (set_down: not at a mid-air point)
        floor = self.container + np.array([0.0, 0.0, FLOOR])
        yield from set_down(env, tgt, float(self.target_half[2]), lambda: floor, noise=noise)
        yield from hold(env, 0.0, 4, noise=noise)
        yield from goto(env, self.container + np.array([0, 0, 0.2]), 0.0, tol=0.01, noise=noise)
        while True:
            yield from hold(env, 0.0, 1, noise=noise)
