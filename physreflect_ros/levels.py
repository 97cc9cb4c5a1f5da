"""Disturbance level names, importable without the simulator (MuJoCo) or torch.

Must equal tuple(physreflect_ros.sim.disturbances.LEVELS) (test/sim/test_env.py checks it). The
argument parsers (cli) and the evaluation records (eval.records) read it; importing anything of
physreflect_ros.sim would load MuJoCo, so the names live here, on the floor below every folder.
"""

from __future__ import annotations

LEVEL_NAMES: tuple[str, ...] = ("none", "mild", "strong", "mild_noise", "strong_noise", "push")
