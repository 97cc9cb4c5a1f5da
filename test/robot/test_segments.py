"""Planning a segment into joint targets without ROS: the round trip action -> joint targets -> FK, the
simulator's clamps (step sizes, workspace, velocity, ranges) named as the simulator names them, the
validation table, and the simulator's trajectory interface tracking a plan like the native controller."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.robot.contract import finger_position, gripper_command
from physreflect_ros.robot.errors import SegmentError
from physreflect_ros.robot.kinematics import ArmKinematics
from physreflect_ros.robot.segments import (
    SegmentLimits,
    check_segment,
    hold_plan,
    map_joints,
    plan_segment,
    quat_wxyz,
    wrench_in_base,
)
from physreflect_ros.sim.physics import mat_to_rpy, rotvec_from_mat, rpy_to_mat


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def home(kin: ArmKinematics) -> np.ndarray:
    return kin.home()


def _actions(rows: list[list[float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64)


def test_rpy_round_trip() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        rpy = rng.uniform([-3, -1.5, -3], [3, 1.5, 3])
        assert np.allclose(mat_to_rpy(rpy_to_mat(rpy)), rpy, atol=1e-12)


@pytest.mark.parametrize("rows", [
    [[0.02, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]] * 4,
    [[0.0, -0.03, 0.01, 0.0, 0.0, 0.1, 1.0], [0.01, 0.01, -0.02, 0.05, -0.05, 0.0, 0.5]],
    [[-0.01, 0.01, -0.01, 0.05, 0.0, -0.1, 0.0]] * 8,
])
def test_round_trip_action_joint_targets_fk(kin: ArmKinematics, home: np.ndarray, rows: list) -> None:
    acts = _actions(rows)
    plan = plan_segment(kin, home, acts, q_rest=home)
    assert plan.reasons == () and plan.ik_converged
    assert plan.positions.shape == (len(acts), 7)
    assert np.allclose(plan.times_s, 0.1 * np.arange(1, len(acts) + 1))
    # chaining the commanded deltas from the measured pose gives the targets' forward kinematics
    p, r = kin.fk(home)
    for i, a in enumerate(acts):
        p, r = p + a[:3], rpy_to_mat(a[3:6]) @ r
        fk_p, fk_r = kin.fk(plan.positions[i])
        assert np.linalg.norm(fk_p - p) < 2e-4 * (i + 1), (i, fk_p, p)
        assert np.linalg.norm(rotvec_from_mat(fk_r @ r.T)) < 2e-3 * (i + 1)
        assert np.allclose(plan.tcp_pos[i], fk_p) and np.allclose(plan.tcp_mat[i], fk_r)
    assert np.allclose(plan.applied, acts, atol=2e-4), np.abs(plan.applied - acts).max()
    assert np.array_equal(plan.gripper, acts[:, 6])


@pytest.mark.parametrize(("row", "reason"), [
    ([0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "dpos_range"),
    ([0.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.0], "drot_range"),
    ([0.0, 0.0, -0.05, 0.0, 0.0, 0.0, 0.0], "workspace"),
])
def test_clamps_are_named_and_applied_is_what_was_sent(kin: ArmKinematics, home: np.ndarray, row: list,
                                                      reason: str) -> None:
    limits = SegmentLimits(workspace_lo=(0.2, -0.5, 0.28))  # floor 2 cm under the home tcp
    plan = plan_segment(kin, home, _actions([row] * 2), limits=limits, q_rest=home)
    assert reason in plan.reasons and plan.clamped
    assert np.all(np.abs(plan.applied[:, :3]) <= 0.05 + 2e-4)
    assert np.all(np.abs(plan.applied[:, 3:6]) <= 0.3 + 2e-3)
    assert np.all(plan.tcp_pos[:, 2] >= 0.28 - 2e-4)


def test_velocity_and_joint_limits_hold(kin: ArmKinematics, home: np.ndarray) -> None:
    limits = SegmentLimits(velocity_scale=0.05)
    plan = plan_segment(kin, home, _actions([[0.05, 0.05, 0.0, 0.0, 0.0, 0.3, 0.0]] * 3), limits=limits,
                        q_rest=home)
    assert "joint_velocity" in plan.reasons
    steps = np.diff(np.vstack([home, plan.positions]), axis=0)
    assert np.all(np.abs(steps) <= kin.velocity_limits * 0.05 * 0.1 + 1e-12)
    # keep turning the tool about z (4.5 rad): joint7 runs into its range, never beyond, and the
    # other joints take over the rotation
    plan = plan_segment(kin, home, _actions([[0.0, 0.0, 0.0, 0.0, 0.0, 0.3, 0.0]] * 15), q_rest=home)
    assert np.all(plan.positions <= kin.upper - 0.01 + 1e-12) and np.all(plan.positions >= kin.lower + 0.01 - 1e-12)
    assert plan.positions[:, 6].min() < kin.lower[6] + 0.05, plan.positions[:, 6]
    assert plan.applied[-3:, 5].min() > 0.05  # still turning after joint7 reached its limit


def test_unreachable_segment_is_planned_finite_and_flagged(kin: ArmKinematics, home: np.ndarray) -> None:
    limits = SegmentLimits(workspace_hi=(2.0, 2.0, 2.0))
    plan = plan_segment(kin, home, _actions([[0.05, 0.0, 0.05, 0.0, 0.0, 0.0, 0.0]] * 20), limits=limits)
    assert "ik_unreachable" in plan.reasons and not plan.ik_converged
    assert np.all(np.isfinite(plan.positions))


def test_hold_plan_is_one_point_at_the_posture(kin: ArmKinematics, home: np.ndarray) -> None:
    plan = hold_plan(kin, home, 0.7)
    assert plan.positions.shape == (1, 7) and np.array_equal(plan.positions[0], home)
    assert plan.applied[0].tolist() == [0, 0, 0, 0, 0, 0, 0.7]


@pytest.mark.parametrize(("actions", "horizon", "dim", "execute", "needle"), [
    (np.zeros(14), 2, 6, 1, "action_dim"),
    (np.zeros(13), 2, 7, 1, "horizon*7"),
    (np.zeros(14), 2, 7, 3, "execute_steps"),
    (np.r_[np.zeros(6), np.nan, np.zeros(7)], 2, 7, 1, "NaN"),
    (np.r_[0.3, np.zeros(13)], 2, 7, 2, "out of range"),
    (np.r_[np.zeros(6), 1.5, np.zeros(7)], 2, 7, 1, "out of range"),
])
def test_check_segment_rejects(actions: np.ndarray, horizon: int, dim: int, execute: int, needle: str) -> None:
    acts, why = check_segment(actions, horizon, dim, execute)
    assert acts is None and needle in why, why


def test_check_segment_keeps_the_executed_rows() -> None:
    raw = np.arange(21, dtype=np.float64) * 1e-3
    acts, why = check_segment(raw, 3, 7, 2)
    assert why == "" and acts is not None and acts.shape == (2, 7) and np.array_equal(acts.ravel(), raw[:14])
    # a NaN in an action that is not executed does not matter
    raw[15] = np.nan
    acts, _ = check_segment(raw, 3, 7, 2)
    assert acts is not None


def test_bad_plan_input_and_limits_raise() -> None:
    kin = ArmKinematics()
    with pytest.raises(SegmentError, match="shape"):
        plan_segment(kin, np.zeros(7), np.zeros((2, 6)))
    with pytest.raises(SegmentError, match="measured posture"):
        plan_segment(kin, np.full(7, np.nan), np.zeros((1, 7)))
    with pytest.raises(SegmentError, match="velocity_scale"):
        SegmentLimits(velocity_scale=0.0)
    with pytest.raises(SegmentError, match="workspace"):
        SegmentLimits(workspace_lo=(1.0, 0.0, 0.0), workspace_hi=(0.5, 1.0, 1.0))


def test_helpers() -> None:
    names = ["b", "a", "c"]
    assert map_joints(names, [2.0, 1.0, 3.0], ("a", "b")).tolist() == [1.0, 2.0]
    assert map_joints(names, [2.0, 1.0], ("a",)) is None
    assert map_joints(names, [2.0, 1.0, 3.0], ("z",)) is None
    rot = rpy_to_mat(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(wrench_in_base(np.array([1.0, 0, 0]), np.array([0, 0, 2.0]), rot), [0, 1, 0, 0, 0, 2])
    assert np.allclose(wrench_in_base(np.array([1.0, 0, 0]), np.zeros(3), None)[:3], [1, 0, 0])
    w, x, y, z = quat_wxyz(rot)
    assert np.allclose([w, x, y, z], [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    for g in (0.0, 0.25, 1.0):
        assert gripper_command(finger_position(g)) == pytest.approx(g)


def test_simulator_tracks_a_plan_like_its_own_controller(kin: ArmKinematics) -> None:
    """The same +x/-z actions, as planned joint targets and through the native controller."""
    from physreflect_ros.sim.env import make_env

    acts = _actions([[0.02, 0.0, -0.01, 0.0, 0.0, 0.05, 0.0]] * 5 + [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] * 3)
    native = make_env("drawer_cycle", 5)
    for a in acts:
        native.step(a)
    traj = make_env("drawer_cycle", 5)
    start = traj.physics.tcp_pos()
    plan = plan_segment(kin, traj.physics.arm_q(), acts, q_rest=kin.home())
    applied = []
    for q, g in zip(plan.positions, plan.gripper, strict=True):
        res = traj.step_joint_targets(q, g)
        assert res.info["warnings"] == {}
        applied.append(res.info["action_applied"])
    moved = traj.physics.tcp_pos() - start
    assert np.allclose(moved, acts[:, :3].sum(axis=0), atol=0.01), moved
    # the native controller goes the same way but delivers less (about 2/3 of each delta: its deltas
    # are taken from the lagging measured pose, while a trajectory's targets are absolute)
    native_moved = native.physics.tcp_pos() - start
    cos = native_moved @ moved / (np.linalg.norm(native_moved) * np.linalg.norm(moved))
    assert cos > 0.95 and 0.4 < np.linalg.norm(native_moved) / np.linalg.norm(moved) < 1.0
    assert traj.gripper_cmd == 1.0 and traj.physics.gripper_opening() < 0.07
    # the reported applied deltas are relative to the measured pose, as the native controller's are
    assert np.all(np.isfinite(np.asarray(applied)))


def test_simulator_joint_targets_are_limited_and_validated() -> None:
    from physreflect_ros.sim.env import make_env
    from physreflect_ros.sim.errors import ActionError
    from physreflect_ros.sim.physics import JOINT_VEL_LIMIT

    env = make_env("drawer_cycle", 2)
    q0 = env.physics.arm_q()
    res = env.step_joint_targets(q0 + 1.0, 0.0)  # 1 rad per joint in 0.1 s: far beyond the velocity limits
    assert "joint_velocity" in res.clamp_reasons
    assert np.all(np.abs(env.physics.data.ctrl[env.physics.arm_act] - q0) <= JOINT_VEL_LIMIT / 10 + 1e-9)
    with pytest.raises(ActionError, match="shape"):
        env.step_joint_targets(np.zeros(6), 0.0)
    with pytest.raises(ActionError, match="NaN"):
        env.step_joint_targets(np.full(7, np.nan), 0.0)
