"""Arm kinematics and damped least-squares IK without ROS: FK agrees with the simulator, the Jacobian
with finite differences; IK converges on reachable targets, stays inside the joint ranges, and
returns a finite best effort for unreachable and singular ones."""

from __future__ import annotations

import numpy as np
import pytest

from physreflect_ros.robot.errors import KinematicsError
from physreflect_ros.robot.kinematics import ArmKinematics, IKConfig
from physreflect_ros.sim.physics import Physics, build_scene_xml, rotvec_from_mat, rpy_to_mat

MARGIN = IKConfig().joint_margin_rad


@pytest.fixture(scope="module")
def kin() -> ArmKinematics:
    return ArmKinematics()


@pytest.fixture(scope="module")
def home(kin: ArmKinematics) -> np.ndarray:
    return kin.home()


def _pose_err(kin: ArmKinematics, q: np.ndarray, pos: np.ndarray, mat: np.ndarray) -> tuple[float, float]:
    e = kin.pose_error(q, pos, mat)
    return float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))


def test_fk_and_home_agree_with_the_simulator(kin: ArmKinematics, home: np.ndarray) -> None:
    phys = Physics(build_scene_xml("drawer_cycle", ""))
    assert np.allclose(home, phys.q_home, atol=1e-5), (home, phys.q_home)
    rng = np.random.default_rng(4)
    for _ in range(5):
        q = rng.uniform(kin.lower, kin.upper)
        pos, mat = kin.fk(q)
        sim_pos, sim_mat = phys.tcp_pose_at(q)
        assert np.allclose(pos, sim_pos, atol=1e-12) and np.allclose(mat, sim_mat, atol=1e-12)


def test_jacobian_matches_finite_differences(kin: ArmKinematics, home: np.ndarray) -> None:
    q = home + np.array([0.1, -0.2, 0.15, 0.3, -0.1, 0.2, 0.4])
    jac = kin.jacobian(q)
    p0, r0 = kin.fk(q)
    h = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        p1, r1 = kin.fk(q + dq)
        num = np.concatenate([(p1 - p0) / h, rotvec_from_mat(r1 @ r0.T) / h])
        assert np.allclose(jac[:, j], num, atol=1e-5), (j, jac[:, j], num)


