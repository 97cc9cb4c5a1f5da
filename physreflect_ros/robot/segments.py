"""An ActionSegment's Cartesian deltas -> joint targets a joint-trajectory controller can follow.

Actions are the simulator's (physreflect_ros/sim/physics.py): a_t = [dx, dy, dz] tcp displacement
(m, base frame), [droll, dpitch, dyaw] rotation (rad) about the base x, y, z axes applied as
R_target = Rz(dyaw) Ry(pitch) Rx(droll) R_tcp, and a gripper command in [0, 1] (0 open, 1 closed);
one action per control period (0.1 s). The simulator applies each delta to the measured pose at
the start of its step; a trajectory is planned before any of it runs, so action i is applied to
the pose of joint target i-1 (target -1: the measured posture) - what the arm reaches when it tracks.

The limits of the simulator's controller, in the same order: per-axis |dpos| <= 0.05 m and
|drot| <= 0.3 rad, gripper into [0, 1], the tcp target into a workspace box, IK, the joint step to
the velocity limits over one period, joint targets inside the ranges. Each clamp is named in
`reasons`, and `applied` holds the deltas the joint targets really amount to (from forward
kinematics), which is what the StepReport calls the applied actions.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import mujoco
import numpy as np

from physreflect_ros.robot.errors import SegmentError
from physreflect_ros.robot.kinematics import ArmKinematics, IKConfig
from physreflect_ros.sim.physics import MAX_DPOS, MAX_DROT, WORKSPACE_HI, WORKSPACE_LO, mat_to_rpy, rpy_to_mat

ACTION_DIM = 7
# bounds a command must respect to be executed at all (m, rad); tighter limits are clamped, not rejected
ACTION_LIMIT = np.array([0.2, 0.2, 0.2, 1.0, 1.0, 1.0], dtype=np.float64)


def check_segment(actions: np.ndarray, horizon: int, action_dim: int,
                  execute_steps: int) -> tuple[np.ndarray | None, str]:
    """The (execute_steps, 7) actions to run, or None and why the segment must be rejected."""
    if action_dim != ACTION_DIM:
        return None, f"action_dim must be {ACTION_DIM}, got {action_dim}"
    acts = np.asarray(actions, dtype=np.float64)
    if horizon < 1 or acts.size != horizon * ACTION_DIM:
        return None, f"expected horizon*7 = {horizon * ACTION_DIM} actions values, got {acts.size}"
    if not 1 <= execute_steps <= horizon:
        return None, f"execute_steps must be in 1..{horizon}, got {execute_steps}"
    acts = acts.reshape(horizon, ACTION_DIM)[:execute_steps]
    if not np.all(np.isfinite(acts)):
        return None, "actions contain NaN or inf"
    if np.any(np.abs(acts[:, :6]) > ACTION_LIMIT) or np.any((acts[:, 6] < -1e-6) | (acts[:, 6] > 1 + 1e-6)):
        return None, f"actions out of range (|delta| <= {ACTION_LIMIT.tolist()}, gripper in [0, 1])"
    return acts, ""


@dataclass(frozen=True)
class SegmentLimits:
    """Per-step limits of a planned segment (m, rad, s)."""

    control_period_s: float = 0.1
    max_dpos_m: float = MAX_DPOS
    max_drot_rad: float = MAX_DROT
    workspace_lo: tuple[float, ...] = tuple(float(x) for x in WORKSPACE_LO)  # tcp box in the base frame, m
    workspace_hi: tuple[float, ...] = tuple(float(x) for x in WORKSPACE_HI)
    velocity_scale: float = 1.0  # fraction of the joint velocity limits a trajectory may use
    joint_margin_rad: float = 0.01

    def __post_init__(self) -> None:
        for name in ("control_period_s", "max_dpos_m", "max_drot_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                msg = f"SegmentLimits.{name} must be a positive number, got {value!r}"
                raise SegmentError(msg)
        if not (np.isfinite(self.velocity_scale) and 0 < self.velocity_scale <= 1):
            msg = f"SegmentLimits.velocity_scale must be in (0, 1], got {self.velocity_scale!r}"
            raise SegmentError(msg)
        lo, hi = np.asarray(self.workspace_lo, dtype=np.float64), np.asarray(self.workspace_hi, dtype=np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(lo < hi):
            msg = f"SegmentLimits workspace must be lo < hi per axis (m), got {lo.tolist()} .. {hi.tolist()}"
            raise SegmentError(msg)
        if not 0 <= self.joint_margin_rad < 0.2:
            msg = f"SegmentLimits.joint_margin_rad must be in [0, 0.2), got {self.joint_margin_rad!r}"
            raise SegmentError(msg)


@dataclass
class TrajectoryPlan:
    """Joint targets for the actions of one segment, one point per control period."""

    positions: np.ndarray  # (n, joints) rad
    gripper: np.ndarray  # (n,) 0 open .. 1 closed
    times_s: np.ndarray  # (n,) time_from_start of each point, s
    tcp_pos: np.ndarray  # (n, 3) m: forward kinematics of each target (the Cartesian targets)
    tcp_mat: np.ndarray  # (n, 3, 3)
    applied: np.ndarray  # (n, 7) deltas the targets amount to, as the actions are defined
    reasons: tuple[str, ...] = field(default_factory=tuple)
    ik_converged: bool = True

    @property
    def clamped(self) -> bool:
        """At least one action was limited."""
        return bool(self.reasons)

    @property
    def duration_s(self) -> float:
        """Nominal duration of the trajectory, s."""
        return float(self.times_s[-1]) if len(self.times_s) else 0.0


def plan_segment(
    kin: ArmKinematics,
    q0: np.ndarray,
    actions: np.ndarray,
    *,
    limits: SegmentLimits | None = None,
    ik: IKConfig | None = None,
    q_rest: np.ndarray | None = None,
) -> TrajectoryPlan:
    """Plan (n, 7) finite actions from the measured posture q0 (rad) into n joint targets."""
    lim = limits or SegmentLimits()
    acts = np.asarray(actions, dtype=np.float64)
    q_prev = np.asarray(q0, dtype=np.float64)
    if acts.ndim != 2 or acts.shape[1] != ACTION_DIM or len(acts) < 1 or not np.all(np.isfinite(acts)):
        msg = f"actions must be finite with shape (n >= 1, 7), got shape {acts.shape}"
        raise SegmentError(msg)
    if q_prev.shape != (kin.n,) or not np.all(np.isfinite(q_prev)):
        msg = f"measured posture must be {kin.n} finite joint positions (rad), got {q_prev.tolist()}"
        raise SegmentError(msg)
    ik_cfg = ik or IKConfig(joint_margin_rad=lim.joint_margin_rad)
    lo_ws, hi_ws = np.asarray(lim.workspace_lo), np.asarray(lim.workspace_hi)
    box_lo = np.array([-lim.max_dpos_m] * 3 + [-lim.max_drot_rad] * 3 + [0.0])
    box_hi = np.array([lim.max_dpos_m] * 3 + [lim.max_drot_rad] * 3 + [1.0])
    vmax = kin.velocity_limits * lim.velocity_scale * lim.control_period_s
    reasons: list[str] = []
    n = len(acts)
    out_q = np.empty((n, kin.n))
    out_pos, out_mat = np.empty((n, 3)), np.empty((n, 3, 3))
    applied = np.empty((n, ACTION_DIM))
    converged = True
    p_ref, r_ref = kin.fk(q_prev)

    def note(reason: str) -> None:
        if reason not in reasons:
            reasons.append(reason)

    for i, raw in enumerate(acts):
        a = np.clip(raw, box_lo, box_hi)
        if np.any(a[:3] != raw[:3]):
            note("dpos_range")
        if np.any(a[3:6] != raw[3:6]):
            note("drot_range")
        if a[6] != raw[6]:
            note("gripper_range")
        p_target = np.clip(p_ref + a[:3], lo_ws, hi_ws)
        if np.any(p_target != p_ref + a[:3]):
            note("workspace")
        r_target = rpy_to_mat(a[3:6]) @ r_ref
        res = kin.solve(p_target, r_target, q_prev, q_rest=q_rest, config=ik_cfg)
        if not res.converged:
            converged = False
            note("ik_unreachable")
        dq = res.q - q_prev
        ratio = float(np.max(np.abs(dq) / vmax))
        if ratio > 1.0:
            dq /= ratio
            note("joint_velocity")
        q_cmd = q_prev + dq
        q_lim = kin.clip(q_cmd, lim.joint_margin_rad)
        if np.any(q_lim != q_cmd):
            note("joint_limit")
        pos, mat = kin.fk(q_lim)
        applied[i, :3] = pos - p_ref
        applied[i, 3:6] = mat_to_rpy(mat @ r_ref.T)
        applied[i, 6] = a[6]
        out_q[i], out_pos[i], out_mat[i] = q_lim, pos, mat
        q_prev, p_ref, r_ref = q_lim, pos, mat
    times = lim.control_period_s * np.arange(1, n + 1)
    return TrajectoryPlan(out_q, acts[:, 6].clip(0.0, 1.0), times, out_pos, out_mat, applied, tuple(reasons),
                          converged)


def hold_plan(kin: ArmKinematics, q0: np.ndarray, gripper: float, period_s: float = 0.1) -> TrajectoryPlan:
    """One point at the measured posture q0 (rad): stay where the arm is for one period."""
    q = np.asarray(q0, dtype=np.float64).reshape(1, -1)
    pos, mat = kin.fk(q[0])
    applied = np.zeros((1, ACTION_DIM))
    applied[0, 6] = gripper
    return TrajectoryPlan(q.copy(), np.array([float(gripper)]), np.array([period_s]), pos[None], mat[None], applied)


def map_joints(names: list[str] | tuple[str, ...], values: list[float] | np.ndarray,
               wanted: tuple[str, ...]) -> np.ndarray | None:
    """values reordered to `wanted` by name, or None when a wanted name is missing or sizes differ."""
    vals = np.asarray(values, dtype=np.float64)
    if len(vals) != len(names):
        return None
    index = {n: i for i, n in enumerate(names)}
    if any(w not in index for w in wanted):
        return None
    return np.array([vals[index[w]] for w in wanted])


def wrench_in_base(force: np.ndarray, torque: np.ndarray, sensor_rot: np.ndarray | None) -> np.ndarray:
    """(6,) force in the base frame (N) and torque in the sensor frame (N m), as ArmObservation holds them.

    sensor_rot is the base-from-sensor rotation (None: the force is already in the base frame).
    """
    f = np.asarray(force, dtype=np.float64)
    if sensor_rot is not None:
        f = np.asarray(sensor_rot, dtype=np.float64) @ f
    return np.concatenate([f, np.asarray(torque, dtype=np.float64)])


def quat_wxyz(mat: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a 3x3 rotation matrix (geometry_msgs order is x, y, z, w)."""
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(mat, dtype=np.float64).reshape(9))
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])
