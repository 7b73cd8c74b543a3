"""Kinova Gen3 7-DoF kinematics (classical DH), the tool point, eq. 20 and eq. 29.

DH table (../reference/hardware.md, checked against Kinova's URDF): T_i = Rz(θ_i)·Tz(d_i)·Rx(α_i)
(all a_i = 0), preceded by a fixed base → 0 rotation Rx(π). Joint i turns about z of frame i−1.
Joint 7's axis is anti-parallel to the end-effector (and tool) z axis: q̇7 > 0 spins the tool about
its own −z. The tool point lies on that axis, `tool_offset_m` along the flange z (Robotiq 2F-85:
0.12 m), so spinning joint 7 does not move it.

Misalignment convention (used throughout the project): the tilt angles are the projections of z_G
onto the valve's yz and xz planes, θx = atan2(−z_y, z_z) (roll about x_V), θy = atan2(z_x, z_z)
(pitch about y_V). With z_G ∝ (n1, n2, 1): θy = atan(n1), θx = −atan(n2), exactly invertible.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from scipy.linalg.blas import dsyrk as _syrk
from scipy.linalg.lapack import dgesdd as _gesdd
from scipy.linalg.lapack import dgesv as _gesv
from scipy.linalg.lapack import dpotrf as _potrf

N_JOINTS = 7
ROBOTIQ_2F85_OFFSET_M = 0.120

_D = np.array([-0.2848, -0.0118, -0.4208, -0.0128, -0.3143, 0.0, -0.1674])  # d_i (m)
_THETA0 = np.array([0.0, math.pi, math.pi, math.pi, math.pi, math.pi, math.pi])  # θ_i = q_i + offset
_ALPHA = np.array([math.pi / 2] * 6 + [math.pi])

# Position limits (rad); joints 1, 3, 5, 7 are continuous.
JOINT_LIMITS_RAD = np.radians(
    [[-np.inf, np.inf], [-128.9, 128.9], [-np.inf, np.inf], [-147.8, 147.8],
     [-np.inf, np.inf], [-120.3, 120.3], [-np.inf, np.inf]]
)  # fmt: skip
JOINT_SPEED_LIMITS_RAD_S = np.radians([80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0])
# Kinova's Home is (0, 15, 180, 230, 0, 55, 90)° in the arm's [0, 360) readout; joint 4 is limited, so −130°.
HOME_Q_RAD = np.radians([0.0, 15.0, 180.0, -130.0, 0.0, 55.0, 90.0])

# Damped least squares near singularities (Nakamura & Hanafusa; Chiaverini's σ_min schedule).
_DLS_SIGMA_MIN = 0.04
_DLS_LAMBDA_MAX = 0.04


def _as_q(q: Sequence[float]) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (N_JOINTS,):
        raise ValueError(f"q must have shape (7,), got {q.shape}")
    if not math.isfinite(float(q.sum())):  # NaN or ±inf anywhere makes the sum non-finite
        raise ValueError(f"q must be finite, got {q}")
    return q


_LIMITED = np.isfinite(JOINT_LIMITS_RAD[:, 1])


def wrap_limited_joints(q: np.ndarray) -> np.ndarray:
    """Joints with position limits to (−π, π]; continuous joints keep their turns."""
    out = np.array(q, dtype=float)
    out[_LIMITED] = np.pi - np.mod(np.pi - out[_LIMITED], 2.0 * np.pi)
    return out


_LIMITED_JOINTS = [(j, float(JOINT_LIMITS_RAD[j, 1])) for j in range(N_JOINTS) if math.isfinite(JOINT_LIMITS_RAD[j, 1])]


def check_joint_limits(q_rad: np.ndarray, *, margin_rad: float = 0.0) -> None:
    """Raise ValueError naming the first joint outside its limits (less a margin)."""
    q = q_rad.tolist()  # scalars: this runs before every position command
    for j, hi in _LIMITED_JOINTS:
        if abs(q[j]) > hi - margin_rad:
            _raise_limit(q, j, margin_rad)


def _raise_limit(q: list[float], j: int, margin_rad: float) -> None:
    raise ValueError(
        f"joint {j + 1} at {math.degrees(q[j]):.1f}° is outside its limits "
        f"±{math.degrees(JOINT_LIMITS_RAD[j, 1]):.1f}° (margin {math.degrees(margin_rad):.1f}°)"
    )


def _q_list(q: Sequence[float]) -> list[float]:
    """q as 7 checked Python floats (the hot path's `_as_q`: no array is made for a float64 (7,) array)."""
    if type(q) is np.ndarray and q.shape == (N_JOINTS,) and q.dtype == np.float64:
        values = q.tolist()
    else:
        values = _as_q(q).tolist()
    if not math.isfinite(sum(values)):  # NaN or ±inf anywhere makes the sum non-finite
        raise ValueError(f"q must be finite, got {np.asarray(q)}")
    return values


def _chain_scalar(q: Sequence[float], tool_offset_m: float) -> tuple[list, list, list, list]:
    """Walk the DH chain in scalars: joint axes, joint origins, the tool's rotation columns and position.

    With a_i = 0, T_i = Rz(θ)·Tz(d)·Rx(α) only mixes the previous frame's x and y columns and moves
    along its z, so each step costs a few multiplications (numpy on 3-vectors is ~50× slower here).
    Joints 1–6 have α = π/2 and joint 7 α = π (the DH table), so the loop needs no branch.
    `q` is a sequence of 7 floats (a list is fastest; an array is converted).
    """
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0  # base → 0: Rx(π)
    p0 = p1 = p2 = 0.0
    axes, origins = [], []
    cos, sin = math.cos, math.sin
    q0, q1, q2, q3, q4, q5, q6 = q.tolist() if isinstance(q, np.ndarray) else q
    for qi, (th0, d) in zip((q0, q1, q2, q3, q4, q5), _DH_HALF_PI_ROWS, strict=True):  # α = π/2
        axes.append((z0, z1, z2))
        origins.append((p0, p1, p2))
        th = qi + th0
        c, s = cos(th), sin(th)
        p0, p1, p2 = p0 + d * z0, p1 + d * z1, p2 + d * z2
        # x' = c·x + s·y, y' = z, z' = s·x − c·y
        x0, x1, x2, y0, y1, y2, z0, z1, z2 = (c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2, z0, z1, z2,
                                              s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2)  # fmt: skip
    axes.append((z0, z1, z2))
    origins.append((p0, p1, p2))
    th = q6 + _THETA0_L[6]
    c, s = cos(th), sin(th)
    d = _D_L[6]
    p0, p1, p2 = p0 + d * z0, p1 + d * z1, p2 + d * z2
    # α = π: x' = c·x + s·y, y' = s·x − c·y, z' = −z
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = (c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2,
                                          s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2, -z0, -z1, -z2)  # fmt: skip
    t = tool_offset_m
    return axes, origins, [(x0, x1, x2), (y0, y1, y2), (z0, z1, z2)], [p0 + t * z0, p1 + t * z1, p2 + t * z2]


_D_L = _D.tolist()
_THETA0_L = _THETA0.tolist()
_HALF_PI_ROW = [a == math.pi / 2 for a in _ALPHA.tolist()]
if _HALF_PI_ROW != [True] * 6 + [False] or _ALPHA[6] != math.pi:
    raise AssertionError("_chain_scalar assumes α = π/2 for joints 1–6 and α = π for joint 7")
_DH_HALF_PI_ROWS = tuple(zip(_THETA0_L[:6], _D_L[:6], strict=True))


def _transform_from_scalars(cols: list, p: list) -> np.ndarray:
    (x0, x1, x2), (y0, y1, y2), (z0, z1, z2) = cols
    return np.array([[x0, y0, z0, p[0]], [x1, y1, z1, p[1]], [x2, y2, z2, p[2]], [0.0, 0.0, 0.0, 1.0]])


def _jacobian_columns(axes: list, origins: list, p: list) -> list[tuple[float, ...]]:
    """The Jacobian's 7 columns [z × (p − o); z] as 6-tuples (scalars: the control step's form)."""
    px, py, pz = p
    cols = []
    for (ax, ay, az), (ox, oy, oz) in zip(axes, origins, strict=True):
        rx, ry, rz = px - ox, py - oy, pz - oz
        cols.append((ay * rz - az * ry, az * rx - ax * rz, ax * ry - ay * rx, ax, ay, az))
    return cols


def _chain(q: np.ndarray, tool_offset_m: float) -> tuple[list, list, np.ndarray]:
    """Joint axes and origins (lists of 3-tuples, base frame) and the base → tool transform."""
    axes, origins, cols, p = _chain_scalar(q, tool_offset_m)
    return axes, origins, _transform_from_scalars(cols, p)


def forward_kinematics(q: Sequence[float], tool_offset_m: float = 0.0) -> np.ndarray:
    """Base → tool frame (4×4): the flange (end effector) moved `tool_offset_m` along its z."""
    _, _, cols, p = _chain_scalar(_q_list(q), float(tool_offset_m))
    return _transform_from_scalars(cols, p)


def gripper_transform(offset_m: float = ROBOTIQ_2F85_OFFSET_M, yaw_rad: float = 0.0) -> np.ndarray:
    """T_G^E: the gripper frame in the flange frame, `offset_m` along the flange z and turned by
    `yaw_rad` about it (how the gripper is mounted; the fingers' closing line is the gripper's x)."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [0.0, 0.0, offset_m])


def gripper_pose(q: Sequence[float], t_gripper_in_flange: np.ndarray) -> np.ndarray:
    """T_G^R = FK(q)·T_G^E (eq. 29's second line) for any gripper transform."""
    return forward_kinematics(q) @ np.asarray(t_gripper_in_flange, dtype=float)


def _jacobian_from_chain(axes: list, origins: list, tool: np.ndarray) -> np.ndarray:
    return np.array(_jacobian_columns(axes, origins, tool[:3, 3].tolist())).T


def geometric_jacobian(q: Sequence[float], tool_offset_m: float = 0.0) -> np.ndarray:
    """6×7 geometric Jacobian at the tool point: rows [v; ω] in the base frame."""
    axes, origins, _, p = _chain_scalar(_q_list(q), float(tool_offset_m))
    return np.array(_jacobian_columns(axes, origins, p)).T


def kinematics(q: Sequence[float], tool_offset_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Both the base → tool transform and the Jacobian, from one pass over the chain."""
    axes, origins, cols, p = _chain_scalar(_q_list(q), float(tool_offset_m))
    return _transform_from_scalars(cols, p), np.array(_jacobian_columns(axes, origins, p)).T


def kinematics_scalar(q: Sequence[float], tool_offset_m: float = 0.0) -> tuple[list, list, list[tuple[float, ...]]]:
    """`kinematics` for the control step, in scalars: the tool's rotation columns [x, y, z] (3-tuples),
    its position [px, py, pz], and the Jacobian's 7 columns [v; ω] as 6-tuples. No array is made."""
    axes, origins, cols, p = _chain_scalar(_q_list(q), float(tool_offset_m))
    return cols, p, _jacobian_columns(axes, origins, p)


_DLS_SIGMA_MIN2_I = _DLS_SIGMA_MIN**2 * np.eye(6)


def dls_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a·x ≈ b: the exact solve when a is well conditioned, damped near a singularity.

    The damping λ² = (1 − (σ_min/σ₀)²)·λ_max² acts only when the smallest singular value σ_min is
    below σ₀ = _DLS_SIGMA_MIN. For a square `a` one Cholesky factorisation decides that without the
    SVD: aᵀa − σ₀²I is positive definite exactly when σ_min > σ₀, and then λ = 0 and x is the plain
    LU solve (the same x as the SVD route, to rounding; 4× cheaper). Otherwise, the SVD.
    """
    if a.shape == (6, 6):
        m = _syrk(1.0, a.T, beta=-1.0, c=_DLS_SIGMA_MIN2_I)  # aᵀa − σ₀²I in one BLAS call (upper triangle)
        if _potrf(m, overwrite_a=1, clean=0)[1] == 0:
            _, _, x, info = _gesv(a, b)
            if info == 0:
                return x
    return _dls_svd(a, b)


def _dls_svd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    u, sv, vt, info = _gesdd(a)  # LAPACK directly: numpy's wrapper costs twice the decomposition
    if info != 0:
        raise np.linalg.LinAlgError(f"SVD did not converge (LAPACK info {info})")
    smin = sv[-1]
    lam2 = 0.0 if smin >= _DLS_SIGMA_MIN else (1.0 - (smin / _DLS_SIGMA_MIN) ** 2) * _DLS_LAMBDA_MAX**2
    return vt.T @ ((sv / (sv * sv + lam2)) * (u.T @ b))


def joint_velocities_scalar(jac_cols: list[tuple[float, ...]], omega_in_base: Sequence[float],
                            spin_rate: float) -> np.ndarray:  # fmt: skip
    """Eq. 20 (`joint_velocities`) from the Jacobian's columns as `kinematics_scalar` gives them."""
    qd7 = -float(spin_rate)
    if not math.isfinite(qd7):
        raise ValueError(f"spin_rate must be finite, got {spin_rate!r}")
    w0, w1, w2 = omega_in_base
    if not math.isfinite(w0 + w1 + w2):
        raise ValueError(f"omega_in_base must be 3 finite values, got {omega_in_base!r}")
    c7 = jac_cols[6]
    rhs = [-c7[0] * qd7, -c7[1] * qd7, -c7[2] * qd7, w0, w1, w2]
    a = np.array(jac_cols[:6]).T  # rows of this array are the Jacobian's columns: .T is Fortran-ordered
    x = dls_solve(a, np.array(rhs))  # eq. 20, guarded
    qd = np.empty(N_JOINTS)
    qd[:6] = x
    qd[6] = qd7
    return qd


def joint_velocities(
    q: Sequence[float],
    omega_in_base: Sequence[float],
    spin_rate: float,
    tool_offset_m: float = 0.0,
    *,
    jacobian: np.ndarray | None = None,
) -> np.ndarray:
    """Eq. 20: q̇ (rad/s) that turns the tool at ω^R (rad/s, base frame) about a fixed tool point,
    while joint 7 spins the gripper at `spin_rate` about its own +z.

    Joint 7 is anti-parallel to the tool z, so q̇7 = −spin_rate. Joints 1–6 solve the reduced
    Jacobian for [0; ω^R] less joint 7's linear contribution (zero when the tool is on its axis),
    so the tool's total angular velocity is ω^R + spin_rate·z_tool, as in the paper.
    """
    omega = np.asarray(omega_in_base, dtype=float)
    if omega.shape != (3,) or not math.isfinite(float(omega.sum())):
        raise ValueError(f"omega_in_base must be 3 finite values, got {omega_in_base!r}")
    if not math.isfinite(spin_rate):
        raise ValueError(f"spin_rate must be finite, got {spin_rate!r}")
    jac = geometric_jacobian(q, tool_offset_m) if jacobian is None else jacobian
    qd7 = -float(spin_rate)
    rhs = np.empty(6)
    rhs[:3] = -jac[:3, 6] * qd7
    rhs[3:] = omega
    qd = np.empty(N_JOINTS)
    qd[:6] = dls_solve(np.asarray(jac[:, :6], dtype=float), rhs)  # eq. 20, guarded
    qd[6] = qd7
    return qd


def gripper_in_valve(t_tool_in_base: np.ndarray, t_valve_in_base: np.ndarray) -> np.ndarray:
    """T_G^V (eq. 29): the tool (gripper) frame in the valve frame, from FK and the valve pose."""
    r, p = t_valve_in_base[:3, :3], t_valve_in_base[:3, 3]
    out = np.empty((4, 4))
    out[:3, :3] = r.T @ t_tool_in_base[:3, :3]
    out[:3, 3] = r.T @ (t_tool_in_base[:3, 3] - p)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def misalignment_from_rotation(r_gripper_in_valve: np.ndarray) -> tuple[float, float]:
    """(n1, n2) from R_G^V's third column divided by its third component (eq. 1, hardware section)."""
    z0, z1, z2 = (float(v) for v in r_gripper_in_valve[:3, 2])
    if not z2 > 1e-9:
        raise ValueError(f"tool axis has z_V component {z2:.3g}: the gripper does not face the valve")
    return z0 / z2, z1 / z2


def tilt_from_n(n1: float, n2: float) -> tuple[float, float]:
    """(θx, θy) in rad from n (the convention in the module doc)."""
    return -math.atan(n2), math.atan(n1)


def n_from_tilt(tilt_x_rad: float, tilt_y_rad: float) -> tuple[float, float]:
    """(n1, n2) from (θx, θy) in rad; inverse of tilt_from_n."""
    return math.tan(tilt_y_rad), -math.tan(tilt_x_rad)


def rotation_from_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw)·Ry(pitch)·Rx(roll) (extrinsic X-Y-Z, as Kortex reports tool poses), rad."""
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch),
                              math.cos(yaw), math.sin(yaw))  # fmt: skip
    return np.array(
        [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
         [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
         [-sp, cp * sr, cp * cr]]
    )  # fmt: skip


def rpy_from_rotation(r: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in rad with R = Rz(yaw)·Ry(pitch)·Rx(roll): the inverse of rotation_from_rpy.

    Pitch in [-π/2, π/2]; at pitch ±π/2 (gimbal lock) only roll ∓ yaw is defined, and roll is set to 0."""
    r = np.asarray(r, dtype=float)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    if abs(r[2, 0]) < 1.0 - 1e-12:
        return math.atan2(r[2, 1], r[2, 2]), pitch, math.atan2(r[1, 0], r[0, 0])
    return 0.0, pitch, math.atan2(-r[0, 1], r[1, 1])


def transform(rotation: np.ndarray, position: Sequence[float]) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation
    t[:3, 3] = position
    return t


def rotation_error(r_target: np.ndarray, r_actual: np.ndarray) -> np.ndarray:
    """Axis-angle vector (base frame) that turns r_actual into r_target."""
    r = r_target @ r_actual.T
    cos = max(-1.0, min(1.0, (np.trace(r) - 1.0) / 2.0))
    angle = math.acos(cos)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:  # near π the skew part vanishes: use the symmetric part
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        axis *= np.sign(np.where(np.abs(w) > 1e-12, w, 1.0))
        return angle * axis / np.linalg.norm(axis)
    return angle * w / (2.0 * math.sin(angle))


def inverse_kinematics(
    t_target_in_base: np.ndarray,
    q_seed: Sequence[float],
    tool_offset_m: float = 0.0,
    *,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-6,
    max_iter: int = 200,
) -> np.ndarray:
    """Joint angles placing the tool at a target pose, by damped Newton steps from q_seed.

    The seventh degree of freedom stays near the seed (the minimum-norm step). Raises ValueError
    when the target is not reached (out of reach, or past a joint limit).
    """
    q = _as_q(q_seed).copy()
    for _ in range(max_iter):
        tool, jac = kinematics(q, tool_offset_m)
        err = np.concatenate([t_target_in_base[:3, 3] - tool[:3, 3],
                              rotation_error(t_target_in_base[:3, :3], tool[:3, :3])])  # fmt: skip
        if np.linalg.norm(err[:3]) < tol_m and np.linalg.norm(err[3:]) < tol_rad:
            q = wrap_limited_joints(q)
            check_joint_limits(q)
            return q
        step = jac.T @ np.linalg.solve(jac @ jac.T + 1e-6 * np.eye(6), err)
        scale = min(1.0, 0.3 / max(1e-12, float(np.max(np.abs(step)))))  # at most 0.3 rad a step
        q += scale * step
    raise ValueError(
        f"IK did not converge: position error {np.linalg.norm(err[:3]) * 1000:.1f} mm, "
        f"orientation error {math.degrees(np.linalg.norm(err[3:])):.2f}° (target out of reach?)"
    )


# -- batched twins: N configurations as arrays, the batch on the last axis ------------------------
# The same operations as the scalar functions above, in the same order, on (…, N) arrays (each
# component of a vector a contiguous row of N values): the sweep engine advances N conditions in
# lockstep with them. tests/test_kinematics.py holds each against its scalar original.


def chain_batch(q: np.ndarray, tool_offset_m) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`_chain_scalar` for q of shape (7, N): joint axes (7, 3, N), joint origins (7, 3, N), the tool's
    rotation columns (3, 3, N) (index 0: x, 1: y, 2: z) and its position (3, N). tool_offset_m: float or (N,)."""
    n = q.shape[1]
    th = q + _THETA0[:, None]
    cos, sin = np.cos(th), np.sin(th)
    x = np.zeros((3, n))
    y = np.zeros((3, n))
    z = np.zeros((3, n))
    x[0], y[1], z[2] = 1.0, -1.0, -1.0  # base → 0: Rx(π)
    p = np.zeros((3, n))
    axes = np.empty((7, 3, n))
    origins = np.empty((7, 3, n))
    for i, d in enumerate(_D_L[:6]):  # α = π/2
        axes[i] = z
        origins[i] = p
        c, s = cos[i], sin[i]
        p = p + d * z
        x, y, z = c * x + s * y, z, s * x - c * y  # x' = c·x + s·y, y' = z, z' = s·x − c·y
    axes[6] = z
    origins[6] = p
    c, s = cos[6], sin[6]
    p = p + _D_L[6] * z
    x, y, z = c * x + s * y, s * x - c * y, -z  # α = π
    return axes, origins, np.stack([x, y, z]), p + tool_offset_m * z


def jacobian_batch(axes: np.ndarray, origins: np.ndarray, p: np.ndarray) -> np.ndarray:
    """`_jacobian_columns` batched: the Jacobian (6, 7, N), rows [v; ω], from `chain_batch`'s outputs."""
    r = p[None] - origins  # (7, 3, N)
    a0, a1, a2 = axes[:, 0], axes[:, 1], axes[:, 2]
    r0, r1, r2 = r[:, 0], r[:, 1], r[:, 2]
    return np.stack([a1 * r2 - a2 * r1, a2 * r0 - a0 * r2, a0 * r1 - a1 * r0, a0, a1, a2])


def _solve_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x with a·x = b for a (m, m, N), b (m, N): Gaussian elimination with partial pivoting, as LAPACK's
    gesv (the same pivots; the operations in another order, so x agrees to rounding, not bit for bit)."""
    m, _, n = a.shape
    aug = np.concatenate([a, b[:, None]], axis=1)  # (m, m+1, N), a copy
    cols = np.arange(n)
    for k in range(m):
        piv = k + np.argmax(np.abs(aug[k:, k]), axis=0)  # (N,)
        swap = piv != k
        if swap.any():
            rows = aug[k].copy()
            aug[k] = aug[piv, :, cols].T
            aug[piv, :, cols] = rows.T
        factor = aug[k + 1 :, k] / aug[k, k]  # (m-k-1, N)
        aug[k + 1 :, k:] -= factor[:, None] * aug[k, k:][None]
    x = np.empty((m, n))
    for k in range(m - 1, -1, -1):
        acc = aug[k, m] - (aug[k, k + 1 : m] * x[k + 1 :]).sum(axis=0) if k < m - 1 else aug[k, m]
        x[k] = acc / aug[k, k]
    return x


def _well_conditioned_batch(a: np.ndarray) -> np.ndarray:
    """`dls_solve`'s test, batched: aᵀa − σ₀²I positive definite (σ_min(a) > σ₀), by Cholesky's pivots."""
    m = np.einsum("ijn,ikn->jkn", a, a)
    m[np.arange(6), np.arange(6)] -= _DLS_SIGMA_MIN**2
    ok = np.ones(a.shape[2], dtype=bool)
    for k in range(6):
        d = m[k, k]
        ok &= d > 0.0
        d = np.where(ok, d, 1.0)
        col = m[k + 1 :, k] / d
        m[k + 1 :, k + 1 :] -= col[:, None] * m[k, k + 1 :][None]
    return ok


def dls_solve_batch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """`dls_solve` for a (6, 6, N) and b (6, N): the plain solve where σ_min > σ₀, the damped SVD elsewhere."""
    x = _solve_batch(a, b)
    bad = ~_well_conditioned_batch(a)
    for i in np.flatnonzero(bad):  # near a singularity (rare): the scalar route, matrix by matrix
        x[:, i] = _dls_svd(np.asfortranarray(a[:, :, i]), b[:, i])
    return x


def joint_velocities_batch(jac: np.ndarray, omega_in_base: np.ndarray, spin_rate,
                           solver: DlsSolverBatch | None = None) -> np.ndarray:  # fmt: skip
    """Eq. 20 (`joint_velocities_scalar`) batched: jac (6, 7, N), ω^R (3, N), spin (N,) or float → q̇ (7, N).
    `solver`: a `DlsSolverBatch` that follows these systems from tick to tick (else `dls_solve_batch`)."""
    n = jac.shape[2]
    qd7 = -np.broadcast_to(np.asarray(spin_rate, dtype=float), (n,))
    rhs = np.empty((6, n))
    rhs[:3] = -jac[:3, 6] * qd7
    rhs[3:] = omega_in_base
    qd = np.empty((N_JOINTS, n))
    a = jac[:, :6]
    qd[:6] = dls_solve_batch(a, rhs) if solver is None else solver.solve(a, rhs)  # eq. 20, guarded
    qd[6] = qd7
    return qd


def joint_limit_violations_batch(q: np.ndarray, *, margin_rad: float | np.ndarray = 0.0) -> np.ndarray:
    """`check_joint_limits` batched: for q (7, N), the first joint (0-based) outside its limits less the
    margin, −1 where all are inside."""
    first = np.full(q.shape[1], -1)
    for j, hi in reversed(_LIMITED_JOINTS):
        first = np.where(np.abs(q[j]) > hi - margin_rad, j, first)
    return first


def rotation_error_batch(r_target: np.ndarray, r_actual: np.ndarray) -> np.ndarray:
    """`rotation_error` for rotations given as (3, 3, N) arrays of [row, column]: (3, N) axis-angle vectors."""
    r = np.einsum("ikn,jkn->ijn", r_target, r_actual)  # r_target @ r_actualᵀ
    cos = np.clip((r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.stack([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    out = np.empty_like(w)
    small = angle < 1e-9
    near_pi = np.pi - angle < 1e-6
    mid = ~(small | near_pi)
    out[:, small] = 0.5 * w[:, small]
    out[:, mid] = angle[mid] * w[:, mid] / (2.0 * np.sin(angle[mid]))
    for i in np.flatnonzero(near_pi & ~small):  # near π (rare): the scalar route
        out[:, i] = rotation_error(r_target[:, :, i], r_actual[:, :, i])
    return out


def inverse_kinematics_batch(
    t_target_in_base: np.ndarray,
    q_seed: np.ndarray,
    tool_offset_m,
    *,
    tol_m: float = 1e-6,
    tol_rad: float = 1e-6,
    max_iter: int = 200,
) -> tuple[np.ndarray, np.ndarray]:
    """`inverse_kinematics` for N targets (4, 4, N) from seeds (7, N): (q (7, N), ok (N,)). The damped Newton
    steps of the scalar solver, each configuration stopping when it converges; ok is False where it did
    not (the scalar solver raises there) or where the solution is outside the joint limits."""
    q = np.array(q_seed, dtype=float)
    n = q.shape[1]
    tool = np.broadcast_to(np.asarray(tool_offset_m, dtype=float), (n,))
    active = np.ones(n, dtype=bool)
    done = np.zeros(n, dtype=bool)
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        axes, origins, cols, p = chain_batch(q[:, idx], tool[idx])
        rot = cols.transpose(1, 0, 2)  # [row, column, N]
        err = np.concatenate([t_target_in_base[:3, 3][:, idx] - p,
                              rotation_error_batch(t_target_in_base[:3, :3][:, :, idx], rot)])  # fmt: skip
        conv = (np.sqrt((err[:3] ** 2).sum(axis=0)) < tol_m) & (np.sqrt((err[3:] ** 2).sum(axis=0)) < tol_rad)
        done[idx[conv]] = True
        active[idx[conv]] = False
        step_idx = ~conv
        if not step_idx.any():
            break
        jac = jacobian_batch(axes[:, :, step_idx], origins[:, :, step_idx], p[:, step_idx]).transpose(2, 0, 1)
        e = err[:, step_idx].T  # (M, 6)
        jjt = jac @ jac.transpose(0, 2, 1) + 1e-6 * np.eye(6)
        step = (jac.transpose(0, 2, 1) @ np.linalg.solve(jjt, e[..., None]))[..., 0]  # (M, 7)
        scale = np.minimum(1.0, 0.3 / np.maximum(1e-12, np.abs(step).max(axis=1)))  # at most 0.3 rad a step
        q[:, idx[step_idx]] += (scale[:, None] * step).T
    out = q.copy()
    out[_LIMITED] = np.pi - np.mod(np.pi - out[_LIMITED], 2.0 * np.pi)  # wrap_limited_joints
    ok = done & (joint_limit_violations_batch(out) < 0)
    return out, ok


class DlsSolverBatch:
    """`dls_solve` for a sequence of slowly changing (6, 6, N) systems (eq. 20 tick after tick): the same answer
    as `dls_solve_batch`, to rounding, at a fraction of its cost.

    - Conditioning: `dls_solve` damps only where σ_min(a) ≤ σ₀. By Weyl's inequality σ_min(a) ≥ σ_min(a_ref) −
      ‖a − a_ref‖_F, so while that bound stays above σ₀ (plus a margin for rounding) the plain solve is the
      scalar route's choice; where it does not, σ_min is computed again (an SVD) and a_ref moves there (with the
      conditions that have used half their margin, so that refreshes come in groups). Below σ₀, the damped SVD
      route, matrix by matrix, as `dls_solve`.
    - The solve: Gaussian elimination on the rows in the order partial pivoting chose at the last refresh (the
      most common order for all that share it: one gather); a pivot that has become small against its row's
      scale sends the condition to `_solve_batch`, which searches the pivots again.
    """

    MARGIN = 1e-6  # of σ_min above σ₀ that the bound must keep: far beyond any rounding of the scalar test

    def __init__(self) -> None:
        self._a_ref: np.ndarray | None = None
        self._sigma_ref = np.zeros(0)
        self._perm = np.zeros((6, 0), dtype=np.intp)
        self._common = np.arange(6)
        self._own = np.zeros(0, dtype=np.intp)  # the conditions whose order is not the common one

    def _refresh(self, a: np.ndarray, idx: np.ndarray) -> None:
        sub = a[:, :, idx]
        assert self._a_ref is not None
        self._a_ref[:, :, idx] = sub
        self._sigma_ref[idx] = np.linalg.svd(sub.transpose(2, 0, 1), compute_uv=False)[:, -1]
        self._perm[:, idx] = _pivot_order(sub)
        self._own = np.flatnonzero((self._perm != self._common[:, None]).any(axis=0))

    def solve(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        n = a.shape[2]
        if self._a_ref is None or self._a_ref.shape[2] != n:
            self._a_ref = a.copy()
            self._sigma_ref = np.zeros(n)
            self._perm = _pivot_order(a)
            orders, counts = np.unique(self._perm.T, axis=0, return_counts=True)
            self._common = orders[np.argmax(counts)]
            self._refresh(a, np.arange(n))
        diff = a - self._a_ref
        drift = np.sqrt(np.einsum("ijn,ijn->n", diff, diff))
        room = self._sigma_ref - (_DLS_SIGMA_MIN + self.MARGIN)
        stale = drift >= room
        if stale.any():
            self._refresh(a, np.flatnonzero(stale | (drift >= 0.5 * room)))
        x, weak = _solve_permuted(a[self._common], b[self._common])
        own = self._own
        if own.size:
            xo, weak_o = _solve_permuted(np.take_along_axis(a[:, :, own], self._perm[:, None, own], axis=0),
                                         np.take_along_axis(b[:, own], self._perm[:, own], axis=0))  # fmt: skip
            x[:, own] = xo
            weak[own] = weak_o
        if weak.any():  # the pivot order no longer suits these: search the pivots again
            idx = np.flatnonzero(weak)
            self._refresh(a, idx)
            x[:, idx] = _solve_batch(a[:, :, idx], b[:, idx])
        for i in np.flatnonzero(self._sigma_ref <= _DLS_SIGMA_MIN + self.MARGIN):  # near σ₀: the scalar route
            x[:, i] = dls_solve(np.asfortranarray(a[:, :, i]), b[:, i].copy())
        return x


def _pivot_order(a: np.ndarray) -> np.ndarray:
    """The row order partial pivoting takes for each of the (m, m, N) matrices, (m, N)."""
    m, _, n = a.shape
    work = a.copy()
    order = np.repeat(np.arange(m)[:, None], n, axis=1)
    cols = np.arange(n)
    for k in range(m):
        piv = k + np.argmax(np.abs(work[k:, k]), axis=0)
        rows, o = work[k].copy(), order[k].copy()
        work[k] = work[piv, :, cols].T
        work[piv, :, cols] = rows.T
        order[k] = order[piv, cols]
        order[piv, cols] = o
        work[k + 1 :, k:] -= (work[k + 1 :, k] / work[k, k])[:, None] * work[k, k:][None]
    return order


def _solve_permuted(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gaussian elimination on a (m, m, N) and b (m, N) with the rows in the order given, no pivot search;
    (x, weak) with weak (N,) where a pivot fell below 1e-3 of its row's largest entry (x is not good there)."""
    m, _, n = a.shape
    aug = np.empty((m, m + 1, n))
    aug[:, :m] = a
    aug[:, m] = b
    with np.errstate(divide="ignore", invalid="ignore"):
        for k in range(m - 1):
            aug[k + 1 :, k:] -= (aug[k + 1 :, k] / aug[k, k])[:, None] * aug[k, k:][None]
        diag = np.abs(aug[_DIAG6[:m], _DIAG6[:m]])  # the pivots (m, N)
        weak = ~(diag > 1e-3 * np.abs(a).max(axis=1)).all(axis=0)
        x = np.empty((m, n))
        x[m - 1] = aug[m - 1, m] / aug[m - 1, m - 1]
        for k in range(m - 2, -1, -1):
            x[k] = (aug[k, m] - (aug[k, k + 1 : m] * x[k + 1 :]).sum(axis=0)) / aug[k, k]
    return x, weak


_DIAG6 = np.arange(6)
