"""StateSpec, the layout of the abstract state s_t: defined in physreflect_ros/state_spec.py.

It lives on the floor below every folder (docs/layout.md) because the policy backends, which the
method imports, read it too; this module keeps the name core.state_spec that the method and its
callers import.
"""

from __future__ import annotations

from physreflect_ros.state_spec import StateSpec, StateSpecError

__all__ = ["StateSpec", "StateSpecError"]
