"""The haptic update law (eqs. 14–19 and 30) and its Lyapunov bookkeeping (eqs. 24–25, 28).

Pure functions, numbers in and numbers out. Vectors are in the valve frame {V} unless a name says
otherwise. τ is the torque the gripper applies to the valve (eq. 13's sign, what the sensor under
the valve measures; see drivers/sim/valve.py). n = (n1, n2) parameterises z_G = (n1, n2, 1)/σ.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from drivers import kinematics as kin

_E_Z = np.array([0.0, 0.0, 1.0])
_X_V = np.array([1.0, 0.0, 0.0])


def _n(n: Sequence[float]) -> tuple[float, float]:
    if len(n) != 2:
        raise ValueError(f"n must have 2 components, got {len(n)}")
    n1, n2 = float(n[0]), float(n[1])
    if not (math.isfinite(n1) and math.isfinite(n2)):
        raise ValueError(f"n must be finite, got {tuple(n)!r}")
    return n1, n2


def _tau(tau: Sequence[float]) -> np.ndarray:
    t = np.asarray(tau, dtype=float)
    if t.shape != (3,):
        raise ValueError(f"tau must have 3 components, got shape {t.shape}")
    if not math.isfinite(float(t.sum())):
        raise ValueError(f"tau must be finite, got {t}")
    return t


def _beta(beta: float) -> float:
    if not (math.isfinite(beta) and beta > 0.0):
        raise ValueError(f"beta must be a finite number > 0, got {beta!r}")
    return float(beta)


def project_torque(tau_in_valve: Sequence[float]) -> np.ndarray:
    """Eq. 30: diag(1, 1, 0)·τ — drop τ_z, which the freely turning valve cannot hold."""
    t = _tau(tau_in_valve)
    return np.array([t[0], t[1], 0.0])


def gripper_axis(n: Sequence[float]) -> np.ndarray:
    """z_G (eq. 1)."""
    n1, n2 = _n(n)
    return np.array([n1, n2, 1.0]) / math.sqrt(n1 * n1 + n2 * n2 + 1.0)


def axis_rate(n: Sequence[float], tau: Sequence[float], beta: float) -> np.ndarray:
    """ż_G = −β τ × z_G (eq. 14)."""
    return -_beta(beta) * np.cross(_tau(tau), gripper_axis(n))


def frame_rates(n: Sequence[float], z_dot: np.ndarray) -> np.ndarray:
    """Ṙ_G = [ẋ_G ẏ_G ż_G] (eqs. 15–17) for the frame of eq. 2 moving with ż_G."""
    z = gripper_axis(n)
    y_tilde = np.cross(z, _X_V)
    norm = float(np.linalg.norm(y_tilde))
    y = y_tilde / norm
    y_tilde_dot = np.cross(z_dot, _X_V)  # ẋ_V = 0
    y_dot = (y_tilde_dot - y * float(y @ y_tilde_dot)) / norm  # eq. 15
    x_dot = np.cross(y_dot, z) + np.cross(y, z_dot)  # eq. 16
    return np.column_stack([x_dot, y_dot, z_dot])  # eq. 17


def gripper_frame(n: Sequence[float]) -> np.ndarray:
    """R_G = [x_G y_G z_G] (eqs. 2–3)."""
    z = gripper_axis(n)
    y = np.cross(z, _X_V)
    y /= np.linalg.norm(y)
    return np.column_stack([np.cross(y, z), y, z])


def angular_velocity_in_valve(n: Sequence[float], tau: Sequence[float], beta: float) -> np.ndarray:
    """Ω^∨ with Ω̂ = Ṙ_G R_Gᵀ (eqs. 14–18), in {V} (rad/s).

    For R = [x y z], the vee of Ṙ Rᵀ's skew part is ½ Σ r_i × ṙ_i. Written out in scalars: this
    runs every control tick, and numpy's overhead on 3-vectors would dominate it.
    """
    n1, n2 = _n(n)
    t0, t1, t2 = _tau(tau).tolist()
    return np.array(_omega_in_valve(n1, n2, t0, t1, t2, _beta(beta)))


def angular_velocity_in_base(omega_in_valve: np.ndarray, r_valve_in_base: np.ndarray) -> np.ndarray:
    """ω^R (eq. 19): Ω^∨ from {V} coordinates to the robot base {R}.

    The paper writes (R_R^V)ᵀ Ω^∨ with R_R^V mapping {R} to {V} coordinates; its transpose is the
    valve's orientation in the base, which is what the protocol gives.
    """
    return r_valve_in_base @ omega_in_valve


def misalignment_rate(n: Sequence[float], tau: Sequence[float], beta: float) -> np.ndarray:
    """ṅ implied by eq. 14 for a torque already in {V} (the caller applies eq. 30).

    From n_i = z_i / z_3: ṅ_i = (ż_i z_3 − z_i ż_3) / z_3².
    """
    n1, n2 = _n(n)
    t = _tau(tau)
    b = _beta(beta)
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    z0, z1, z2 = n1 / s, n2 / s, 1.0 / s
    # ż = −β τ × z  (eq. 14)
    zd0 = -b * (t[1] * z2 - t[2] * z1)
    zd1 = -b * (t[2] * z0 - t[0] * z2)
    zd2 = -b * (t[0] * z1 - t[1] * z0)
    return np.array([(zd0 * z2 - z0 * zd2) / (z2 * z2), (zd1 * z2 - z1 * zd2) / (z2 * z2)])


def lyapunov(n: Sequence[float]) -> float:
    """V = ½ nᵀn (eq. 24)."""
    n1, n2 = _n(n)
    return 0.5 * (n1 * n1 + n2 * n2)


def lyapunov_rate(n: Sequence[float], n_dot: Sequence[float]) -> float:
    """V̇ = nᵀṅ (eq. 25)."""
    n1, n2 = _n(n)
    return n1 * float(n_dot[0]) + n2 * float(n_dot[1])


def lyapunov_rate_closed_form(n: Sequence[float], theta: float, *, beta: float, krr: float) -> float:
    """V̇ along the spring model, corrected (docs/model.md): −2βk r_G r_V √ρ3 ρ4² / (ρ1 ρ2).

    The paper's eq. 43 carries one factor √ρ3 too many (so do eqs. 41–42); the sign, and so the
    stability argument, is unaffected.
    """
    n1, n2 = _n(n)
    r1 = math.sqrt(n2 * n2 + 1.0)
    r3 = n1 * n1 + n2 * n2 + 1.0
    c, s = math.cos(theta), math.sin(theta)
    r2 = math.sqrt(c * c * (n2 * n2 + 1.0) ** 2 + (s * math.sqrt(r3) - n1 * n2 * c) ** 2)
    r4 = n1 * c + n2 * s * math.sqrt(r3)
    return -2.0 * _beta(beta) * krr * math.sqrt(r3) * r4 * r4 / (r1 * r2)


def rotation_integral(
    n: Sequence[float], *, beta: float, k: float, r_g: float, r_v: float, spin_rate: float,
    samples: int = 720,
) -> float:  # fmt: skip
    """∫ V̇ dt over one gripper revolution T = 2π/|ω^G| with n held fixed (condition (v), eq. 28).

    Computed from first principles: the spring model's torque through the law, V̇ = nᵀṅ.
    """
    from drivers.sim.valve import gripper_torque

    if not (math.isfinite(spin_rate) and spin_rate != 0.0):
        raise ValueError(f"spin_rate must be finite and non-zero, got {spin_rate!r}")
    n1, n2 = _n(n)
    period = 2.0 * math.pi / abs(spin_rate)
    thetas = np.linspace(0.0, 2.0 * math.pi, samples, endpoint=False)
    vdot = [
        lyapunov_rate((n1, n2), misalignment_rate((n1, n2), gripper_torque(th, n1, n2, k=k, r_g=r_g, r_v=r_v), beta))
        for th in thetas
    ]
    return float(np.mean(vdot)) * period  # periodic integrand: the rectangle rule is spectrally exact


def rotation_integral_bound(n: Sequence[float], *, beta: float, krr: float, spin_rate: float) -> float:
    """A proven upper bound on the per-revolution integral: −2π β k r_G r_V ‖n‖² / |ω^G|.

    (Γ ≥ 2βk r_G r_V / ρ1² for every θ, and the mean of (n1 cos θ + n2 √ρ3 sin θ)² is
    (n1² + n2² ρ3)/2 = ‖n‖² ρ1²/2; docs/model.md.) The paper's γ = π‖n‖²/ω^G lacks the factor
    2βk r_G r_V.
    """
    n1, n2 = _n(n)
    return -2.0 * math.pi * _beta(beta) * krr * (n1 * n1 + n2 * n2) / abs(spin_rate)


# -- one control step: eq. 29 → eq. 30 → eqs. 14–19 → eq. 20 -------------------------------------


class HapticStep:
    """What one control step computed (plain attributes: this is built at up to 1 kHz).

    `haptic_step` fills in scalars (`tau_xyz`, `omega_xyz`, `gv_rows`); the arrays τ, ω^R and T_G^V are
    made from them only when read, so a tick that logs the scalars never builds them.
    """

    __slots__ = ("_omega", "_t_gv", "_tau", "gv_rows", "n", "omega_xyz", "qd_rad_s", "tau_xyz", "v", "v_dot")

    def __init__(self, n, tau_in_valve_nm, omega_base_rad_s, qd_rad_s, v, v_dot, t_gripper_in_valve) -> None:
        self._t_gv = np.asarray(t_gripper_in_valve, dtype=float)  # T_G^V from FK (eq. 29)
        self.gv_rows = self._t_gv[:3].tolist()  # its top three rows, as floats
        self.n = n
        self._tau = np.asarray(tau_in_valve_nm, dtype=float)
        self.tau_xyz = tuple(self._tau.tolist())
        self._omega = np.asarray(omega_base_rad_s, dtype=float)
        self.omega_xyz = tuple(self._omega.tolist())
        self.qd_rad_s = qd_rad_s
        self.v = v
        self.v_dot = v_dot

    @classmethod
    def _from_scalars(cls, n, tau_xyz, omega_xyz, qd_rad_s, v, v_dot, gv_rows) -> HapticStep:
        """`haptic_step`'s constructor: tuples of floats, no array until one is asked for."""
        step = cls.__new__(cls)
        step.n, step.tau_xyz, step.omega_xyz, step.qd_rad_s = n, tau_xyz, omega_xyz, qd_rad_s
        step.v, step.v_dot, step.gv_rows = v, v_dot, gv_rows
        step._tau = step._omega = step._t_gv = None
        return step

    @property
    def tau_in_valve_nm(self) -> np.ndarray:
        """τ after eq. 30, in {V} (N·m)."""
        if self._tau is None:
            self._tau = np.array(self.tau_xyz)
        return self._tau

    @property
    def omega_base_rad_s(self) -> np.ndarray:
        """ω^R (eq. 19), in the base frame (rad/s)."""
        if self._omega is None:
            self._omega = np.array(self.omega_xyz)
        return self._omega

    @property
    def t_gripper_in_valve(self) -> np.ndarray:
        """T_G^V from FK (eq. 29), 4×4."""
        if self._t_gv is None:
            self._t_gv = np.array([*self.gv_rows, (0.0, 0.0, 0.0, 1.0)])
        return self._t_gv

    def rate_per_beta(self) -> float:
        """‖τ × z_G‖ = |ż_G|/β for this step (rad/s per unit β): `correction_rate(n, τ, 1.0)`, unchecked.

        n and τ do not depend on β, so a step recomputed at another β has the same value, and the correction
        rate at any β is β times it (bit for bit: `correction_rate` multiplies this same number by β)."""
        n1, n2 = self.n
        return _rate_per_beta(n1, n2, *self.tau_xyz)


