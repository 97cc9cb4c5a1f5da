"""Disturbance level names for argument parsers, without importing the simulator (MuJoCo) at parse time.

Must equal tuple(physreflect_ros.sim.disturbances.LEVELS) (test/sim/test_env.py checks it).
"""

LEVEL_NAMES: tuple[str, ...] = ("none", "mild", "strong", "mild_noise", "strong_noise", "push")
