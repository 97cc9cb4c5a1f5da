"""Kinematics of the arm from its MJCF: forward kinematics, Jacobians and damped least-squares IK.

A kinematics-only copy of the arm: the arm MJCF compiled on its own (no table, no objects) into a
private MjData, evaluated with mj_kinematics / mj_jacSite. Nothing is simulated, so the same class
serves a real Panda (joint angles in, tool-centre-point pose out) and the simulator's arm, and the
bridge computes the very tcp pose the simulator reports. Units: rad, m; poses in the arm's base
frame (the MJCF world, where link0 sits).

IK (solve): iterated damped least squares, dq = J^T (J J^T + lambda^2 I)^-1 e, with e the 6-D pose
error (position m, rotation vector rad). Why each piece:
  - damping keeps steps bounded near singularities (stretched arm, aligned wrist axes), where the
    plain pseudo-inverse blows up;
  - a per-iteration joint-step bound keeps each step inside the region where the linearisation holds;
  - joints at a limit that the step would push further out are locked (their Jacobian column
    zeroed) and the step is recomputed, so the other six joints take over instead of the solver
    stalling against the limit;
  - one null-space pull toward a rest posture per solve (not per iteration) resolves the 7th degree
    of freedom slowly and predictably, as the simulator's own controller does.
An unreachable or singular target is not an error: the best posture found is returned with
converged=False and its residual, always finite and inside the joint ranges.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from physreflect_ros.robot.errors import KinematicsError
from physreflect_ros.sim.physics import (
    ARM_JOINTS,
    DEFAULT_ARM,
    HOME_TCP,
    JOINT_VEL_LIMIT,
    R_DOWN,
    rotvec_from_mat,
)

# the arm file is written for the scene's compiler settings (radians, limits from ranges)
_WRAPPER = """<mujoco model="arm_kinematics">
  <compiler angle="radian" autolimits="true"/>
  <include file="{arm}"/>
</mujoco>
"""
# posture the home solve starts from (elbow up, wrist down), as the simulator's
_HOME_SEED = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])


@dataclass(frozen=True)
class IKConfig:
    """Damped least-squares IK settings (units: rad, m)."""

    damping: float = 0.05  # lambda, in the units of the pose error (m, rad)
    max_iterations: int = 100
    pos_tolerance_m: float = 1e-4
    rot_tolerance_rad: float = 1e-3
    max_step_rad: float = 0.2  # largest joint change per iteration
    null_gain: float = 0.2  # fraction of (q_rest - q) pulled in the null space, once per solve
    joint_margin_rad: float = 0.01  # solutions stay this far inside the joint ranges

    def __post_init__(self) -> None:
        for name in ("damping", "pos_tolerance_m", "rot_tolerance_rad", "max_step_rad"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                msg = f"IKConfig.{name} must be a positive number, got {value!r}"
                raise KinematicsError(msg)
        if not (isinstance(self.max_iterations, int) and self.max_iterations >= 1):
            msg = f"IKConfig.max_iterations must be an int >= 1, got {self.max_iterations!r}"
            raise KinematicsError(msg)
        if not (np.isfinite(self.null_gain) and 0.0 <= self.null_gain <= 1.0):
            msg = f"IKConfig.null_gain must be in [0, 1], got {self.null_gain!r}"
            raise KinematicsError(msg)
        if not (np.isfinite(self.joint_margin_rad) and 0.0 <= self.joint_margin_rad < 0.2):
            msg = f"IKConfig.joint_margin_rad must be in [0, 0.2), got {self.joint_margin_rad!r}"
            raise KinematicsError(msg)


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve."""

    q: np.ndarray  # (n,) rad, inside the joint ranges (minus the margin)
    converged: bool
    iterations: int
    pos_error_m: float  # residual of the returned posture
    rot_error_rad: float
    at_limit: tuple[int, ...]  # indices of joints held at a range limit

    @property
    def reason(self) -> str:
        """'' when converged, else why not, with the residual."""
        if self.converged:
            return ""
        lim = f", joints {list(self.at_limit)} at their limits" if self.at_limit else ""
        return (f"not reached after {self.iterations} iterations: residual {self.pos_error_m:.4f} m, "
                f"{self.rot_error_rad:.4f} rad{lim}")