def haptic_step(
    q_rad: np.ndarray,
    torque_in_valve_nm: np.ndarray,
    t_valve_in_base: np.ndarray,
    *,
    beta: float,
    spin_rate: float,
    tool_offset_m: float,
) -> HapticStep:
    """Joint rates for one tick of the law, from the measured joints and the measured torque.

    n comes from FK (eq. 29, the paper's hardware route), so kinematic error reaches the law as
    it does on the robot; τ is projected by eq. 30 before it enters eq. 14.

    Written in scalars from the kinematic chain to the eq. 20 solve (the functions above, unrolled):
    this runs every control tick, where numpy's per-call overhead on 3-vectors would dominate.
    `_haptic_step_reference` is the same step through the public functions (tests/test_bench.py).
    """
    b = _beta(beta)
    t0, t1, _ = _tau_scalars(torque_in_valve_nm)  # τ_z is dropped (eq. 30)
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2), (px, py, pz), cols = _tool_and_jacobian(q_rad, tool_offset_m)
    (r00, r01, r02, v0), (r10, r11, r12, v1), (r20, r21, r22, v2) = t_valve_in_base.tolist()[:3]
    # eq. 29: T_G^V = (T_V^R)⁻¹ T_G^R, i.e. R_Vᵀ R_G and R_Vᵀ (p − o_V)
    g00, g10, g20 = r00 * x0 + r10 * x1 + r20 * x2, r01 * x0 + r11 * x1 + r21 * x2, r02 * x0 + r12 * x1 + r22 * x2
    g01, g11, g21 = r00 * y0 + r10 * y1 + r20 * y2, r01 * y0 + r11 * y1 + r21 * y2, r02 * y0 + r12 * y1 + r22 * y2
    g02, g12, g22 = r00 * z0 + r10 * z1 + r20 * z2, r01 * z0 + r11 * z1 + r21 * z2, r02 * z0 + r12 * z1 + r22 * z2
    dx, dy, dz = px - v0, py - v1, pz - v2
    gv_rows = (
        (g00, g01, g02, r00 * dx + r10 * dy + r20 * dz),
        (g10, g11, g12, r01 * dx + r11 * dy + r21 * dz),
        (g20, g21, g22, r02 * dx + r12 * dy + r22 * dz),
    )  # fmt: skip
    if not g22 > 1e-9:
        raise ValueError(f"tool axis has z_V component {g22:.3g}: the gripper does not face the valve")
    n1, n2 = g02 / g22, g12 / g22  # eq. 1, hardware section (kin.misalignment_from_rotation)
    w0, w1, w2 = _omega_in_valve(n1, n2, t0, t1, 0.0, b)  # eqs. 14–18 on the eq. 30 projection
    omega_r = (r00 * w0 + r01 * w1 + r02 * w2, r10 * w0 + r11 * w1 + r12 * w2, r20 * w0 + r21 * w1 + r22 * w2)  # eq. 19
    qd = kin.joint_velocities_scalar(cols, omega_r, spin_rate)  # eq. 20
    nd1, nd2 = _n_dot(n1, n2, t0, t1, 0.0, b)
    return HapticStep._from_scalars((n1, n2), (t0, t1, 0.0), omega_r, qd, 0.5 * (n1 * n1 + n2 * n2),
                                    n1 * nd1 + n2 * nd2, gv_rows)  # fmt: skip


