"""shelf_insert: insert a flat block into a narrow slot (2-3 mm clearance per side) on a shelf board."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from physreflect_ros.sim.tasks.base import (
    COLORS,
    Action,
    ExpertNoise,
    Task,
    TaskEnv,
    box,
    fmt,
    goto,
    hold,
    move_action,
)

RAIL_H = 0.05  # m, slot depth
RAIL_LEN = 0.07  # m, half length of the slot along y


class ShelfInsert(Task):
    """Stages: grasp, lift, align over the slot, insert to the bottom, release."""

    name = "shelf_insert"
    stages = ("grasp", "lift", "align", "insert", "release")
    max_steps = 230  # about 4x the expert's episode (median 58 steps), as for every task
    templates = (
        "insert the {color} block into the slot on the shelf",
        "slide the {color} plate down into the narrow slot of the shelf",
    )

    def sample(self, rng: np.random.Generator) -> None:
        """Shelf pose and height, clearance, block size/colour/pose."""
        self.shelf = np.array([rng.uniform(0.58, 0.63), rng.uniform(-0.1, 0.1), 0.0])
        self.board_z = rng.uniform(0.08, 0.12)
        self.obj_half = np.array([rng.uniform(0.014, 0.016), rng.uniform(0.028, 0.031), rng.uniform(0.043, 0.047)])
        self.clearance = rng.uniform(0.002, 0.003)  # per side
        side = rng.choice([-1.0, 1.0])
        self.obj0 = np.array([rng.uniform(0.42, 0.5), self.shelf[1] + side * rng.uniform(0.22, 0.26), self.obj_half[2]])
        self.color = str(rng.choice(list(COLORS)))

    def template_fields(self) -> dict[str, str]:
        """Block colour."""
        return {"color": self.color}

    def slot_center(self) -> np.ndarray:
        """World position of the slot bottom centre."""
        return self.shelf + np.array([0.0, 0.0, self.board_z])

    def bodies_xml(self) -> str:
        """Shelf (supports, board, back panel, two rails forming the slot) and the block."""
        zb = self.board_z
        gap = self.obj_half[0] + self.clearance
        col = 'rgba="0.6 0.45 0.3 1"'
        parts = [
            box("board", (0, 0, zb - 0.01), (0.08, 0.13, 0.01), extra=col),
            box("support_l", (0, 0.125, (zb - 0.02) / 2), (0.08, 0.005, (zb - 0.02) / 2), extra=col),
            box("support_r", (0, -0.125, (zb - 0.02) / 2), (0.08, 0.005, (zb - 0.02) / 2), extra=col),
            box("back", (0.085, 0, (zb + 0.15) / 2), (0.005, 0.13, (zb + 0.15) / 2), extra=col),
            box(
                "rail_front",
                (-gap - 0.01, 0, zb + RAIL_H / 2),
                (0.01, RAIL_LEN, RAIL_H / 2),
                extra='rgba="0.3 0.3 0.35 1"',
            ),
            box(
                "rail_back",
                (gap + 0.01, 0, zb + RAIL_H / 2),
                (0.01, RAIL_LEN, RAIL_H / 2),
                extra='rgba="0.3 0.3 0.35 1"',
            ),
        ]
        return (
            f'<body name="shelf" pos="{fmt(self.shelf)}">'
            + "\n".join(parts)
            + "</body>\n"
            + self.free_box("block", self.obj0, self.obj_half, self.color)
        )

    def movable_bodies(self) -> tuple[str, ...]:
        """The block."""
        return ("block",)

    def grasp_body(self) -> str | None:
        """The block."""
        return "block"

    def _bottom(self) -> float:
        return float(self.body_pos("block")[2] - self.obj_half[2])

    def misalignment(self) -> float:
        """Horizontal error of the block centre from the slot centre across the slot (x) (m)."""
        return float(abs(self.body_pos("block")[0] - self.shelf[0]))

    def _upright(self) -> bool:
        return bool(self.body_mat("block")[2, 2] > 0.98)

    def stage_done(self, k: int) -> bool:
        """grasp; lift 5 cm; align over slot; insert to within 8 mm of the bottom; release seated."""
        p = self.body_pos("block")
        if k == 0:
            return self.pinched("block")
        if k == 1:
            return self.pinched("block") and self._bottom() > 0.05
        if k == 2:
            return (
                self.misalignment() < self.clearance + 0.002
                and abs(p[1] - self.shelf[1]) < 0.03
                and self._bottom() < self.board_z + RAIL_H + 0.03
            )
        inside = (
            self.misalignment() < self.clearance + 0.001 and abs(p[1] - self.shelf[1]) < RAIL_LEN - self.obj_half[1]
        )
        if k == 3:
            return inside and self._bottom() < self.board_z + 0.008
        return inside and self._bottom() < self.board_z + 0.005 and self._upright() and not self.pad_touch("block")

    def failed(self) -> bool:
        """Block off the table."""
        return self.off_table("block")

    def object_slots(self) -> list[tuple[np.ndarray, np.ndarray] | None]:
        """Block -> seated in the slot; no second object."""
        return [(self.body_pos("block"), self.slot_center() + np.array([0, 0, self.obj_half[2]])), None]

    def diagnostics(self) -> dict[str, float]:
        """Slot misalignment, depth left and tilt."""
        return {
            "misalignment": self.misalignment(),
            "depth_left": self._bottom() - self.board_z,
            "tilt": float(np.arccos(np.clip(self.body_mat("block")[2, 2], -1, 1))),
        }

    def script(self, env: TaskEnv, noise: ExpertNoise) -> Iterator[Action]:
        """Pick the block by its top, carry over the slot, servo the block (not the tcp) onto the slot axis, lower."""
        top = lambda dz: self.body_pos("block") + np.array([0, 0, self.obj_half[2] + dz])  # noqa: E731
        yield from goto(env, lambda: top(0.1), 0.0, tol=0.01, noise=noise)
        yield from goto(env, lambda: top(-0.02), 0.0, tol=0.004, speed=0.03, noise=noise)
        yield from hold(env, 1.0, 4, noise=noise)
        yield from goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.12]), 1.0, tol=0.01, noise=noise)
        hover = self.board_z + RAIL_H + 0.02  # block bottom height above the slot mouth

        def aligned_tcp(bottom: float) -> np.ndarray:
            # in-hand offset of the block is compensated: move the tcp so the block lands on the slot axis
            off = self.body_pos("block") - env.physics.tcp_pos()
            return np.array([self.shelf[0], self.shelf[1], bottom + self.obj_half[2]]) - off

        yield from goto(env, lambda: aligned_tcp(hover + 0.06), 1.0, tol=0.01, noise=noise)
        yield from goto(env, lambda: aligned_tcp(hover), 1.0, tol=0.002, speed=0.02, max_steps=20, noise=noise)
        for _ in range(14):
            if self._bottom() < self.board_z + 0.003:
                break
            yield move_action(env, aligned_tcp(self.board_z - 0.004), 1.0, speed=0.012, noise=noise)
        yield from hold(env, 0.0, 4, noise=noise)
        yield from goto(env, env.physics.tcp_pos() + np.array([0, 0, 0.12]), 0.0, tol=0.01, noise=noise)
        while True:
            yield from hold(env, 0.0, 1, noise=noise)
