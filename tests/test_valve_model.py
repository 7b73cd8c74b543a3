"""The valve interaction model (eqs. 1–13) against first principles and the paper's appendix."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from drivers.sim import valve
from tests import paper_appendix as paper

ns = st.floats(-1.5, 1.5, allow_nan=False)
thetas = st.floats(-2 * math.pi, 2 * math.pi, allow_nan=False)
KW = dict(k=700.0, r_g=0.021, r_v=0.019)


def _numeric_min_alpha(theta: float, n1: float, n2: float, p: tuple = (0.0, 0.0, 0.0)) -> tuple[float, float]:
    """Global minimiser of E(α) by a dense grid then a bounded refinement."""
    grid = np.linspace(-math.pi, math.pi, 361)
    energies = [valve.strain_energy(a, theta, n1, n2, p_g=p, **KW) for a in grid]
    a0 = grid[int(np.argmin(energies))]
    res = minimize_scalar(
        lambda a: valve.strain_energy(a, theta, n1, n2, p_g=p, **KW),
        bounds=(a0 - 0.02, a0 + 0.02),
        method="bounded",
        options={"xatol": 1e-10},
    )
    return float(res.x), float(res.fun)


def _wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@settings(max_examples=150, deadline=None)
@given(ns, ns, thetas)
def test_alpha_star_is_the_energy_minimum(n1: float, n2: float, theta: float) -> None:
    a_star = valve.equilibrium_valve_angle(theta, n1, n2)
    a_num, e_num = _numeric_min_alpha(theta, n1, n2)
    e_star = valve.strain_energy(a_star, theta, n1, n2, **KW)
    assert e_star <= e_num + 1e-12
    assert abs(_wrap(a_star - a_num)) < 1e-5
    # ∇_α E = 0 (eq. 9) and a minimum, not a maximum: E'' > 0
    h = 1e-5
    ep, em = (valve.strain_energy(a_star + d, theta, n1, n2, **KW) for d in (h, -h))
    assert ep > e_star and em > e_star


@pytest.mark.parametrize("quadrant", [0, 1, 2, 3])
def test_eq10_literal_arctangent_is_a_maximum_where_cos_theta_is_negative(quadrant: int) -> None:
    """In every quadrant of θ our α* is the minimum; the literal arctan of eq. 10 is a maximum of E
    exactly where cos θ < 0 (quadrants II and III)."""
    n1, n2 = 0.21, -0.13
    theta = (quadrant + 0.5) * math.pi / 2
    a_min, _ = _numeric_min_alpha(theta, n1, n2)
    ours = valve.equilibrium_valve_angle(theta, n1, n2)
    assert abs(_wrap(ours - a_min)) < 1e-5
    literal = paper.alpha_star_eq10_arctan(n1, n2, theta)
    e = lambda a: valve.strain_energy(a, theta, n1, n2, **KW)  # noqa: E731
    if math.cos(theta) > 0:
        assert abs(_wrap(literal - a_min)) < 1e-5
    else:
        assert abs(_wrap(literal - a_min - math.pi)) < 1e-5
        assert e(literal) > e(literal + 0.01) and e(literal) > e(literal - 0.01)  # a maximum


def test_gripper_frame_is_a_rotation_with_y_perpendicular_to_x_v() -> None:
    r = valve.gripper_frame(0.3, -0.4)
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-14)
    assert np.isclose(np.linalg.det(r), 1.0)
    assert np.allclose(r[:, 2], np.array([0.3, -0.4, 1.0]) / math.sqrt(1.25))  # eq. 1
    assert abs(r[0, 1]) < 1e-15  # y_G ⊥ x_V (eq. 2)


@settings(max_examples=200, deadline=None)
@given(ns, ns, thetas)
def test_torque_equals_first_principles_and_appendix_closed_forms(n1: float, n2: float, theta: float) -> None:
    tau = valve.gripper_torque(theta, n1, n2, **KW)
    # first principles: eq. 13 from the contact points and forces
    fp, fm = valve.contact_forces(theta, n1, n2, **KW)
    a = valve.equilibrium_valve_angle(theta, n1, n2)
    cgp, cgm, _, _ = valve.contact_points(theta, a, n1, n2, r_g=KW["r_g"], r_v=KW["r_v"])
    expected = np.cross(cgp, fp) + np.cross(cgm, fm)
    assert np.allclose(tau, expected, rtol=1e-12, atol=1e-15)
    # eqs. 39–40
    krr = KW["k"] * KW["r_g"] * KW["r_v"]
    tx, ty = paper.tau_xy(n1, n2, theta, krr)
    assert tau[0] == pytest.approx(tx, rel=1e-9, abs=1e-12)
    assert tau[1] == pytest.approx(ty, rel=1e-9, abs=1e-12)
    # the freely turning valve holds no torque about its own axis (∂E/∂α = 0)
    assert abs(tau[2]) < 1e-12


def test_torque_is_minus_the_energy_gradient_on_the_valve() -> None:
    """τ_G is the torque on the valve: turning the valve by δ about x_V changes E by −τ_x·δ.

    Rotating the valve's contacts (not the gripper's) by a small angle about an axis and
    differentiating E gives minus the torque the springs apply to the valve about that axis.
    """
    n1, n2, theta = 0.2, -0.1, 0.7
    tau = valve.gripper_torque(theta, n1, n2, **KW)
    a = valve.equilibrium_valve_angle(theta, n1, n2)
    cgp, cgm, cvp, cvm = valve.contact_points(theta, a, n1, n2, r_g=KW["r_g"], r_v=KW["r_v"])

    def energy(rot: np.ndarray) -> float:
        return 0.5 * KW["k"] * (np.sum((cgp - rot @ cvp) ** 2) + np.sum((cgm - rot @ cvm) ** 2))

    h = 1e-6
    for axis in range(3):
        w = np.zeros(3)
        w[axis] = h
        rot = np.eye(3) + np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]])
        rot_m = np.eye(3) - (rot - np.eye(3))
        de = (energy(rot) - energy(rot_m)) / (2 * h)
        assert -de == pytest.approx(tau[axis], rel=1e-5, abs=1e-12)
    assert np.allclose(valve.torque_on_gripper(theta, n1, n2, **KW), -tau)


def test_torque_about_the_valve_origin_does_not_depend_on_gripper_position() -> None:
    """With p_G ≠ 0 the forces change (f⁺ + f⁻ = 2k p_G) but τ about the origin does not."""
    p = (0.003, -0.002, 0.004)
    fp, fm = valve.contact_forces(0.4, 0.1, 0.05, p_g=p, **KW)
    assert np.allclose(fp + fm, 2 * KW["k"] * np.array(p))
    t0 = valve.gripper_torque(0.4, 0.1, 0.05, **KW)
    t1 = valve.gripper_torque(0.4, 0.1, 0.05, p_g=p, **KW)
    assert np.allclose(t0, t1, rtol=1e-12)
    assert valve.equilibrium_valve_angle(0.4, 0.1, 0.05) == pytest.approx(
        _numeric_min_alpha(0.4, 0.1, 0.05, p)[0], abs=1e-5
    )


def test_zero_misalignment_gives_zero_torque() -> None:
    for theta in np.linspace(0, 2 * math.pi, 13):
        assert np.allclose(valve.gripper_torque(theta, 0.0, 0.0, **KW), 0.0, atol=1e-15)


def test_spin_angle_recovers_n_and_theta() -> None:
    n1, n2, theta = 0.12, -0.07, 2.5
    c, s = math.cos(theta), math.sin(theta)
    r = valve.gripper_frame(n1, n2) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    got = valve.spin_angle(r)
    assert got == pytest.approx((n1, n2, theta), abs=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        (dict(theta=float("nan"), n1=0.1, n2=0.0), "theta"),
        (dict(theta=0.1, n1=float("inf"), n2=0.0), "n1"),
        (dict(theta=0.1, n1=0.0, n2=float("nan")), "n2"),
    ],
)
def test_non_finite_inputs_raise_naming_the_argument(kwargs: dict, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        valve.gripper_torque(**kwargs, **KW)
    with pytest.raises(ValueError, match=name):
        valve.equilibrium_valve_angle(**kwargs)


@pytest.mark.parametrize("bad", ["k", "r_g", "r_v"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_non_positive_parameters_raise_naming_the_argument(bad: str, value: float) -> None:
    kw = dict(KW)
    kw[bad] = value
    with pytest.raises(ValueError, match=bad):
        valve.gripper_torque(0.3, 0.1, 0.1, **kw)


def test_bad_gripper_position_raises() -> None:
    with pytest.raises(ValueError, match="p_g"):
        valve.gripper_torque(0.3, 0.1, 0.1, p_g=(0.0, float("nan"), 0.0), **KW)
    with pytest.raises(ValueError, match="p_g"):
        valve.gripper_torque(0.3, 0.1, 0.1, p_g=(0.0, 0.0), **KW)