@pytest.mark.parametrize(("dpos", "drpy"), [
    ((0.0, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((0.05, 0.0, 0.0), (0.0, 0.0, 0.0)),
    ((0.0, -0.12, 0.05), (0.0, 0.0, 0.0)),
    ((0.0, 0.0, -0.2), (0.0, 0.0, 0.5)),
    ((0.1, 0.1, 0.1), (0.3, -0.2, 0.0)),
    ((-0.15, 0.2, -0.1), (0.0, 0.4, -0.6)),
])
def test_ik_converges_on_reachable_targets(kin: ArmKinematics, home: np.ndarray, dpos: tuple, drpy: tuple) -> None:
    p0, r0 = kin.fk(home)
    target_p, target_r = p0 + np.array(dpos), rpy_to_mat(np.array(drpy)) @ r0
    res = kin.solve(target_p, target_r, home, q_rest=home)
    assert res.converged, res.reason
    pe, re = _pose_err(kin, res.q, target_p, target_r)
    assert pe <= 1e-4 and re <= 1e-3, (pe, re)
    assert np.all(res.q >= kin.lower + MARGIN - 1e-12) and np.all(res.q <= kin.upper - MARGIN + 1e-12)


def test_ik_respects_joint_limits_for_random_targets(kin: ArmKinematics, home: np.ndarray) -> None:
    rng = np.random.default_rng(7)
    p0, r0 = kin.fk(home)
    for _ in range(25):
        # some reachable, some far outside the workspace, some twisted past the wrist's range
        target_p = p0 + rng.uniform(-0.8, 0.8, 3)
        target_r = rpy_to_mat(rng.uniform(-3.0, 3.0, 3)) @ r0
        res = kin.solve(target_p, target_r, home, q_rest=home, config=IKConfig(max_iterations=40))
        assert np.all(np.isfinite(res.q))
        assert np.all(res.q >= kin.lower + MARGIN - 1e-12), (res.q, kin.lower)
        assert np.all(res.q <= kin.upper - MARGIN + 1e-12), (res.q, kin.upper)


def test_ik_at_a_limit_uses_the_other_joints(kin: ArmKinematics, home: np.ndarray) -> None:
    # the elbow (joint4) near its upper limit (arm almost straight); a target that would straighten it
    # further is reached by locking joint4 and moving the rest, or reported at the limit - never past it
    q = home.copy()
    q[3] = kin.upper[3] - MARGIN
    p0, r0 = kin.fk(q)
    res = kin.solve(p0 + np.array([0.03, 0.0, 0.0]), r0, q)
    assert res.q[3] <= kin.upper[3] - MARGIN + 1e-12
    assert res.converged or 3 in res.at_limit, res.reason


def test_ik_unreachable_target_is_a_finite_best_effort(kin: ArmKinematics, home: np.ndarray) -> None:
    _, r0 = kin.fk(home)
    far = np.array([1.6, 0.0, 0.3])  # the Panda reaches about 0.85 m
    res = kin.solve(far, r0, home, q_rest=home)
    assert not res.converged
    assert "not reached" in res.reason and "residual" in res.reason
    assert np.all(np.isfinite(res.q))
    # the best posture is as close as the arm gets: stretched toward the target
    p_best, _ = kin.fk(res.q)
    p_home, _ = kin.fk(home)
    assert np.linalg.norm(far - p_best) < np.linalg.norm(far - p_home) - 0.3
    assert res.pos_error_m == pytest.approx(float(np.linalg.norm(far - p_best)), abs=1e-9)


@pytest.mark.parametrize("dq", [
    (0.2, 0.3, 0.0, -0.4, 0.0, 0.3, 0.0),  # bend the elbow out of the stretched posture
    (0.0, 0.4, 0.0, -0.3, 0.0, 0.5, 0.0),
    (0.3, 0.2, 0.0, 0.0, 0.0, 0.2, 0.3),
])
def test_ik_from_a_singular_posture_stays_finite_and_escapes(kin: ArmKinematics, home: np.ndarray,
                                                             dq: tuple) -> None:
    # stretched arm, wrist axes aligned: J J^T is (nearly) rank deficient, the plain pseudo-inverse explodes
    q_sing = kin.clip(np.array([0.0, 0.0, 0.0, kin.upper[3], 0.0, 0.0, 0.0]), MARGIN)
    assert kin.manipulability(q_sing) < 0.05 * kin.manipulability(home)
    # a reachable pose near it (the forward kinematics of a nearby posture) is found
    target_p, target_r = kin.fk(kin.clip(q_sing + np.array(dq), MARGIN))
    res = kin.solve(target_p, target_r, q_sing, q_rest=home, config=IKConfig(max_iterations=300))
    assert np.all(np.isfinite(res.q))
    assert res.converged, res.reason
    # a target straight along the singular direction (beyond the stretched arm) is unreachable: no NaN
    p_s, r_s = kin.fk(q_sing)
    res = kin.solve(p_s + 0.2 * p_s / np.linalg.norm(p_s), r_s, q_sing)
    assert not res.converged and np.all(np.isfinite(res.q))
    assert np.all(res.q >= kin.lower + MARGIN - 1e-12) and np.all(res.q <= kin.upper - MARGIN + 1e-12)


@pytest.mark.parametrize(("kwargs", "needle"), [
    ({"damping": 0.0}, "damping"),
    ({"max_iterations": 0}, "max_iterations"),
    ({"null_gain": 2.0}, "null_gain"),
    ({"pos_tolerance_m": float("nan")}, "pos_tolerance_m"),
])
def test_ik_config_rejects_bad_values_naming_them(kwargs: dict, needle: str) -> None:
    with pytest.raises(KinematicsError, match=needle):
        IKConfig(**kwargs)


def test_bad_model_and_bad_input_raise_with_the_reason(kin: ArmKinematics, home: np.ndarray, tmp_path) -> None:
    with pytest.raises(KinematicsError, match="does not exist"):
        ArmKinematics(tmp_path / "none.xml")
    with pytest.raises(KinematicsError, match="finite"):
        kin.fk(np.full(7, np.nan))
    with pytest.raises(KinematicsError, match="target"):
        kin.solve(np.array([np.nan, 0, 0]), np.eye(3), home)
