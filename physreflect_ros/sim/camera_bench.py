"""The camera estimate against the simulator's truth (`physreflect bench perception`, whose help says how)."""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from physreflect_ros.perception.estimator import STATUSES
from physreflect_ros.sim.env import CAMERA_SIZE, Env
from physreflect_ros.sim.tasks import TASKS


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = (np.trace(a.T @ b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def _q(v: Sequence[float], q: float) -> float | None:
    return float(np.percentile(v, q)) if len(v) else None


def task_pose_errors(task: str, episodes: int, seed: int, *, size: tuple[int, int] = CAMERA_SIZE,
                     depth_noise: float = 0.0, shadows: bool = False,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Pose errors, status shares and per-frame costs of one task's camera estimates over expert episodes."""
    env = Env(task, seed, perception="camera", camera_size=size, depth_noise=depth_noise, shadows=shadows)
    pos: dict[str, list[float]] = {"fresh": [], "held": [], "occluded": []}
    rot: dict[str, list[float]] = {"fresh": [], "held": [], "occluded": []}
    status = dict.fromkeys(STATUSES, 0)
    slot_steps, slot_lost, frames = 0, 0, 0
    render_ms: list[float] = []
    percept_ms: list[float] = []
    try:
        for ep in range(episodes):
            if ep > 0:
                env.reset()
            expert = env.expert(np.random.default_rng([seed, ep]), noisy=True)
            done, steps = False, 0
            while not done:
                done = env.step(expert.act(env)).done
                steps += 1
                frames += 1
                assert env.camera_perception is not None
                render_ms.append(1e3 * env.render_s)
                percept_ms.append(1e3 * env.camera_perception.last_latency_s)
                data = env.physics.data
                for name, e in env.last_estimates.items():
                    status[e.status] += 1
                    if e.pos is not None and e.rot is not None:
                        pos[e.status].append(1e3 * float(np.linalg.norm(e.pos - data.body(name).xpos)))
                        rot[e.status].append(_angle_deg(e.rot, data.body(name).xmat.reshape(3, 3)))
                for name in env.task.slot_entities():
                    if name is not None:
                        slot_steps += 1
                        slot_lost += env.last_estimates[name].status == "lost"
            if progress is not None:
                progress(f"{task}: episode {ep + 1}/{episodes}, {steps} steps")
    finally:
        env.close()
    total = max(sum(status.values()), 1)
    out: dict[str, Any] = {
        "task": task, "episodes": episodes, "frames": frames,
        "status_share": {k: v / total for k, v in status.items()},
        "lost_slot_share": slot_lost / max(slot_steps, 1),
        "render_ms_median": _q(render_ms, 50), "perception_ms_median": _q(percept_ms, 50),
        "perception_ms_p95": _q(percept_ms, 95),
    }
    for st in ("fresh", "held", "occluded"):
        out[st] = {"n": len(pos[st]), "pos_mm_median": _q(pos[st], 50), "pos_mm_p95": _q(pos[st], 95),
                   "rot_deg_median": _q(rot[st], 50), "rot_deg_p95": _q(rot[st], 95)}
    return out


def run(tasks: Sequence[str], episodes: int, seed: int, **kw: Any) -> dict[str, Any]:
    """task_pose_errors for each task, with the settings and the wall time."""
    t0 = time.perf_counter()
    rows = [task_pose_errors(t, episodes, seed, **kw) for t in tasks]
    size = kw.get("size", CAMERA_SIZE)
    return {"settings": {"tasks": list(tasks), "episodes": episodes, "seed": seed, "width": size[0],
                         "height": size[1], "depth_noise": kw.get("depth_noise", 0.0),
                         "shadows": kw.get("shadows", False)},
            "tasks": rows, "wall_s": time.perf_counter() - t0}


def format_table(res: dict[str, Any]) -> str:
    """The per-task figures as a plain-text table."""
    def f(v: float | None, nd: int = 1) -> str:
        return "-" if v is None else f"{v:.{nd}f}"
    lines = ["task            in-view pos mm (med/p95)  rot deg (med/p95)  held pos mm (med/p95)  "
             "lost slot %  fresh %  detect ms (med/p95)  render ms"]
    for r in res["tasks"]:
        fr, he = r["fresh"], r["held"]
        lines.append(
            f"{r['task']:<15} {f(fr['pos_mm_median']):>9} / {f(fr['pos_mm_p95']):<12} "
            f"{f(fr['rot_deg_median']):>6} / {f(fr['rot_deg_p95']):<9} {f(he['pos_mm_median']):>9} / "
            f"{f(he['pos_mm_p95']):<10} {100 * r['lost_slot_share']:>10.1f} {100 * r['status_share']['fresh']:>8.1f} "
            f"{f(r['perception_ms_median']):>9} / {f(r['perception_ms_p95']):<8} {f(r['render_ms_median']):>9}")
    return "\n".join(lines)


ALL_TASKS = tuple(TASKS)