def _tool_and_jacobian(q_rad: np.ndarray, tool_offset_m: float):
    cols, p, jac = kin.kinematics_scalar(q_rad, tool_offset_m)
    return cols[0], cols[1], cols[2], p, jac


def _tau_scalars(tau: Sequence[float]) -> tuple[float, float, float]:
    if type(tau) is np.ndarray and tau.shape == (3,):
        t0, t1, t2 = tau.tolist()
    elif type(tau) is tuple and len(tau) == 3:  # a wrench sample's torque, as the trial passes it
        t0, t1, t2 = float(tau[0]), float(tau[1]), float(tau[2])
    else:
        t0, t1, t2 = _tau(tau).tolist()
    if not math.isfinite(t0 + t1 + t2):
        raise ValueError(f"tau must be finite, got {np.asarray(tau)}")
    return t0, t1, t2


def _omega_in_valve(n1: float, n2: float, t0: float, t1: float, t2: float, b: float) -> tuple[float, float, float]:
    """Ω^∨ of `angular_velocity_in_valve`, unchecked, as 3 floats: eqs. 14–18 with the frame's vectors and
    their cross products written out in scalars (it runs in every control step)."""
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    za, zb, zc = n1 / s, n2 / s, 1.0 / s
    zda, zdb, zdc = -b * (t1 * zc - t2 * zb), -b * (t2 * za - t0 * zc), -b * (t0 * zb - t1 * za)  # eq. 14
    norm = math.hypot(zc, zb)
    yb, yc = zc / norm, -zb / norm  # y = (0, yb, yc)
    ytdb, ytdc = zdc, -zdb
    proj = yb * ytdb + yc * ytdc
    ydb, ydc = (ytdb - yb * proj) / norm, (ytdc - yc * proj) / norm  # eq. 15, ẏ = (0, ydb, ydc)
    xa, xb, xc = yb * zc - yc * zb, yc * za - 0.0 * zc, 0.0 * zb - yb * za  # x = y × z
    # ẋ = ẏ × z + y × ż (eq. 16)
    xda = (ydb * zc - ydc * zb) + (yb * zdc - yc * zdb)
    xdb = (ydc * za - 0.0 * zc) + (yc * zda - 0.0 * zdc)
    xdc = (0.0 * zb - ydb * za) + (0.0 * zdb - yb * zda)
    # ½ Σ r × ṙ over x, y, z in turn (eqs. 17–18); the 0.0 terms are y's zero x component, kept so the sum
    # is the vector form's, bit for bit
    w0 = 0.0 + 0.5 * (xb * xdc - xc * xdb) + 0.5 * (yb * ydc - yc * ydb) + 0.5 * (zb * zdc - zc * zdb)
    w1 = 0.0 + 0.5 * (xc * xda - xa * xdc) + 0.5 * (yc * 0.0 - 0.0 * ydc) + 0.5 * (zc * zda - za * zdc)
    w2 = 0.0 + 0.5 * (xa * xdb - xb * xda) + 0.5 * (0.0 * ydb - yb * 0.0) + 0.5 * (za * zdb - zb * zda)
    return w0, w1, w2


