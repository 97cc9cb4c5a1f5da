"""Physics of the arm: MJCF scene assembly, named handles, the differential-IK controller, save/restore.

Rates: physics timestep 0.002 s (500 Hz), control at 10 Hz (50 physics steps per action).
Action a_t in R^7 (OpenVLA-like): [dx, dy, dz] end-effector (tcp site) displacement in metres,
[droll, dpitch, dyaw] rotation in radians about the base-frame x, y, z axes (applied as
R_target = Rz(dyaw) Ry(dpitch) Rx(droll) R_tcp), and gripper command g in [0, 1] (0 = open 8 cm,
1 = closed; the finger servos saturate at 35 N so a closed command on an object is a bounded squeeze).
Deltas are relative to the *measured* tcp pose at the start of the step, so the controller keeps no
hidden target: when the hand is blocked by contact, the commanded displacement turns into a
force through the joint servos (an impedance), which is what press-fit and insertion rely on.

Clamping (reported per step in StepResult.clamped): per-axis |dpos| <= 0.05 m and |drot| <= 0.3 rad,
g to [0, 1], tcp target into a workspace box, joint step to the Panda velocity limits over one
control period, joint targets into the joint ranges.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from physreflect_ros.sim.errors import ConfigError, StateError

ASSETS = Path(__file__).resolve().parent / "assets"
DEFAULT_ARM = ASSETS / "panda_arm.xml"

PHYSICS_DT = 0.002
CONTROL_HZ = 10.0
N_SUBSTEPS = round(1.0 / (CONTROL_HZ * PHYSICS_DT))  # 50
# the joint-target ramp lasts the first RAMP_CHUNKS of N_CHUNKS chunks, so the servos see a smooth command
N_CHUNKS = 10
RAMP_CHUNKS = 5

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
ARM_ACTUATORS = tuple(f"act{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_left", "finger_right")
FINGER_ACTUATORS = ("act_finger_left", "act_finger_right")
FINGER_OPEN = 0.04  # m travel of each finger
# Panda joint velocity limits (rad/s)
JOINT_VEL_LIMIT = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])

MAX_DPOS = 0.05  # m per control step (0.5 m/s)
MAX_DROT = 0.3  # rad per control step
# workspace box of the tcp in the base frame (m); z floor keeps fingertips off the table
WORKSPACE_LO = np.array([0.20, -0.50, 0.012])
WORKSPACE_HI = np.array([0.85, 0.50, 0.60])

# canonical "pointing down" tcp orientation: approach z down, fingers close along world y
R_DOWN = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
HOME_TCP = np.array([0.45, 0.0, 0.30])

SCENE_TEMPLATE = """
<mujoco model="physreflect_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="1280" offheight="960" azimuth="180" elevation="-35"/>
    <quality shadowsize="1024"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35"/>
  </visual>
  <include file="{arm}"/>
  <default>
    <default class="fixture">
      <geom type="box" contype="1" conaffinity="1" condim="3" friction="0.6 0.005 0.0001" rgba="0.55 0.4 0.3 1"/>
    </default>
    <default class="object">
      <geom type="box" contype="1" conaffinity="1" condim="4" friction="1.0 0.01 0.0002" solref="0.01 1"
            solimp="0.95 0.99 0.001" density="400"/>
    </default>
    <default class="marker">
      <geom type="cylinder" contype="0" conaffinity="0" group="2" rgba="0.2 0.9 0.2 0.5"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.82 0.80 0.76" rgb2="0.76 0.74 0.70"
             width="256" height="256"/>
    <material name="tabletop" texture="grid" texrepeat="6 6"/>
{assets}
  </asset>
  <worldbody>
    <light pos="0.6 0.3 1.6" dir="-0.1 -0.2 -1" diffuse="0.45 0.45 0.45" castshadow="true"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.3 0.3 0.32 1" contype="0" conaffinity="0"/>
    <!-- the table top collides as a plane (analytic, fast contacts); the box is its visual -->
    <geom name="table_visual" type="box" pos="0.45 0 -0.02" size="0.6 0.65 0.02" material="tabletop"
          contype="0" conaffinity="0"/>
    <geom name="table" type="plane" pos="0.45 0 0" size="0.6 0.65 0.01" rgba="0 0 0 0" group="3"
          contype="1" conaffinity="1" condim="3" friction="0.6 0.005 0.0001"/>
    <camera name="overhead" pos="1.0 0 0.8" xyaxes="0 1 0 -0.83 0 0.55" fovy="50"/>
    <camera name="top" pos="0.5 0 1.3" xyaxes="0 -1 0 1 0 0" fovy="50"/>
    <camera name="front" pos="1.35 0 0.75" xyaxes="0 1 0 -0.5 0 0.85" fovy="45"/>
{bodies}
  </worldbody>
{extras}
</mujoco>
"""


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix of a unit quaternion (w, x, y, z)."""
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, dtype=np.float64))
    return out.reshape(3, 3)


