"""The haptic update law (eqs. 14–19, 30) and its Lyapunov analysis (eqs. 24–28, 31–43)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from drivers.sim.valve import gripper_torque
from runner.trial import control
from tests import paper_appendix as paper

ns = st.floats(-1.0, 1.0, allow_nan=False)
thetas = st.floats(-math.pi, math.pi, allow_nan=False)
K, RG, RV = 625.0, 0.02, 0.02
KRR = K * RG * RV
BETA = 0.52


def _tau(theta: float, n1: float, n2: float) -> np.ndarray:
    return gripper_torque(theta, n1, n2, k=K, r_g=RG, r_v=RV)


def test_projection_drops_tau_z_only() -> None:
    assert np.array_equal(control.project_torque([0.1, -0.2, 0.7]), [0.1, -0.2, 0.0])


@settings(max_examples=200, deadline=None)
@given(ns, ns, thetas)
def test_n_dot_matches_eq37_route(n1: float, n2: float, theta: float) -> None:
    tau = _tau(theta, n1, n2)
    ours = control.misalignment_rate((n1, n2), tau, BETA)
    assert np.allclose(ours, paper.n_dot_eq37(n1, n2, tau, BETA), rtol=1e-9, atol=1e-14)
    # and it really is the n that z_G(n) implies: J ṅ = ż_G (eq. 31)
    zdot = control.axis_rate((n1, n2), tau, BETA)
    assert np.allclose(paper.jacobian_j(n1, n2) @ ours, zdot, rtol=1e-9, atol=1e-14)


@settings(max_examples=200, deadline=None)
@given(ns, ns, thetas)
def test_eqs_41_to_43_carry_an_extra_factor_sigma(n1: float, n2: float, theta: float) -> None:
    """docs/model.md: the printed closed forms of ṅ and V̇ equal σ times the first-principles ones."""
    tau = _tau(theta, n1, n2)
    ours = control.misalignment_rate((n1, n2), tau, BETA)
    sigma = math.sqrt(n1 * n1 + n2 * n2 + 1)
    printed = paper.n_dot_eq41_42(n1, n2, theta, BETA, KRR)
    assert np.allclose(printed, sigma * ours, rtol=1e-8, atol=1e-13)
    assert np.allclose(paper.n_dot_eq41_42_first_lines(n1, n2, theta, BETA, KRR), printed, rtol=1e-8, atol=1e-13)
    vdot = control.lyapunov_rate((n1, n2), ours)
    assert paper.v_dot_eq43(n1, n2, theta, BETA, KRR) == pytest.approx(sigma * vdot, rel=1e-8, abs=1e-14)
    assert control.lyapunov_rate_closed_form((n1, n2), theta, beta=BETA, krr=KRR) == pytest.approx(
        vdot, rel=1e-8, abs=1e-14
    )


def test_the_sigma_factor_is_real_not_rounding() -> None:
    n1, n2, theta = 0.6, -0.5, 0.9
    ours = control.misalignment_rate((n1, n2), _tau(theta, n1, n2), BETA)
    printed = paper.n_dot_eq41_42(n1, n2, theta, BETA, KRR)
    assert not np.allclose(printed, ours, rtol=1e-3)


def test_jacobian_pieces_of_the_appendix() -> None:
    n1, n2 = 0.3, -0.7
    sigma = math.sqrt(n1 * n1 + n2 * n2 + 1)
    h = 1e-7
    fd = np.column_stack(
        [(control.gripper_axis((n1 + h, n2)) - control.gripper_axis((n1 - h, n2))) / (2 * h),
         (control.gripper_axis((n1, n2 + h)) - control.gripper_axis((n1, n2 - h))) / (2 * h)]
    )  # fmt: skip
    assert np.allclose(paper.jacobian_j(n1, n2), fd, atol=1e-8)  # eq. 32
    assert np.allclose(paper.j_sigma(n1, n2), sigma * fd, atol=1e-8)  # eq. 34
    assert np.allclose(paper.j_m_inv(n1, n2) @ paper.j_sigma(n1, n2)[:2], np.eye(2), atol=1e-12)  # eqs. 35, 38


@settings(max_examples=300, deadline=None)
@given(ns, ns, thetas)
def test_v_dot_is_never_positive(n1: float, n2: float, theta: float) -> None:
    vdot = control.lyapunov_rate((n1, n2), control.misalignment_rate((n1, n2), _tau(theta, n1, n2), BETA))
    assert vdot <= 1e-15


@settings(max_examples=40, deadline=None)
@given(ns, ns)
def test_rotation_integral_is_negative_and_below_the_bound(n1: float, n2: float) -> None:
    if math.hypot(n1, n2) < 1e-6:
        return
    integral = control.rotation_integral((n1, n2), beta=BETA, k=K, r_g=RG, r_v=RV, spin_rate=1.0)
    bound = control.rotation_integral_bound((n1, n2), beta=BETA, krr=KRR, spin_rate=1.0)
    assert integral < 0.0
    assert integral <= bound * (1 - 1e-9)


def test_rotation_integral_bound_is_tight_for_small_n() -> None:
    n = (1e-4, -2e-4)
    integral = control.rotation_integral(n, beta=BETA, k=K, r_g=RG, r_v=RV, spin_rate=1.0)
    bound = control.rotation_integral_bound(n, beta=BETA, krr=KRR, spin_rate=1.0)
    assert integral == pytest.approx(bound, rel=1e-6)


def test_paper_bound_of_condition_v_is_off_by_the_gain() -> None:
    """Eq. 28's γ = π‖n‖²/ω omits 2βk r_G r_V: with a small gain the true integral is far above it."""
    n = (0.05, 0.02)
    integral = control.rotation_integral(n, beta=0.01, k=K, r_g=RG, r_v=RV, spin_rate=1.0)
    assert integral > paper.rotation_integral_bound_paper(*n, 1.0)


