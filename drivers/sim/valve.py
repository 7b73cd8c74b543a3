"""The paper's quasi-static valve interaction model (eqs. 1–13), from first principles.

Frames: everything here is in the valve frame {V} (origin at the valve centre, z_V its turning
axis). The gripper axis is z_G = (n1, n2, 1)/σ (eq. 1); θ turns the gripper's contact pair about
z_G, α the valve's about z_V. Two linear springs of stiffness k join the contact pairs (eq. 8).

Sign (docs/model.md): eqs. 11–12 call f± "the force acting on the gripper contacts", but
f± = k(c_G± − c_V±) is the spring force on the *valve* contact (the force on the gripper is −f±).
So eq. 13's τ_G is the torque the gripper exerts on the valve, the reaction that an F/T sensor
under the valve measures. The update law (eq. 14) is stable for exactly this sign, so this module
returns eq. 13 as written; `torque_on_gripper` is its negative, the physical torque on the gripper.

These functions run inside the control loop: they use scalar math, not small numpy arrays.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

_ZERO3 = (0.0, 0.0, 0.0)


def _check_finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise ValueError(f"{name} must be finite, got {v!r}")


def _check_positive(**values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v > 0.0):
            raise ValueError(f"{name} must be a finite number > 0, got {v!r}")


def _vec3(name: str, v: Sequence[float]) -> tuple[float, float, float]:
    if len(v) != 3:
        raise ValueError(f"{name} must have 3 components, got {len(v)}")
    x, y, z = (float(c) for c in v)
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        raise ValueError(f"{name} must be finite, got {tuple(v)!r}")
    return x, y, z


def _frame_scalars(n1: float, n2: float) -> tuple[float, ...]:
    """x_G, y_G, z_G of eqs. 1–2 as 9 floats (x_V = (1, 0, 0) makes y_G ⊥ x_V)."""
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)  # σ
    r1 = math.sqrt(n2 * n2 + 1.0)  # ‖z_G × x_V‖·σ
    # z_G × x_V = (0, z3, −z2)  →  y_G = (0, 1, −n2)/ρ1                      (eq. 2)
    # x_G = y_G × z_G = (1 + n2², −n1·n2, −n1)/(ρ1·σ)                          (eq. 2)
    return (
        (1.0 + n2 * n2) / (r1 * s), -n1 * n2 / (r1 * s), -n1 / (r1 * s),
        0.0, 1.0 / r1, -n2 / r1,
        n1 / s, n2 / s, 1.0 / s,
    )  # fmt: skip


def gripper_frame(n1: float, n2: float) -> np.ndarray:
    """R_G = [x_G y_G z_G] in {V} (eqs. 1–3)."""
    _check_finite(n1=n1, n2=n2)
    xg0, xg1, xg2, yg0, yg1, yg2, zg0, zg1, zg2 = _frame_scalars(n1, n2)
    return np.array([[xg0, yg0, zg0], [xg1, yg1, zg1], [xg2, yg2, zg2]])


def equilibrium_valve_angle(theta: float, n1: float, n2: float) -> float:
    """α*(θ, n1, n2): the valve angle that minimises the strain energy E (eqs. 9–10).

    E(α) = k(‖g − v(α)‖² + ‖p_G‖²) with g = r_G(cos θ x_G + sin θ y_G), so the minimum is where
    v(α) points along g's projection on the valve plane: α* = atan2(g_y, g_x). Eq. 10's arctangent
    of the ratio is the same angle only when cos θ > 0; on the other branch it is E's maximum.
    """
    _check_finite(theta=theta, n1=n1, n2=n2)
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    c, sn = math.cos(theta), math.sin(theta)
    return math.atan2(s * sn - n1 * n2 * c, (1.0 + n2 * n2) * c)  # eq. 10, minimising branch


def contact_points(
    theta: float, alpha: float, n1: float, n2: float, *, r_g: float, r_v: float,
    p_g: Sequence[float] = _ZERO3,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:  # fmt: skip
    """c_G⁺, c_G⁻, c_V⁺, c_V⁻ in {V} (eqs. 4–7)."""
    _check_finite(theta=theta, alpha=alpha)
    _check_positive(r_g=r_g, r_v=r_v)
    p = np.array(_vec3("p_g", p_g))
    r = gripper_frame(n1, n2)
    g = r_g * (math.cos(theta) * r[:, 0] + math.sin(theta) * r[:, 1])
    v = r_v * np.array([math.cos(alpha), math.sin(alpha), 0.0])
    return g + p, -g + p, v, -v  # c(θ + π) = −(c(θ) − p) + p


def strain_energy(
    alpha: float, theta: float, n1: float, n2: float, *, k: float, r_g: float, r_v: float,
    p_g: Sequence[float] = _ZERO3,
) -> float:  # fmt: skip
    """E(α, θ) of eq. 8 (J)."""
    _check_positive(k=k)
    cgp, cgm, cvp, cvm = contact_points(theta, alpha, n1, n2, r_g=r_g, r_v=r_v, p_g=p_g)
    return 0.5 * k * (float(np.sum((cgp - cvp) ** 2)) + float(np.sum((cgm - cvm) ** 2)))


def contact_forces(
    theta: float, n1: float, n2: float, *, k: float, r_g: float, r_v: float,
    p_g: Sequence[float] = _ZERO3,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """f⁺, f⁻ of eqs. 11–12 at α* (N): the spring forces on the valve contacts (see module doc)."""
    _check_positive(k=k)
    alpha = equilibrium_valve_angle(theta, n1, n2)
    cgp, cgm, cvp, cvm = contact_points(theta, alpha, n1, n2, r_g=r_g, r_v=r_v, p_g=p_g)
    return k * (cgp - cvp), k * (cgm - cvm)


def gripper_torque(
    theta: float, n1: float, n2: float, *, k: float, r_g: float, r_v: float,
    p_g: Sequence[float] = _ZERO3,
) -> np.ndarray:  # fmt: skip
    """τ_G of eq. 13 in {V} (N·m), about the valve origin: c_G⁺ × f⁺ + c_G⁻ × f⁻ at α*.

    This is the torque the gripper applies to the valve (the reaction measured under the valve),
    which is what the update law of eq. 14 expects. Its z_V component is zero at α* (∂E/∂α = 0).
    """
    _check_finite(theta=theta, n1=n1, n2=n2)
    _check_positive(k=k, r_g=r_g, r_v=r_v)
    px, py, pz = p_g if p_g is _ZERO3 else _vec3("p_g", p_g)
    return np.array(_gripper_torque_scalars(theta, n1, n2, k, r_g, r_v, px, py, pz))


def _gripper_torque_scalars(
    theta: float, n1: float, n2: float, k: float, r_g: float, r_v: float, px: float, py: float, pz: float
) -> tuple[float, float, float]:
    """`gripper_torque` unchecked, as 3 floats (the simulated world's per-tick call)."""
    xg0, xg1, xg2, yg0, yg1, yg2, _, _, _ = _frame_scalars(n1, n2)
    c, s = math.cos(theta), math.sin(theta)
    g0, g1, g2 = r_g * (c * xg0 + s * yg0), r_g * (c * xg1 + s * yg1), r_g * (c * xg2 + s * yg2)
    a = math.atan2(g1, g0)  # α*, eq. 10 (same as equilibrium_valve_angle, without re-checking)
    v0, v1 = r_v * math.cos(a), r_v * math.sin(a)
    t0 = t1 = t2 = 0.0
    for sign in (1.0, -1.0):  # the + and − contact pairs, eqs. 5 and 7
        cg0, cg1, cg2 = sign * g0 + px, sign * g1 + py, sign * g2 + pz  # eq. 4
        f0, f1, f2 = k * (cg0 - sign * v0), k * (cg1 - sign * v1), k * cg2  # eqs. 11–12
        t0 += cg1 * f2 - cg2 * f1  # eq. 13
        t1 += cg2 * f0 - cg0 * f2
        t2 += cg0 * f1 - cg1 * f0
    return t0, t1, t2


def torque_on_gripper(
    theta: float, n1: float, n2: float, *, k: float, r_g: float, r_v: float,
    p_g: Sequence[float] = _ZERO3,
) -> np.ndarray:  # fmt: skip
    """The physical torque the springs exert on the gripper (N·m, {V}): −τ_G of eq. 13."""
    return -gripper_torque(theta, n1, n2, k=k, r_g=r_g, r_v=r_v, p_g=p_g)


def spin_angle(rotation_gripper_in_valve: np.ndarray) -> tuple[float, float, float]:
    """(n1, n2, θ) of an actual gripper orientation R (3×3, {G} in {V}).

    n comes from R's third column (as in the paper's hardware section); θ is the angle of R's x
    axis about z_G from the model's x_G(n) of eq. 2, so R = R_G(n)·Rz(θ).
    """
    rows = np.asarray(rotation_gripper_in_valve, dtype=float).tolist()
    a, b, c = rows[0], rows[1], rows[2]
    return _spin_angle_scalars(a[0], b[0], c[0], a[2], b[2], c[2])


def _spin_angle_scalars(x0: float, x1: float, x2: float, z0: float, z1: float, z2: float) -> tuple[float, float, float]:
    """`spin_angle` from R's first (x) and third (z) columns as scalars."""
    if not z2 > 0.0:
        raise ValueError(f"gripper axis z_G·z_V = {z2:.3g}: must be > 0 (gripper facing the valve)")
    n1, n2 = z0 / z2, z1 / z2
    xg0, xg1, xg2, yg0, yg1, yg2, _, _, _ = _frame_scalars(n1, n2)
    theta = math.atan2(x0 * yg0 + x1 * yg1 + x2 * yg2, x0 * xg0 + x1 * xg1 + x2 * xg2)
    return n1, n2, theta


# -- batched twins: N conditions as arrays of shape (N,) (tests/test_valve_model.py holds them to the above) --


def _frame_batch(n1: np.ndarray, n2: np.ndarray) -> tuple[np.ndarray, ...]:
    """`_frame_scalars` on arrays: x_G, y_G, z_G of eqs. 1–2 as 9 arrays."""
    s = np.sqrt(n1 * n1 + n2 * n2 + 1.0)  # σ
    r1 = np.sqrt(n2 * n2 + 1.0)
    r1s = r1 * s
    zero = np.zeros_like(n1)
    return ((1.0 + n2 * n2) / r1s, -n1 * n2 / r1s, -n1 / r1s, zero, 1.0 / r1, -n2 / r1, n1 / s, n2 / s, 1.0 / s)


def gripper_torque_batch(theta, n1, n2, k, r_g, r_v, px, py, pz, *, frame=None) -> tuple[np.ndarray, ...]:
    """`_gripper_torque_scalars` (eq. 13, unchecked) on arrays: τ_G in {V} as three (N,) arrays. `frame`:
    `_frame_batch(n1, n2)` when the caller has it already."""
    xg0, xg1, xg2, yg0, yg1, yg2, _, _, _ = _frame_batch(n1, n2) if frame is None else frame
    c, s = np.cos(theta), np.sin(theta)
    g0, g1, g2 = r_g * (c * xg0 + s * yg0), r_g * (c * xg1 + s * yg1), r_g * (c * xg2 + s * yg2)
    a = np.arctan2(g1, g0)  # α*, eq. 10
    v0, v1 = r_v * np.cos(a), r_v * np.sin(a)
    t0 = t1 = t2 = 0.0
    for sign in (1.0, -1.0):  # the + and − contact pairs, eqs. 5 and 7
        cg0, cg1, cg2 = sign * g0 + px, sign * g1 + py, sign * g2 + pz  # eq. 4
        f0, f1, f2 = k * (cg0 - sign * v0), k * (cg1 - sign * v1), k * cg2  # eqs. 11–12
        t0 = t0 + (cg1 * f2 - cg2 * f1)  # eq. 13
        t1 = t1 + (cg2 * f0 - cg0 * f2)
        t2 = t2 + (cg0 * f1 - cg1 * f0)
    return t0, t1, t2


def spin_angle_batch(x0, x1, x2, z0, z1, z2, *, with_frame: bool = False):
    """`_spin_angle_scalars` on arrays: (n1, n2, θ) from R's x and z columns (and the frame of eq. 2 at n, with
    `with_frame`). The caller checks z2 > 0 (where it is not, the values are not meaningful)."""
    n1, n2 = z0 / z2, z1 / z2
    frame = _frame_batch(n1, n2)
    xg0, xg1, xg2, yg0, yg1, yg2, _, _, _ = frame
    theta = np.arctan2(x0 * yg0 + x1 * yg1 + x2 * yg2, x0 * xg0 + x1 * xg1 + x2 * xg2)
    return (n1, n2, theta, frame) if with_frame else (n1, n2, theta)
