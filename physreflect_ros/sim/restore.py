"""Restorable simulator for corrective rollouts (D_ref): restore a recorded step, then step from it.

`SimRestorer` implements core.corrective.CorrectionSim on top of Env.get_sim_state/set_sim_state:
`restore(task, sim_state, disturbances)` puts the arm and the scene back where a recorded step
started (bit for bit: the scene, the model disturbances and every per-step disturbance draw are
functions of the episode seed stored in the state), and `step(action)` runs one control period and
returns what the corrective search needs. One Env is kept per (task, disturbance level); restoring
a state of another episode rebuilds only that Env's scene.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from physreflect_ros.core.corrective import SimStep
from physreflect_ros.sim.env import Env, make_env


class SimRestorer:
    """core.corrective.CorrectionSim over the MuJoCo tasks."""

    def __init__(self) -> None:
        self._envs: dict[tuple[str, str], Env] = {}
        self._env: Env | None = None

    def restore(self, task: str, sim_state: np.ndarray, disturbances: str) -> np.ndarray:
        """Put the simulator in a recorded state; returns the abstract state seen from it."""
        key = (task, disturbances or "none")
        env = self._envs.get(key)
        if env is None:
            # the construction seed does not matter: set_sim_state rebuilds the recorded episode's scene
            env = make_env(task, 0, disturbances or "none")
            self._envs[key] = env
        env.set_sim_state(np.asarray(sim_state, dtype=np.float64))
        self._env = env
        return env.abstract_state()

    def step(self, action: np.ndarray) -> SimStep:
        """One control period (0.1 s) from the restored state."""
        env = self._env
        if env is None:
            msg = "step() before restore()"
            raise RuntimeError(msg)
        before = env.completed
        out = env.step(np.asarray(action, dtype=np.float64))
        info: dict[str, Any] = out.info
        return SimStep(
            state=env.abstract_state(),
            applied=np.asarray(info["action_applied"], dtype=np.float32),
            stage_advanced=env.completed > before,
            failed=bool(info.get("failed", False)),
            done=bool(out.done),
            success=bool(out.success),
            diagnostics={k: float(v) for k, v in info["diagnostics"].items()
                         if isinstance(v, bool | int | float | np.integer | np.floating)},
        )