def test_omega_rotates_the_frame_as_eq14_says() -> None:
    """Ω̂ z_G = ż_G, and Ω̂ = Ṙ_G R_Gᵀ is skew (eq. 18): a finite-difference check of eqs. 15–18."""
    n = np.array([0.2, -0.15])
    tau = _tau(0.8, *n)
    omega = control.angular_velocity_in_valve(n, tau, BETA)
    zdot = control.axis_rate(n, tau, BETA)
    assert np.allclose(np.cross(omega, control.gripper_axis(n)), zdot, atol=1e-14)
    # R_G(n(t)) by finite differences along ṅ
    nd = control.misalignment_rate(n, tau, BETA)
    h = 1e-6
    rdot_fd = (control.gripper_frame(n + h * nd) - control.gripper_frame(n - h * nd)) / (2 * h)
    rdot = control.frame_rates(n, zdot)
    assert np.allclose(rdot, rdot_fd, atol=1e-9)
    w_hat = rdot @ control.gripper_frame(n).T
    assert np.allclose(w_hat, -w_hat.T, atol=1e-12)


def test_omega_in_base_rotates_by_the_valve_orientation() -> None:
    r = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # valve facing down
    assert np.allclose(control.angular_velocity_in_base(np.array([0.1, 0.2, 0.3]), r), [0.1, -0.2, -0.3])


TABLE1 = [(0.0, -0.0524), (0.0, 0.0524), (0.0524, 0.0), (-0.0524, 0.0), (0.0349, -0.0524),
          (-0.0349, -0.0524), (0.0524, 0.0349), (-0.0524, 0.0349), (0.0699, -0.0262), (-0.0262, 0.0699)]  # fmt: skip


@pytest.mark.parametrize("n0", TABLE1)
def test_integrated_law_converges_from_table1_conditions(n0: tuple[float, float]) -> None:
    spin = 1.0

    def rhs(t: float, n: np.ndarray) -> np.ndarray:
        return control.misalignment_rate(n, _tau(spin * t, n[0], n[1]), BETA)

    sol = solve_ivp(rhs, (0.0, 40.0), n0, max_step=0.05, rtol=1e-8, atol=1e-12)
    norms = np.hypot(sol.y[0], sol.y[1])
    assert sol.success
    # V never increases (to integration tolerance) and ends well below 0.003 (rate βkr_Gr_V = 0.13/s)
    assert np.all(np.diff(norms) <= 1e-10)
    assert norms[-1] < 0.01 * norms[0]


@pytest.mark.parametrize(
    ("fn", "args", "name"),
    [
        (control.misalignment_rate, ((float("nan"), 0.0), (0.0, 0.1, 0.0), 0.5), "n"),
        (control.misalignment_rate, ((0.0, 0.0), (0.0, float("inf"), 0.0), 0.5), "tau"),
        (control.misalignment_rate, ((0.0, 0.0), (0.0, 0.1, 0.0), 0.0), "beta"),
        (control.misalignment_rate, ((0.0, 0.0), (0.0, 0.1, 0.0), float("nan")), "beta"),
        (control.axis_rate, ((0.0, 0.0), (0.0, 0.1), 0.5), "tau"),
        (control.project_torque, ((0.0, float("nan"), 0.0),), "tau"),
    ],
)
def test_bad_input_raises_naming_the_argument(fn, args, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        fn(*args)