class ArmKinematics:
    """Forward kinematics, Jacobian and IK of the arm's joint chain (kinematics only, no dynamics)."""

    def __init__(
        self,
        mjcf_path: str | os.PathLike[str] | None = None,
        *,
        joints: tuple[str, ...] = ARM_JOINTS,
        tcp_site: str = "tcp",
        ft_site: str = "ft_site",
        velocity_limits: np.ndarray | None = None,
    ) -> None:
        arm = Path(mjcf_path) if mjcf_path else DEFAULT_ARM
        if not arm.is_file():
            msg = f"arm MJCF {str(arm)!r} does not exist"
            raise KinematicsError(msg)
        try:
            self.model = mujoco.MjModel.from_xml_string(_WRAPPER.format(arm=arm.resolve()))
        except ValueError as exc:
            msg = f"arm MJCF {str(arm)!r} does not compile: {exc}"
            raise KinematicsError(msg) from exc
        m = self.model
        try:
            ids = [m.joint(n).id for n in joints]
            self.tcp_id = m.site(tcp_site).id
            self.ft_id = m.site(ft_site).id
        except KeyError as exc:
            msg = f"arm MJCF {str(arm)!r} lacks {exc} (needs joints {list(joints)}, sites {tcp_site!r}, {ft_site!r})"
            raise KinematicsError(msg) from exc
        self.joints = tuple(joints)
        self.qadr = np.array([m.jnt_qposadr[i] for i in ids])
        self.dadr = np.array([m.jnt_dofadr[i] for i in ids])
        self.lower = m.jnt_range[ids, 0].copy()
        self.upper = m.jnt_range[ids, 1].copy()
        vel = JOINT_VEL_LIMIT if velocity_limits is None else np.asarray(velocity_limits, dtype=np.float64)
        if vel.shape != (len(ids),) or not np.all(vel > 0):
            msg = f"velocity_limits must be {len(ids)} positive values (rad/s), got {vel.tolist()}"
            raise KinematicsError(msg)
        self.velocity_limits = vel
        self.data = mujoco.MjData(m)
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))

    @property
    def n(self) -> int:
        """Number of joints in the chain."""
        return len(self.joints)

    # ---- forward kinematics ---------------------------------------------------------------------
    def _set(self, q: np.ndarray) -> None:
        qv = np.asarray(q, dtype=np.float64)
        if qv.shape != (self.n,) or not np.all(np.isfinite(qv)):
            msg = f"joint positions must be {self.n} finite values (rad), got {np.asarray(q).tolist()}"
            raise KinematicsError(msg)
        self.data.qpos[self.qadr] = qv
        mujoco.mj_kinematics(self.model, self.data)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-centre-point position (m) and 3x3 orientation in the base frame at posture q (rad)."""
        return self.site_pose(q, self.tcp_id)

    def site_pose(self, q: np.ndarray, site: int | str) -> tuple[np.ndarray, np.ndarray]:
        """Position (m) and 3x3 orientation of a site (id or name) at posture q (rad)."""
        sid = self.model.site(site).id if isinstance(site, str) else int(site)
        self._set(q)
        return self.data.site_xpos[sid].copy(), self.data.site_xmat[sid].reshape(3, 3).copy()

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """(6, n) tcp Jacobian at q: rows linear (m/rad), then angular (rad/rad), base frame."""
        self._set(q)
        mujoco.mj_comPos(self.model, self.data)
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.tcp_id)
        return np.vstack([self._jacp[:, self.dadr], self._jacr[:, self.dadr]])

    def manipulability(self, q: np.ndarray) -> float:
        """Yoshikawa manipulability sqrt(det(J J^T)); 0 at a singular posture."""
        jac = self.jacobian(q)
        return float(np.sqrt(max(0.0, np.linalg.det(jac @ jac.T))))

    def clip(self, q: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """q clipped into the joint ranges shrunk by margin (rad)."""
        return np.clip(np.asarray(q, dtype=np.float64), self.lower + margin, self.upper - margin)

    # ---- inverse kinematics ---------------------------------------------------------------------
    def pose_error(self, q: np.ndarray, target_pos: np.ndarray, target_mat: np.ndarray) -> np.ndarray:
        """6-D error of the tcp at q to a target: position (m), then rotation vector (rad), base frame."""
        pos, mat = self.fk(q)
        return np.concatenate([np.asarray(target_pos, dtype=np.float64) - pos, rotvec_from_mat(target_mat @ mat.T)])

    def solve(
        self,
        target_pos: np.ndarray,
        target_mat: np.ndarray,
        q_init: np.ndarray,
        q_rest: np.ndarray | None = None,
        config: IKConfig | None = None,
    ) -> IKResult:
        """Joint posture putting the tcp at a target pose, from q_init (damped least squares)."""
        cfg = config or IKConfig()
        tp = np.asarray(target_pos, dtype=np.float64)
        tm = np.asarray(target_mat, dtype=np.float64)
        if tp.shape != (3,) or tm.shape != (3, 3) or not (np.all(np.isfinite(tp)) and np.all(np.isfinite(tm))):
            msg = f"target must be a finite position (3,) and rotation (3, 3), got shapes {tp.shape}, {tm.shape}"
            raise KinematicsError(msg)
        lo, hi = self.lower + cfg.joint_margin_rad, self.upper - cfg.joint_margin_rad
        q = self.clip(q_init, cfg.joint_margin_rad)
        lam2 = cfg.damping**2
        eye6 = np.eye(6)

        def evaluate(qq: np.ndarray) -> tuple[float, np.ndarray, float, float, np.ndarray]:
            e = self.pose_error(qq, tp, tm)
            pe, re = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            # postures compare by the error in units of the tolerances, so m and rad weigh alike
            return pe / cfg.pos_tolerance_m + re / cfg.rot_tolerance_rad, qq.copy(), pe, re, e

        cur = evaluate(q)
        best = cur
        it = 0
        while it < cfg.max_iterations and not (best[2] <= cfg.pos_tolerance_m and best[3] <= cfg.rot_tolerance_rad):
            it += 1
            err = cur[4]
            jac = self.jacobian(q)
            locked = np.zeros(self.n, dtype=bool)
            for _ in range(self.n):
                j = np.where(locked, 0.0, 1.0) * jac
                inv = j.T @ np.linalg.inv(j @ j.T + lam2 * eye6)
                dq = inv @ err
                if it == 1 and q_rest is not None and cfg.null_gain > 0:
                    dq += (np.eye(self.n) - inv @ j) @ (cfg.null_gain * (np.asarray(q_rest, dtype=np.float64) - q))
                dq[locked] = 0.0
                push_out = ((q <= lo + 1e-9) & (dq < 0)) | ((q >= hi - 1e-9) & (dq > 0))
                if not np.any(push_out & ~locked):
                    break
                locked |= push_out
            step = float(np.max(np.abs(dq)))
            if step > cfg.max_step_rad:
                dq *= cfg.max_step_rad / step
            q = np.clip(q + dq, lo, hi)
            cur = evaluate(q)
            if cur[0] < best[0]:
                best = cur
        _, q_best, pe, re, _ = best
        at_limit = tuple(int(i) for i in np.where((q_best <= lo + 1e-6) | (q_best >= hi - 1e-6))[0])
        converged = pe <= cfg.pos_tolerance_m and re <= cfg.rot_tolerance_rad
        return IKResult(q_best, converged, it, pe, re, at_limit)

    def home(self, config: IKConfig | None = None) -> np.ndarray:
        """The simulator's home posture: tcp at HOME_TCP pointing down (the default rest posture)."""
        cfg = config or IKConfig(pos_tolerance_m=1e-7, rot_tolerance_rad=1e-7, max_iterations=300)
        return self.solve(HOME_TCP, R_DOWN, _HOME_SEED, config=cfg).q