def _n_dot(n1: float, n2: float, t0: float, t1: float, t2: float, b: float) -> tuple[float, float]:
    """ṅ of `misalignment_rate`, unchecked."""
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    z0, z1, z2 = n1 / s, n2 / s, 1.0 / s
    zd0 = -b * (t1 * z2 - t2 * z1)
    zd1 = -b * (t2 * z0 - t0 * z2)
    zd2 = -b * (t0 * z1 - t1 * z0)
    return (zd0 * z2 - z0 * zd2) / (z2 * z2), (zd1 * z2 - z1 * zd2) / (z2 * z2)


def _haptic_step_reference(
    q_rad: np.ndarray, torque_in_valve_nm: np.ndarray, t_valve_in_base: np.ndarray, *, beta: float,
    spin_rate: float, tool_offset_m: float,
) -> HapticStep:  # fmt: skip
    """The control step through the public, checked functions (what `haptic_step` unrolls)."""
    tool, jac = kin.kinematics(q_rad, tool_offset_m)
    t_gv = kin.gripper_in_valve(tool, t_valve_in_base)  # eq. 29
    n = kin.misalignment_from_rotation(t_gv[:3, :3])
    tau = project_torque(torque_in_valve_nm)  # eq. 30
    omega_v = angular_velocity_in_valve(n, tau, beta)  # eqs. 14–18
    omega_r = angular_velocity_in_base(omega_v, t_valve_in_base[:3, :3])  # eq. 19
    qd = kin.joint_velocities(q_rad, omega_r, spin_rate, tool_offset_m, jacobian=jac)  # eq. 20
    n_dot = misalignment_rate(n, tau, beta)
    return HapticStep(n, tau, omega_r, qd, lyapunov(n), lyapunov_rate(n, n_dot), t_gv)


