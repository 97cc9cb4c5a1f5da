"""Disturbance level names for argument parsers, without importing the simulator (MuJoCo) at parse time.

Defined in physreflect_ros/levels.py (eval.records reads them too, and eval may not import cli);
must equal tuple(physreflect_ros.sim.disturbances.LEVELS) (test/sim/test_env.py checks it).
"""

from physreflect_ros.levels import LEVEL_NAMES

__all__ = ["LEVEL_NAMES"]
