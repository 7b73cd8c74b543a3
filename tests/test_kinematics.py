"""Gen3 kinematics: FK against the reference positions, the Jacobian against FK, eq. 20, eq. 29."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from drivers import kinematics as kin

q_strategy = arrays(np.float64, (7,), elements=st.floats(-3.0, 3.0, allow_nan=False))
TOOL = kin.ROBOTIQ_2F85_OFFSET_M


def test_fk_at_zero_and_home_matches_reference_positions() -> None:
    assert np.allclose(kin.forward_kinematics(np.zeros(7))[:3, 3], [0.0, -0.0246, 1.1873], atol=1e-3)
    assert np.allclose(kin.forward_kinematics(kin.HOME_Q_RAD)[:3, 3], [0.4566, 0.0010, 0.4338], atol=1e-3)


def test_tool_point_is_along_flange_z() -> None:
    flange = kin.forward_kinematics(kin.HOME_Q_RAD)
    tool = kin.forward_kinematics(kin.HOME_Q_RAD, TOOL)
    assert np.allclose(tool[:3, 3], flange[:3, 3] + TOOL * flange[:3, 2])
    assert np.allclose(tool[:3, :3], flange[:3, :3])


@settings(max_examples=60, deadline=None)
@given(q_strategy)
def test_fk_is_a_rigid_transform(q: np.ndarray) -> None:
    t = kin.forward_kinematics(q, TOOL)
    assert np.allclose(t[:3, :3].T @ t[:3, :3], np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(t[:3, :3]), 1.0)
    assert np.array_equal(t[3], [0, 0, 0, 1])


@settings(max_examples=60, deadline=None)
@given(q_strategy)
def test_jacobian_matches_finite_differences_of_fk(q: np.ndarray) -> None:
    jac = kin.geometric_jacobian(q, TOOL)
    h = 1e-6
    for i in range(7):
        dq = np.zeros(7)
        dq[i] = h
        tp, tm = kin.forward_kinematics(q + dq, TOOL), kin.forward_kinematics(q - dq, TOOL)
        v = (tp[:3, 3] - tm[:3, 3]) / (2 * h)
        rdot = (tp[:3, :3] - tm[:3, :3]) / (2 * h)
        w_hat = rdot @ kin.forward_kinematics(q, TOOL)[:3, :3].T
        w = np.array([w_hat[2, 1], w_hat[0, 2], w_hat[1, 0]])
        assert np.allclose(jac[:3, i], v, atol=1e-7)
        assert np.allclose(jac[3:, i], w, atol=1e-7)


def test_joint7_is_antiparallel_to_tool_z_and_passes_through_the_tool_point() -> None:
    jac = kin.geometric_jacobian(kin.HOME_Q_RAD, TOOL)
    z_tool = kin.forward_kinematics(kin.HOME_Q_RAD, TOOL)[:3, 2]
    assert np.allclose(jac[3:, 6], -z_tool)
    assert np.allclose(jac[:3, 6], 0.0, atol=1e-12)


def test_gripper_transform_matches_the_tool_offset_and_turns_about_z() -> None:
    q = kin.HOME_Q_RAD + 0.2
    assert np.allclose(kin.gripper_pose(q, kin.gripper_transform(TOOL)), kin.forward_kinematics(q, TOOL))
    turned = kin.gripper_pose(q, kin.gripper_transform(TOOL, math.pi / 2))
    tool = kin.forward_kinematics(q, TOOL)
    assert np.allclose(turned[:3, 3], tool[:3, 3]) and np.allclose(turned[:3, 2], tool[:3, 2])
    assert np.allclose(turned[:3, 0], tool[:3, 1])  # x_G along the flange's y after a quarter turn


def test_reduced_jacobian_condition_at_home() -> None:
    assert np.linalg.cond(kin.geometric_jacobian(kin.HOME_Q_RAD, TOOL)[:, :6]) == pytest.approx(26, abs=1.0)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, (7,), elements=st.floats(-0.5, 0.5, allow_nan=False)),
    arrays(np.float64, (3,), elements=st.floats(-0.3, 0.3, allow_nan=False)),
    st.floats(-1.5, 1.5, allow_nan=False),
)
def test_eq20_round_trips(dq: np.ndarray, omega: np.ndarray, spin: float) -> None:
    """J q̇ = [0; ω^R + spin·z_tool]: the tool point stays put, the tool turns at ω^R plus the spin."""
    q = kin.HOME_Q_RAD + dq
    # exact where the reduced Jacobian is well conditioned (damping only acts near singularities)
    assume(np.linalg.svd(kin.geometric_jacobian(q, TOOL)[:, :6], compute_uv=False)[-1] > 0.05)
    qd = kin.joint_velocities(q, omega, spin, TOOL)
    tool, jac = kin.kinematics(q, TOOL)
    assert qd[6] == pytest.approx(-spin)
    twist = jac @ qd
    assert np.allclose(twist[:3], 0.0, atol=1e-9)
    assert np.allclose(twist[3:], omega + spin * tool[:3, 2], atol=1e-9)


def test_eq20_keeps_a_laterally_offset_tool_point_fixed() -> None:
    """With the tool point off joint 7's axis, joint 7's linear part is compensated by joints 1–6."""
    q = kin.HOME_Q_RAD + 0.1
    # geometric_jacobian at an offset along z passes through the axis; emulate a lateral offset by
    # moving the point through the Jacobian's linear rows: v_i = z_i × (p − o_i) with p shifted.
    jac = kin.geometric_jacobian(q, TOOL).copy()
    shift = np.array([0.01, 0.0, 0.0])
    jac[:3] += np.cross(jac[3:].T, shift).T
    qd = kin.joint_velocities(q, [0.0, 0.05, 0.0], 1.0, TOOL, jacobian=jac)
    assert np.allclose((jac @ qd)[:3], 0.0, atol=1e-9)


def test_eq20_stays_bounded_at_a_singularity() -> None:
    q = np.zeros(7)  # arm straight up: joints 1, 3, 5, 7 aligned
    assert np.linalg.svd(kin.geometric_jacobian(q, TOOL)[:, :6], compute_uv=False)[-1] < 1e-9
    qd = kin.joint_velocities(q, [0.1, 0.0, 0.0], 0.5, TOOL)
    assert np.all(np.isfinite(qd))
    assert np.max(np.abs(qd)) < 100.0


def test_gripper_in_valve_and_misalignment() -> None:
    r_valve = kin.rotation_from_rpy(math.pi, 0.0, 0.3)
    t_valve = kin.transform(r_valve, [0.5, 0.1, 0.2])
    n = (0.05, -0.03)
    z = np.array([n[0], n[1], 1.0]) / math.sqrt(1 + n[0] ** 2 + n[1] ** 2)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    r_g_in_v = np.column_stack([x, np.cross(z, x), z])
    t_g_in_v = kin.transform(r_g_in_v, [0.001, 0.002, -0.003])
    t_tool = t_valve @ t_g_in_v
    back = kin.gripper_in_valve(t_tool, t_valve)  # eq. 29
    assert np.allclose(back, t_g_in_v, atol=1e-12)
    assert kin.misalignment_from_rotation(back[:3, :3]) == pytest.approx(n, abs=1e-12)


def test_tilt_convention_round_trips_and_matches_table1() -> None:
    assert kin.n_from_tilt(0.0, math.radians(3.0))[0] == pytest.approx(0.0524, abs=1e-4)
    for tx, ty in [(0.1, -0.2), (-0.26, 0.26), (0.0, 0.0)]:
        assert kin.tilt_from_n(*kin.n_from_tilt(tx, ty)) == pytest.approx((tx, ty), abs=1e-14)
    # θy is a pitch about y_V: it tilts z_G toward +x_V
    n1, n2 = kin.n_from_tilt(0.0, 0.1)
    assert n1 > 0 and n2 == 0


def test_rpy_matches_rz_ry_rx() -> None:
    r, p, y = 0.3, -0.2, 1.1
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    assert np.allclose(kin.rotation_from_rpy(r, p, y), rz @ ry @ rx)


def test_inverse_kinematics_reaches_a_pose_and_refuses_an_unreachable_one() -> None:
    target = kin.forward_kinematics(kin.HOME_Q_RAD + np.radians([10, 5, -5, 8, 3, -6, 20]), TOOL)
    q = kin.inverse_kinematics(target, kin.HOME_Q_RAD, TOOL)
    got = kin.forward_kinematics(q, TOOL)
    assert np.allclose(got, target, atol=1e-6)
    far = target.copy()
    far[:3, 3] = [2.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="IK"):
        kin.inverse_kinematics(far, kin.HOME_Q_RAD, TOOL)


def test_rotation_error_handles_a_half_turn() -> None:
    r = kin.rotation_from_rpy(math.pi, 0.0, 0.0)
    err = kin.rotation_error(r, np.eye(3))
    assert np.linalg.norm(err) == pytest.approx(math.pi)
    assert np.allclose(np.abs(err / math.pi), [1, 0, 0], atol=1e-6)


def test_bad_q_raises() -> None:
    with pytest.raises(ValueError, match="q"):
        kin.forward_kinematics(np.zeros(6))
    with pytest.raises(ValueError, match="q"):
        kin.forward_kinematics([0, 0, 0, float("nan"), 0, 0, 0])
    with pytest.raises(ValueError, match="omega_in_base"):
        kin.joint_velocities(kin.HOME_Q_RAD, [0, float("inf"), 0], 1.0)
    with pytest.raises(ValueError, match="spin_rate"):
        kin.joint_velocities(kin.HOME_Q_RAD, [0, 0, 0], float("nan"))