# -- rotational admittance policies (docs/admittance.md) ------------------------------------------


class ConstantAdmittance:
    """The paper's constant β, clamped only by the correction-rate safety limit."""

    name = "constant"

    def __init__(self, beta: float, *, max_rate_rad_s: float) -> None:
        self.beta0 = _beta(beta)
        self.max_rate_rad_s = _positive("max_rate_rad_s", max_rate_rad_s)

    def beta(self, tau_xy_nm: float, tau_xy_filtered_nm: float) -> float:
        """β for this tick from the measured and the low-passed torque-plane radius (N·m)."""
        _radius("tau_xy_nm", tau_xy_nm)
        _radius("tau_xy_filtered_nm", tau_xy_filtered_nm)
        return _rate_clamp(self.beta0, tau_xy_nm, self.max_rate_rad_s)

    def limit(self, beta: float, rate_per_beta: float) -> float:
        """β after the exact rate bound, given ‖τ × z_G‖ = |ż_G|/β for this tick (rad/s per unit β)."""
        return _exact_clamp(beta, rate_per_beta, self.max_rate_rad_s)


class RateLimitedAdmittance:
    """A state-dependent β(τ): hold the correction rate at its early peak as the torque shrinks.

    β = min(β_max, β0·τ_ref / max(‖τ_f‖, ‖τ‖)), then the rate clamp, with ‖τ_f‖ the low-passed
    torque-plane radius and τ_ref its largest value so far. While the torque grows, β is the paper's
    β0; as it shrinks β grows, so the correction rate |ż_G| ≤ β‖τ‖ stays at β0·τ_ref — the constant
    law's own peak — until the ceiling β_max takes over, which sets the final decay rate
    β_max·k·r_G·r_V (best a little below the spin rate ω^G: docs/admittance.md). The gain comes from
    the filtered torque, and from the measured one only to keep the rate bound; the law itself uses
    the measured torque.
    """

    name = "rate-limited"

    def __init__(self, beta: float, *, beta_max: float, max_rate_rad_s: float) -> None:
        self.beta0 = _beta(beta)
        self.beta_max = _beta(beta_max)
        if self.beta_max < self.beta0:
            raise ValueError(f"beta_max ({beta_max}) must be >= beta ({beta})")
        self.max_rate_rad_s = _positive("max_rate_rad_s", max_rate_rad_s)
        self.tau_ref_nm = 0.0
        self.rate_ref_rad_s = 0.0

    def beta(self, tau_xy_nm: float, tau_xy_filtered_nm: float) -> float:
        raw = _radius("tau_xy_nm", tau_xy_nm)
        filtered = _radius("tau_xy_filtered_nm", tau_xy_filtered_nm)
        self.tau_ref_nm = max(self.tau_ref_nm, filtered)
        scale = max(filtered, raw)
        beta = self.beta_max if scale <= 0.0 else min(self.beta_max, self.beta0 * max(1.0, self.tau_ref_nm / scale))
        return _rate_clamp(beta, raw, self.max_rate_rad_s)

    def limit(self, beta: float, rate_per_beta: float) -> float:
        """β after the exact rate bounds, given ‖τ × z_G‖ = |ż_G|/β for this tick.

        The rate never exceeds the largest rate the constant law would have had so far on this
        trajectory (β0·max‖τ × z_G‖), nor the safety limit; β never drops below β0 for it.
        """
        per = _radius("rate_per_beta", rate_per_beta)
        self.rate_ref_rad_s = max(self.rate_ref_rad_s, self.beta0 * per)
        if beta * per > self.rate_ref_rad_s:
            beta = max(self.beta0, self.rate_ref_rad_s / per)
        return _exact_clamp(beta, per, self.max_rate_rad_s)


