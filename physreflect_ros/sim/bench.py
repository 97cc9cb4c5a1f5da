"""Throughput benchmarks: raw physics steps/s of the arm scene and expert control steps/s per task."""

from __future__ import annotations

import time
from typing import Any

import mujoco

from physreflect_ros.sim.env import make_env, make_expert
from physreflect_ros.sim.physics import N_SUBSTEPS, PHYSICS_DT, Physics, build_scene_xml
from physreflect_ros.sim.tasks import TASKS


def physics_rate(seconds: float = 1.0, xml: str | None = None) -> float:
    """Physics steps per second of a scene (default: the arm alone on the table), single thread."""
    phys = Physics(xml if xml is not None else build_scene_xml("arm_only", ""))
    phys.set_home()
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        mujoco.mj_step(phys.model, phys.data, nstep=500)
        n += 500
    return n / (time.perf_counter() - t0)


def task_rates(task: str, episodes: int = 2, seed: int = 0) -> dict[str, Any]:
    """Control and physics steps/s of env.step while the expert runs whole episodes (reset timed apart)."""
    env = make_env(task, seed)
    expert = make_expert(task)
    steps, step_time, t_all = 0, 0.0, time.perf_counter()
    for _ in range(episodes):
        env.reset()
        while True:
            action = expert.act(env)
            t0 = time.perf_counter()
            res = env.step(action)
            step_time += time.perf_counter() - t0
            steps += 1
            if res.done:
                break
    wall = time.perf_counter() - t_all
    ctrl = steps / step_time
    return {
        "control_steps_per_s": ctrl,
        "physics_steps_per_s": ctrl * N_SUBSTEPS,
        "realtime_factor": ctrl * N_SUBSTEPS * PHYSICS_DT,
        "episode_wall_s": wall / episodes,
        "episode_realtime_factor": steps * N_SUBSTEPS * PHYSICS_DT / wall,
    }


def run_bench(tasks: list[str] | None = None, episodes: int = 2) -> dict[str, Any]:
    """All figures: arm-only physics rate plus per-task rates."""
    out: dict[str, Any] = {"arm_only_physics_steps_per_s": physics_rate(), "tasks": {}}
    for t in tasks or list(TASKS):
        out["tasks"][t] = task_rates(t, episodes)
    return out