def rpy_to_mat(rpy: np.ndarray) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll), base-frame (extrinsic) roll-pitch-yaw."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_rpy(rot: np.ndarray) -> np.ndarray:
    """Base-frame roll, pitch, yaw (rad) of a rotation matrix: the inverse of rpy_to_mat (|pitch| <= pi/2)."""
    r = np.asarray(rot, dtype=np.float64).reshape(3, 3)
    pitch = -np.arcsin(np.clip(r[2, 0], -1.0, 1.0))
    return np.array([np.arctan2(r[2, 1], r[2, 2]), pitch, np.arctan2(r[1, 0], r[0, 0])])


def rotvec_from_mat(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector (rad) of a rotation matrix."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=np.float64).reshape(9))
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def yaw_of(rot: np.ndarray) -> float:
    """Yaw (rad) of the tcp x axis around the base z axis, 0 at R_DOWN."""
    return float(np.arctan2(rot[1, 0], rot[0, 0]))


def build_scene_xml(task: str, bodies: str, extras: str = "", arm_path: str | os.PathLike[str] | None = None,
                    assets: str = "") -> str:
    """Scene MJCF text: the arm MJCF included, table, cameras, the task's bodies, extras and assets."""
    arm = Path(arm_path) if arm_path is not None else DEFAULT_ARM
    if not arm.is_file():
        msg = f"arm MJCF {str(arm)!r} does not exist"
        raise ConfigError(msg)
    return SCENE_TEMPLATE.format(task=task, dt=PHYSICS_DT, arm=arm.resolve(), bodies=bodies, extras=extras,
                                 assets=assets)


@dataclass
class ControlReport:
    """What the controller did in one step: clamp flags and reasons."""

    clamped: bool
    reasons: tuple[str, ...]
    action_applied: np.ndarray


class Physics:
    """MuJoCo model + data with named handles for the arm, its controller and state save/restore."""

    def __init__(self, xml: str, assets: dict[str, bytes] | None = None) -> None:
        try:
            self.model = mujoco.MjModel.from_xml_string(xml, assets or {})
        except ValueError as exc:
            msg = f"scene MJCF does not compile: {exc}"
            raise ConfigError(msg) from exc
        self.data = mujoco.MjData(self.model)
        m = self.model
        try:
            self.arm_qadr = np.array([m.joint(n).qposadr[0] for n in ARM_JOINTS])
            self.arm_dadr = np.array([m.joint(n).dofadr[0] for n in ARM_JOINTS])
            self.arm_act = np.array([m.actuator(n).id for n in ARM_ACTUATORS])
            self.finger_qadr = np.array([m.joint(n).qposadr[0] for n in FINGER_JOINTS])
            self.finger_act = np.array([m.actuator(n).id for n in FINGER_ACTUATORS])
            self.tcp_id = m.site("tcp").id
            self.hand_id = m.body("hand").id
            self.ft_force_adr = m.sensor("ft_force").adr[0]
            self.ft_torque_adr = m.sensor("ft_torque").adr[0]
            self.pad_ids = (m.geom("pad_left").id, m.geom("pad_right").id)
        except KeyError as exc:
            msg = f"arm MJCF breaks the naming contract of assets/panda_arm.xml: {exc}"
            raise ConfigError(msg) from exc
        self.joint_lo = m.jnt_range[[m.joint(n).id for n in ARM_JOINTS], 0].copy()
        self.joint_hi = m.jnt_range[[m.joint(n).id for n in ARM_JOINTS], 1].copy()
        # mass carried by the F/T sensor, so perception can remove the hand's own weight
        self.hand_subtree_mass = float(m.body_subtreemass[self.hand_id])
        self._jacp = np.zeros((3, m.nv))
        self._jacr = np.zeros((3, m.nv))
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION
        self.state_size = mujoco.mj_stateSize(m, self._state_spec)
        self.q_home = self._solve_home()
        # a private MjData for forward kinematics of commanded postures, so computing what a joint
        # target amounts to never touches the simulated state
        self._kin = mujoco.MjData(m)

    # ---- kinematics -------------------------------------------------------------------------
    def tcp_pos(self) -> np.ndarray:
        """Tool-centre-point position in the base frame (m)."""
        return self.data.site_xpos[self.tcp_id].copy()

    def tcp_mat(self) -> np.ndarray:
        """Tool-centre-point orientation as a 3x3 matrix."""
        return self.data.site_xmat[self.tcp_id].reshape(3, 3).copy()

    def arm_q(self) -> np.ndarray:
        """Arm joint positions (rad)."""
        return self.data.qpos[self.arm_qadr].copy()

    def gripper_opening(self) -> float:
        """Distance between the finger pads (m), 0 closed .. 0.08 open."""
        return float(self.data.qpos[self.finger_qadr].sum())

    def ft_wrench(self) -> np.ndarray:
        """Raw wrist force (N) and torque (N m) in the F/T site frame."""
        d = self.data.sensordata
        return np.concatenate(
            [d[self.ft_force_adr : self.ft_force_adr + 3], d[self.ft_torque_adr : self.ft_torque_adr + 3]]
        )

    def _jacobian(self) -> np.ndarray:
        mujoco.mj_jacSite(self.model, self.data, self._jacp, self._jacr, self.tcp_id)
        return np.vstack([self._jacp[:, self.arm_dadr], self._jacr[:, self.arm_dadr]])

    def _ik_step(self, err: np.ndarray, q: np.ndarray, q_rest: np.ndarray, damping: float = 0.03) -> np.ndarray:
        jac = self._jacobian()
        jjt = jac @ jac.T + (damping**2) * np.eye(6)
        dq = jac.T @ np.linalg.solve(jjt, err)
        # null-space pull toward the rest posture keeps the redundant elbow away from joint limits
        pinv = jac.T @ np.linalg.solve(jjt, np.eye(6))
        dq += (np.eye(7) - pinv @ jac) @ (0.2 * (q_rest - q))
        return dq

    def _solve_home(self) -> np.ndarray:
        """Joint posture putting the tcp at HOME_TCP pointing down (kinematics only)."""
        q = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 1.9, 0.785])
        d = self.data
        for _ in range(200):
            d.qpos[self.arm_qadr] = q
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_comPos(self.model, d)
            err = np.concatenate([HOME_TCP - self.tcp_pos(), rotvec_from_mat(R_DOWN @ self.tcp_mat().T)])
            if np.linalg.norm(err) < 1e-7:
                break
            q = np.clip(q + self._ik_step(err, q, q), self.joint_lo, self.joint_hi)
        return q

    # ---- control ----------------------------------------------------------------------------
    def set_home(self, gripper_open: bool = True) -> None:
        """Put the arm at the home posture at rest with servos holding it."""
        d = self.data
        d.qpos[self.arm_qadr] = self.q_home
        d.qvel[:] = 0.0
        d.ctrl[self.arm_act] = self.q_home
        f = FINGER_OPEN if gripper_open else 0.0
        d.qpos[self.finger_qadr] = f
        d.ctrl[self.finger_act] = f

    def compute_command(
        self, action: np.ndarray, workspace_lo: np.ndarray = WORKSPACE_LO, workspace_hi: np.ndarray = WORKSPACE_HI
    ) -> tuple[np.ndarray, float, ControlReport]:
        """Joint targets and finger target for an action (already finite, shape (7,)); clamps and reports."""
        reasons: list[str] = []
        a = np.array(action, dtype=np.float64)
        lo = np.array([-MAX_DPOS] * 3 + [-MAX_DROT] * 3 + [0.0])
        hi = np.array([MAX_DPOS] * 3 + [MAX_DROT] * 3 + [1.0])
        clipped = np.clip(a, lo, hi)
        if np.any(clipped[:3] != a[:3]):
            reasons.append("dpos_range")
        if np.any(clipped[3:6] != a[3:6]):
            reasons.append("drot_range")
        if clipped[6] != a[6]:
            reasons.append("gripper_range")
        a = clipped
        p = self.tcp_pos()
        rot = self.tcp_mat()
        p_target = p + a[:3]
        p_clamped = np.clip(p_target, workspace_lo, workspace_hi)
        if np.any(p_clamped != p_target):
            reasons.append("workspace")
        r_target = rpy_to_mat(a[3:6]) @ rot
        err = np.concatenate([p_clamped - p, rotvec_from_mat(r_target @ rot.T)])
        q = self.arm_q()
        dq = self._ik_step(err, q, self.q_home)
        q_lim = self._joint_step(q, dq, reasons)
        applied = a.copy()
        applied[:3] = p_clamped - p
        finger = FINGER_OPEN * (1.0 - a[6])
        return q_lim, finger, ControlReport(bool(reasons), tuple(reasons), applied)

    def _joint_step(self, q: np.ndarray, dq: np.ndarray, reasons: list[str]) -> np.ndarray:
        """The joint targets q + dq, the step scaled into the joint velocity limits of one control
        period and the targets into the joint ranges; appends joint_velocity / joint_limit to reasons."""
        vmax = JOINT_VEL_LIMIT / CONTROL_HZ
        ratio = float(np.max(np.abs(dq) / vmax))
        if ratio > 1.0:
            dq = dq / ratio
            reasons.append("joint_velocity")
        q_cmd = q + dq
        q_lim = np.clip(q_cmd, self.joint_lo + 0.01, self.joint_hi - 0.01)
        if np.any(q_lim != q_cmd):
            reasons.append("joint_limit")
        return q_lim

    def tcp_pose_at(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool-centre-point position (m) and 3x3 orientation at arm posture q (rad), kinematics only."""
        self._kin.qpos[self.arm_qadr] = q
        mujoco.mj_kinematics(self.model, self._kin)
        return self._kin.site_xpos[self.tcp_id].copy(), self._kin.site_xmat[self.tcp_id].reshape(3, 3).copy()

    def joint_command(self, q_target: np.ndarray, gripper: float) -> tuple[np.ndarray, float, ControlReport]:
        """Joint and finger targets for one trajectory point (finite, q_target shape (7,)); clamps and reports.

        The limits of compute_command: the joint step from the measured posture to the velocity
        limits over one control period, the targets into the joint ranges, the gripper into [0, 1].
        action_applied is the end-effector delta the clamped target amounts to, relative to the
        measured tcp pose, i.e. what compute_command reports for an action, so a step reads the same
        whichever interface commanded it.
        """
        reasons: list[str] = []
        g = float(np.clip(gripper, 0.0, 1.0))
        if g != gripper:
            reasons.append("gripper_range")
        q = self.arm_q()
        dq = np.asarray(q_target, dtype=np.float64) - q
        q_lim = self._joint_step(q, dq, reasons)
        pos, rot = self.tcp_pose_at(q_lim)
        applied = np.empty(7)
        applied[:3] = pos - self.tcp_pos()
        applied[3:6] = mat_to_rpy(rot @ self.tcp_mat().T)
        applied[6] = g
        return q_lim, FINGER_OPEN * (1.0 - g), ControlReport(bool(reasons), tuple(reasons), applied)

    def forward(self) -> None:
        """Recompute all derived quantities (kinematics, contacts, sensors) for the current state."""
        mujoco.mj_forward(self.model, self.data)

    # ---- state ------------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Full integration state (time, qpos, qvel, act, warmstart, ctrl, applied forces, ...)."""
        out = np.empty(self.state_size)
        mujoco.mj_getState(self.model, self.data, out, self._state_spec)
        return out

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from get_state and recompute derived quantities."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (self.state_size,):
            msg = f"physics state must have shape ({self.state_size},), got {state.shape}"
            raise StateError(msg)
        mujoco.mj_setState(self.model, self.data, state, self._state_spec)
        self.forward()

    def warnings(self) -> dict[str, int]:
        """Non-zero MuJoCo warning counters by name (instability, NaN, contact overflow, ...)."""
        out = {}
        for i in range(int(mujoco.mjtWarning.mjNWARNING)):
            n = int(self.data.warning[i].number)
            if n:
                out[mujoco.mjtWarning(i).name] = n
        return out

    def contact_force(self, i: int) -> np.ndarray:
        """Contact-frame force of contact i (normal first) in N."""
        f = np.zeros(6)
        mujoco.mj_contactForce(self.model, self.data, i, f)
        return f[:3]