def make_admittance(
    name: str, *, beta: float, beta_max: float = 0.0, max_rate_rad_s: float
) -> ConstantAdmittance | RateLimitedAdmittance:
    """The policy a protocol names (controller.admittance)."""
    if name == ConstantAdmittance.name:
        return ConstantAdmittance(beta, max_rate_rad_s=max_rate_rad_s)
    if name == RateLimitedAdmittance.name:
        return RateLimitedAdmittance(beta, beta_max=beta_max, max_rate_rad_s=max_rate_rad_s)
    raise ValueError(f"unknown admittance policy {name!r}: use 'constant' or 'rate-limited'")


def correction_rate(n: Sequence[float], tau: Sequence[float], beta: float) -> float:
    """|ż_G| = β‖τ × z_G‖ (rad/s): how fast the law turns the gripper axis (eq. 14)."""
    n1, n2 = _n(n)
    t0, t1, t2 = _tau(tau).tolist()
    return _beta(beta) * _rate_per_beta(n1, n2, t0, t1, t2)


def _rate_per_beta(n1: float, n2: float, t0: float, t1: float, t2: float) -> float:
    """‖τ × z_G‖, unchecked (`correction_rate` at β = 1)."""
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    z0, z1, z2 = n1 / s, n2 / s, 1.0 / s
    c = (t1 * z2 - t2 * z1, t2 * z0 - t0 * z2, t0 * z1 - t1 * z0)
    return math.sqrt(c[0] * c[0] + c[1] * c[1] + c[2] * c[2])


def _rate_clamp(beta: float, tau_xy_nm: float, max_rate_rad_s: float) -> float:
    # |ż_G| = β‖τ × z_G‖ ≤ β‖τ_xy‖ (τ_z = 0 after eq. 30), so this β keeps the rate within the limit.
    if tau_xy_nm * beta > max_rate_rad_s:
        return max_rate_rad_s / tau_xy_nm
    return beta


def _exact_clamp(beta: float, rate_per_beta: float, max_rate_rad_s: float) -> float:
    if rate_per_beta * beta > max_rate_rad_s:
        return max_rate_rad_s / rate_per_beta
    return beta


