"""Frozen perception front-end P: observation history + instruction -> abstract state s_t (float32).

The layout is identical for all five tasks (STATE_SPEC, 49 dims; it is defined with TASK_NAMES and
MAX_STAGES in physreflect_ros/state_spec.py, on the floor below every folder, and re-exported here),
so one forward/inverse model can serve every task; unused object slots are zeros with presence flag 0.
Fields (base frame, SI units):
  ee_pos       tcp position x, y, z (m)
  ee_rot6      first two columns of the tcp rotation matrix (unitless, continuous, no wrap-around)
  ee_vel       tcp velocity from the last two observations (m/s)
  gripper      pad opening (m, 0..0.08), last gripper command (0 open .. 1 closed)
  obj0 / obj1  object position minus tcp (m), object position minus its goal (m), presence flag
               obj0 is the manipulated object; obj1 the second entity (distractor, handle, lid, socket)
  articulation normalized drawer opening / lid angle / press depth in [0, 1], presence flag
  wrench       wrist force (N) in the base frame and torque (N m) in the sensor frame, hand weight tared
  stage        progress (completed stages / stage count), one-hot of the current stage (6 slots)
  task         one-hot of the task named by the instruction (keyword match)
  grasp        1 when the gripper is closed on something near the tcp (heuristic from obs only)
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from physreflect_ros.sim.errors import SimError
from physreflect_ros.state_spec import MAX_STAGES, STATE_SPEC, TASK_NAMES

# instruction keywords -> task, checked in this order (every template of a task contains its keyword)
TASK_KEYWORDS = (
    ("drawer", "drawer_cycle"),
    ("lid", "lid_open"),
    ("slot", "shelf_insert"),
    ("assemble", "part_assembly"),
    ("container", "table_busy"),
)
HISTORY_LEN = 4  # observations P keeps (velocity needs two); the env and perception_state both use it


@dataclass(frozen=True)
class Obs:
    """One observation: proprioception, F/T, tracked object poses (noisy when sensor noise is on), stage."""

    step: int
    time: float
    task: str
    qpos: np.ndarray  # (7,) rad
    qvel: np.ndarray  # (7,) rad/s
    tcp_pos: np.ndarray  # (3,) m
    tcp_mat: np.ndarray  # (3, 3)
    gripper_opening: float  # m
    gripper_command: float  # 0..1
    wrench: np.ndarray  # (6,) force N (base frame), torque N m (sensor frame), tared
    objects: np.ndarray  # (2, 3) m, object positions (zeros where absent)
    goals: np.ndarray  # (2, 3) m, goal positions of the two slots
    present: np.ndarray  # (2,) 0/1
    articulation: float  # normalized, 0 when absent
    articulation_present: bool
    stage: int  # completed stages
    n_stages: int


def task_from_instruction(instruction: str) -> str | None:
    """Task named by an instruction (whole-word keyword match), None when none matches.

    Whole words: a substring match read "slide" as "lid" and labelled shelf_insert instructions
    as lid_open. Guidance appended to an instruction ("[token] text") never names a task keyword.
    """
    words = set(re.findall(r"[a-z]+", instruction.lower()))
    for word, task in TASK_KEYWORDS:
        if word in words:
            return task
    return None


def perceive(obs_history: Sequence[Obs], instruction: str) -> np.ndarray:
    """Abstract state s_t (float32, STATE_SPEC layout) from the observations so far and the instruction."""
    if len(obs_history) == 0:
        msg = "perceive needs at least one observation"
        raise SimError(msg)
    o = obs_history[-1]
    s = np.zeros(STATE_SPEC.dim, dtype=np.float64)
    s[STATE_SPEC.block("ee_pos")] = o.tcp_pos
    s[STATE_SPEC.block("ee_rot6")] = np.concatenate([o.tcp_mat[:, 0], o.tcp_mat[:, 1]])
    if len(obs_history) > 1:
        prev = obs_history[-2]
        dt = o.time - prev.time
        if dt > 0:
            s[STATE_SPEC.block("ee_vel")] = (o.tcp_pos - prev.tcp_pos) / dt
    s[STATE_SPEC.block("gripper")] = (o.gripper_opening, o.gripper_command)
    for k in range(2):
        if o.present[k] > 0:
            s[STATE_SPEC.block(f"obj{k}")] = np.concatenate(
                [o.objects[k] - o.tcp_pos, o.objects[k] - o.goals[k], [1.0]]
            )
    if o.articulation_present:
        s[STATE_SPEC.block("articulation")] = (o.articulation, 1.0)
    s[STATE_SPEC.block("wrench")] = o.wrench
    st = STATE_SPEC.block("stage")
    s[st.start] = o.stage / max(o.n_stages, 1)
    if o.stage < min(o.n_stages, MAX_STAGES):
        s[st.start + 1 + o.stage] = 1.0
    task = task_from_instruction(instruction)
    if task is not None:
        s[STATE_SPEC.block("task").start + TASK_NAMES.index(task)] = 1.0
    near = o.present[0] > 0 and float(np.linalg.norm(o.objects[0] - o.tcp_pos)) < 0.05
    s[STATE_SPEC.block("grasp")] = float(o.gripper_command > 0.5 and o.gripper_opening > 0.004 and near)
    return s.astype(np.float32)