def _radius(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v >= 0.0):
        raise ValueError(f"{name} must be a finite radius >= 0, got {value!r}")
    return v


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not (math.isfinite(v) and v > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return v


# -- batched twins: N conditions as (N,) arrays (tests/test_control.py holds each to its scalar original) --


def omega_in_valve_batch(n1, n2, t0, t1, t2, b) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`_omega_in_valve` on arrays: Ω^∨ in {V} (eqs. 14–18), the same operations in the same order."""
    s = np.sqrt(n1 * n1 + n2 * n2 + 1.0)
    za, zb, zc = n1 / s, n2 / s, 1.0 / s
    zda, zdb, zdc = -b * (t1 * zc - t2 * zb), -b * (t2 * za - t0 * zc), -b * (t0 * zb - t1 * za)  # eq. 14
    norm = np.hypot(zc, zb)
    yb, yc = zc / norm, -zb / norm
    ytdb, ytdc = zdc, -zdb
    proj = yb * ytdb + yc * ytdc
    ydb, ydc = (ytdb - yb * proj) / norm, (ytdc - yc * proj) / norm  # eq. 15
    xa, xb, xc = yb * zc - yc * zb, yc * za - 0.0 * zc, 0.0 * zb - yb * za
    xda = (ydb * zc - ydc * zb) + (yb * zdc - yc * zdb)  # eq. 16
    xdb = (ydc * za - 0.0 * zc) + (yc * zda - 0.0 * zdc)
    xdc = (0.0 * zb - ydb * za) + (0.0 * zdb - yb * zda)
    w0 = 0.0 + 0.5 * (xb * xdc - xc * xdb) + 0.5 * (yb * ydc - yc * ydb) + 0.5 * (zb * zdc - zc * zdb)  # eqs. 17–18
    w1 = 0.0 + 0.5 * (xc * xda - xa * xdc) + 0.5 * (yc * 0.0 - 0.0 * ydc) + 0.5 * (zc * zda - za * zdc)
    w2 = 0.0 + 0.5 * (xa * xdb - xb * xda) + 0.5 * (0.0 * ydb - yb * 0.0) + 0.5 * (za * zdb - zb * zda)
    return w0, w1, w2


def n_dot_batch(n1, n2, t0, t1, t2, b) -> tuple[np.ndarray, np.ndarray]:
    """`_n_dot` on arrays."""
    s = np.sqrt(n1 * n1 + n2 * n2 + 1.0)
    z0, z1, z2 = n1 / s, n2 / s, 1.0 / s
    zd0 = -b * (t1 * z2 - t2 * z1)
    zd1 = -b * (t2 * z0 - t0 * z2)
    zd2 = -b * (t0 * z1 - t1 * z0)
    return (zd0 * z2 - z0 * zd2) / (z2 * z2), (zd1 * z2 - z1 * zd2) / (z2 * z2)


def rate_per_beta_batch(n1, n2, t0, t1, t2) -> np.ndarray:
    """`_rate_per_beta` on arrays: ‖τ × z_G‖."""
    s = np.sqrt(n1 * n1 + n2 * n2 + 1.0)
    z0, z1, z2 = n1 / s, n2 / s, 1.0 / s
    c0, c1, c2 = t1 * z2 - t2 * z1, t2 * z0 - t0 * z2, t0 * z1 - t1 * z0
    return np.sqrt(c0 * c0 + c1 * c1 + c2 * c2)


class StepGeometryBatch:
    """What one control step takes from the kinematics for N conditions (eq. 29): T_G^V's rows as a (3, 4, N)
    array `gv`, n = (n1, n2) (eq. 1, hardware section), and the Jacobian (6, 7, N) for eq. 20. `facing` is
    False where the tool axis does not face the valve (z_V component ≤ 1e-9: `haptic_step` raises there)."""

    __slots__ = ("facing", "gv", "jac", "n1", "n2")

    def __init__(self, q_rad: np.ndarray, t_valve_rows: np.ndarray, tool_offset_m) -> None:
        axes, origins, cols, p = kin.chain_batch(q_rad, tool_offset_m)
        self.jac = kin.jacobian_batch(axes, origins, p)
        r = t_valve_rows  # (3, 4, N) or (3, 4, 1): T_V^R's top rows
        gv = np.empty((3, 4, q_rad.shape[1]))
        r3 = r[:, :3, None] if r.ndim == 2 else r[:, :3]  # r[k, i] (·, N)
        for j in range(3):  # R_Vᵀ R_G, column by column: g_ij = Σ_k r_ki c_jk, summed over k in order
            gv[:, j] = (r3 * cols[j][:, None]).sum(axis=0)
        d = p - r[:, 3]
        gv[:, 3] = (r3 * d[:, None]).sum(axis=0)
        self.gv = gv
        g22 = gv[2, 2]
        self.facing = g22 > 1e-9
        safe = np.where(self.facing, g22, 1.0)
        self.n1, self.n2 = gv[0, 2] / safe, gv[1, 2] / safe


def haptic_step_from_geometry_batch(geo: StepGeometryBatch, t0, t1, t_valve_rows, *, beta, spin_rate, solver=None):
    """The rest of `haptic_step` for N conditions: (ω^R (3, N), q̇ (7, N), V, V̇) from the geometry, τ_xy (eq. 30
    drops τ_z) and β, each (N,). `solver`: a `kin.DlsSolverBatch` carried from tick to tick, for speed."""
    n1, n2 = geo.n1, geo.n2
    zero = np.zeros_like(n1)
    w0, w1, w2 = omega_in_valve_batch(n1, n2, t0, t1, zero, beta)  # eqs. 14–18
    r = t_valve_rows
    omega_r = r[:, 0] * w0 + r[:, 1] * w1 + r[:, 2] * w2  # eq. 19: R_V Ω^∨, (3, N)
    qd = kin.joint_velocities_batch(geo.jac, omega_r, spin_rate, solver)  # eq. 20
    nd1, nd2 = n_dot_batch(n1, n2, t0, t1, zero, beta)
    return omega_r, qd, 0.5 * (n1 * n1 + n2 * n2), n1 * nd1 + n2 * nd2


def haptic_step_batch(q_rad: np.ndarray, t0, t1, t_valve_rows: np.ndarray, *, beta, spin_rate, tool_offset_m):
    """`haptic_step` for N conditions: q (7, N), τ_x and τ_y (N,), T_V^R's top rows (3, 4, N) → (geometry, ω^R,
    q̇, V, V̇)."""
    geo = StepGeometryBatch(q_rad, t_valve_rows, tool_offset_m)
    return (geo, *haptic_step_from_geometry_batch(geo, t0, t1, t_valve_rows, beta=beta, spin_rate=spin_rate))


class AdmittanceBatch:
    """`ConstantAdmittance` and `RateLimitedAdmittance` for N conditions at once: `rate_limited` (N,) bool picks
    the policy per condition; the state (τ_ref, the rate reference) is per condition. Inputs are checked by
    the caller (the sweep engine's safety checks refuse non-finite torques first)."""

    def __init__(self, rate_limited, beta, beta_max, max_rate_rad_s) -> None:
        self.rate_limited = np.asarray(rate_limited, dtype=bool)
        self.beta0 = np.asarray(beta, dtype=float)
        self.beta_max = np.asarray(beta_max, dtype=float)
        self.max_rate_rad_s = np.asarray(max_rate_rad_s, dtype=float)
        self.tau_ref_nm = np.zeros_like(self.beta0)
        self.rate_ref_rad_s = np.zeros_like(self.beta0)
        self._any_adaptive = bool(self.rate_limited.any())

    def beta(self, tau_xy_nm: np.ndarray, tau_xy_filtered_nm: np.ndarray, active: np.ndarray) -> np.ndarray:
        """β for this tick; `active` (N,) says which conditions take a step now (only their state moves)."""
        if not self._any_adaptive:  # every condition constant: β0 and the rate clamp
            with np.errstate(divide="ignore", invalid="ignore"):
                clamp = tau_xy_nm * self.beta0 > self.max_rate_rad_s
                return np.where(clamp, self.max_rate_rad_s / tau_xy_nm, self.beta0)
        rl = self.rate_limited & active
        self.tau_ref_nm = np.where(rl, np.maximum(self.tau_ref_nm, tau_xy_filtered_nm), self.tau_ref_nm)
        scale = np.maximum(tau_xy_filtered_nm, tau_xy_nm)
        with np.errstate(divide="ignore", invalid="ignore"):
            grown = np.minimum(self.beta_max, self.beta0 * np.maximum(1.0, self.tau_ref_nm / scale))
            beta = np.where(self.rate_limited, np.where(scale <= 0.0, self.beta_max, grown), self.beta0)
            clamp = tau_xy_nm * beta > self.max_rate_rad_s  # _rate_clamp
            return np.where(clamp, self.max_rate_rad_s / tau_xy_nm, beta)

    def limit(self, beta: np.ndarray, rate_per_beta: np.ndarray, active: np.ndarray) -> np.ndarray:
        """β after the exact rate bounds (`limit` of the two policies)."""
        if not self._any_adaptive:
            with np.errstate(divide="ignore", invalid="ignore"):
                clamp = rate_per_beta * beta > self.max_rate_rad_s
                return np.where(clamp, self.max_rate_rad_s / rate_per_beta, beta)
        rl = self.rate_limited & active
        self.rate_ref_rad_s = np.where(rl, np.maximum(self.rate_ref_rad_s, self.beta0 * rate_per_beta),
                                       self.rate_ref_rad_s)  # fmt: skip
        with np.errstate(divide="ignore", invalid="ignore"):
            held = np.where(rl & (beta * rate_per_beta > self.rate_ref_rad_s),
                            np.maximum(self.beta0, self.rate_ref_rad_s / rate_per_beta), beta)  # fmt: skip
            return np.where(rate_per_beta * held > self.max_rate_rad_s, self.max_rate_rad_s / rate_per_beta, held)
