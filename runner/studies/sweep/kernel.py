"""The batch engine's moves and its grasp and correction ticks, compiled (numba; the `fast` extra).

`grasp_and_correct` is the twin of engine._grasp_and_correct: the same lockstep loop over ticks and the same
arithmetic, but the ticks run compiled (`_ticks`, a chunk of the sensor noise at a time) until one leaves an
event for Python, each one call of `_tick`. `move_loop` is the twin of engine._move_loop, the approach and
descend before them, each condition on its own. A tick walks the conditions in blocks of W lanes: the heavy math
of a tick (both 7-joint chains, the contact of eqs. 4–13, the law of eqs. 14–18 and eq. 20's matrices and
solve) runs over the W lanes at once as SIMD instructions, and what branches per condition (trips, filters,
β, the checks, the commit) in scalar loops over the lanes. Why: the numpy tick costs 12–16 µs of CPU per
condition-tick on this machine, bound by numpy's per-call cost; a scalar compiled tick, one condition at a
time, 3.7–4.4 µs, bound by the latency of its long chains and of 35 libm calls; the lanes 1.6 µs
(docs/performance.md).

What needs words stays in Python, as in the numpy loop: a tick's trips are flagged by the kernel and worded
by engine._sensor_reason and the scalar SafetyMonitor; a command the cheap tests flag goes to
engine._command_checks, and when that lets it through a second `_tick` call (`commit_only`) finishes its tick.

Agreement: tests/test_sweep.py holds this loop to the numpy one and to the per-trial dry run (to rounding:
the lanes' sin and cos are fdlibm's polynomials, not libm's calls; eq. 20 solves through aᵀa by Cholesky, not
LAPACK's gesv; a 2-vector's norm is sqrt(x² + y²), not hypot), its lanes to each other (a condition's numbers
do not depend on its block), its moves to the numpy moves bit for bit, and its solves and sin and cos to
`kin.dls_solve` and libm.

Why the scalar functions that are plain float arithmetic (control._omega_in_valve, _n_dot, _rate_per_beta,
valve._frame_scalars, …) are written out here rather than compiled where they are: numba's cache is keyed on
this file alone, so a change to one of them elsewhere would leave a stale compiled tick in the cache.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from drivers import kinematics as kin
from runner.trial.phases import PLAN_MARGIN_RAD

_D = np.array(kin._D_L)  # DH d_i (m)
_TH0 = np.array(kin._THETA0_L)  # θ_i = q_i + θ0_i
_LIMITED = np.array([j for j, _ in kin._LIMITED_JOINTS], dtype=np.int64)
_LIMIT_HI = np.array([hi for _, hi in kin._LIMITED_JOINTS])
_SIGMA0 = kin._DLS_SIGMA_MIN
_LAMBDA_MAX = kin._DLS_LAMBDA_MAX
_TWO_PI = 2.0 * math.pi

# What a tick leaves for Python, per condition (`event`); EV_COMMIT: Python's checks let the command through
EV_NONE, EV_TRIP, EV_NOT_FACING, EV_CHECK, EV_FINISHED, EV_COMMIT = 0, 1, 2, 3, 4, 5
# The trace's rows (engine.TRACE_FIELDS, then n_norm); `slots` maps each to its row in `trace`, −1: not kept
TRACE_ORDER = ("t_s", "theta_rad", "n1", "n2", "tau_x_nm", "tau_y_nm", "beta", "V", "V_dot",
               "tau_radius_filtered_nm", "correction_rate_rad_s", "n_norm")  # fmt: skip

_jit = njit(cache=True, error_model="numpy")  # numpy's float semantics: x/0 is ±inf or NaN, not an exception
# The scalar helpers are inlined where they are called (numba's IR): a call in a lanes loop keeps it from
# vectorizing. The lanes' stages are compiled apart and called once a block: the same speed (four alternated
# runs of 300 conditions each way, medians 4.07 and 4.06 s of CPU) for half the first compile (40 s, not 79)
_inline = njit(cache=True, error_model="numpy", inline="always")


@_inline
def _nmax(a, b):
    """np.maximum: NaN if either is NaN."""
    if a != a or b != b:
        return math.nan
    return a if a >= b else b


@_inline
def _nmin(a, b):
    if a != a or b != b:
        return math.nan
    return a if a <= b else b


@_inline
def _norm2(x, y):
    """‖(x, y)‖, math.hypot's value to an ulp (the 1000 conditions of the bench's spec: the same ends and
    convergence times, end values within 2.5e-16): libm's hypot is a call, three per condition-tick, ~8 % of a
    batch. No overflow or underflow at these magnitudes (N·m, and n, the tangent of a tilt)."""
    return math.sqrt(x * x + y * y)


@_inline
def _valve_frame(z0, z1, z2):
    """`valve._frame_batch` (eqs. 1–2) for one tool axis z in {V}: the valve frame's x_G and y_G."""
    n1, n2 = z0 / z2, z1 / z2
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    r1 = math.sqrt(n2 * n2 + 1.0)
    r1s = r1 * s
    return (1.0 + n2 * n2) / r1s, -n1 * n2 / r1s, -n1 / r1s, 0.0, 1.0 / r1, -n2 / r1


@_inline
def _spin_angle(x0, x1, x2, z0, z1, z2):
    """`valve.spin_angle_batch` for one pose (its x and z axes in {V}): θ."""
    xg0, xg1, xg2, yg0, yg1, yg2 = _valve_frame(z0, z1, z2)
    return math.atan2(x0 * yg0 + x1 * yg1 + x2 * yg2, x0 * xg0 + x1 * xg1 + x2 * xg2)


@_inline
def _dls_svd(a, b, x):
    """`kin._dls_svd`: x = V (Σ² + λ²)⁻¹ Σ Uᵀ b, with λ² = (1 − (σ_min/σ₀)²)·λ_max² below σ₀ and 0 above (there,
    the plain solve to rounding). The lanes whose σ₀ test fails come here (rare: near a singularity)."""
    u, sv, vt = np.linalg.svd(a)
    smin = sv[5]
    lam2 = 0.0 if smin >= _SIGMA0 else (1.0 - (smin / _SIGMA0) ** 2) * _LAMBDA_MAX**2
    ub = np.empty(6)
    for k in range(6):
        acc = 0.0
        for row in range(6):
            acc += u[row, k] * b[row]
        ub[k] = (sv[k] / (sv[k] * sv[k] + lam2)) * acc
    for j in range(6):
        acc = 0.0
        for k in range(6):
            acc += vt[k, j] * ub[k]
        x[j] = acc


@_inline
def _remainder_2pi(x):
    """engine._remainder_2pi (math.remainder(x, 2π), exactly)."""
    if -math.pi <= x <= math.pi:  # what the spin's step between ticks is: fmod would return x, unchanged
        return x
    r = np.fmod(x, _TWO_PI)
    return r - _TWO_PI if r > math.pi else (r + _TWO_PI if r < -math.pi else r)


# --- the lanes -------------------------------------------------------------------------------------------
# A tick walks the conditions in blocks of W lanes. Each block's numbers live in one scratch array `buf`, a row
# of W per quantity (buf[row * W + w]: 1-D, so that the rows' distances are constants LLVM can see; a 2-D
# array's stride is read at run time). The heavy math runs as loops over the W lanes innermost, which LLVM
# turns into SIMD instructions: no calls in them (no libm, no hypot or isfinite, no array passed to a helper:
# that costs reference counting calls), no inner loops carrying values.
W = 8
# rows gathered from the state and the parameters
QT, QC, QDC, CAP, OFF, DD = 0, 7, 14, 21, 28, 35  # q_t, q_cmd, qd_cmd, the speed cap, calibration offsets, d (7 each)
MM, RV, GP = 42, 45, 57  # m (3), the valve rows r[c, col] at RV + 4c + col (12), the grasp point (3)
BIAS, NOISE, LIM = 60, 66, 72  # (6 each)
DT, POS, TOOL, STIFF, KN, RG, RVR, CAPT, MAXT = 78, 79, 80, 81, 82, 83, 84, 85, 86
# the sense stage: joint angles, a chain's axes and origins (21 each) and running frame (x, y, z, p: 12)
QA, AX, OR, FR = 87, 94, 115, 136
DN, FIN, VS, BAD, MN = 148, 155, 156, 162, 163  # d_new (7), finite, the reading (6), a trip, −R_V τ (3)
# the correction stage: β, its policy's numbers, the spin; T_G^V's x and z columns (3 each), n, z_G (3),
# ‖τ × z_G‖; eq. 20's a (6 × 6, row by row), b (6), its route (OK) and x (6); ṅ
BT, RL, B0, RR, MR, SPIN = 166, 167, 168, 169, 170, 171
XA, ZA, N1, N2, ZC, RP = 172, 175, 178, 179, 180, 183
A, B, OK, X, ND1, ND2 = 184, 220, 226, 227, 233, 234
ROWS = 235

# sin and cos for the lanes: fdlibm's kernels (k_sin.c, k_cos.c; minimax on |r| ≤ π/4) after a three-part
# Cody–Waite reduction by π/2 (e_rem_pio2.c's pio2_1..3, 33 bits each: k·pio2_i is exact for |k| < 2²⁰).
# Within 1 ulp of libm's, or 1e-26 near a zero (tests/test_sweep.py); libm's are calls no loop can vectorize.
_INVPIO2 = 6.36619772367581382433e-01
_PIO2_1, _PIO2_2, _PIO2_3 = 1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21
_S1, _S2, _S3 = -1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04
_S4, _S5, _S6 = 2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10
_C1, _C2, _C3 = 4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05
_C4, _C5, _C6 = -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11


@_inline
def _sincos(x):
    """(sin x, cos x), to libm's 1 ulp for |x| ≤ 1000 (2 ulp seen at 7000); NaN for a non-finite x."""
    k = np.rint(x * _INVPIO2)
    r = ((x - k * _PIO2_1) - k * _PIO2_2) - k * _PIO2_3
    z = r * r
    sr = r + (z * r) * (_S1 + z * (_S2 + z * (_S3 + z * (_S4 + z * (_S5 + z * _S6)))))
    hz = 0.5 * z
    w = 1.0 - hz
    cr = w + (((1.0 - w) - hz) + z * (z * (_C1 + z * (_C2 + z * (_C3 + z * (_C4 + z * (_C5 + z * _C6)))))))
    quad = k - 4.0 * np.floor(k * 0.25)  # k mod 4, NaN for a NaN k
    s = sr if quad == 0.0 else (cr if quad == 1.0 else (-sr if quad == 2.0 else -cr))
    c = cr if quad == 0.0 else (-sr if quad == 1.0 else (-cr if quad == 2.0 else sr))
    nan = x - x
    return (s, c) if quad == quad else (nan, nan)


@_jit
def _chain_lanes(buf):
    """`kin.chain_batch` for the W lanes' angles buf[QA:QA+7]: axes → AX, origins → OR, the tool frame's axes → FR
    and its point (the tool length buf[TOOL] along z) → FR + 9."""
    for w in range(W):
        buf[FR * W + w], buf[(FR + 1) * W + w], buf[(FR + 2) * W + w] = 1.0, 0.0, 0.0  # base → 0: Rx(π)
        buf[(FR + 3) * W + w], buf[(FR + 4) * W + w], buf[(FR + 5) * W + w] = 0.0, -1.0, 0.0
        buf[(FR + 6) * W + w], buf[(FR + 7) * W + w], buf[(FR + 8) * W + w] = 0.0, 0.0, -1.0
        buf[(FR + 9) * W + w], buf[(FR + 10) * W + w], buf[(FR + 11) * W + w] = 0.0, 0.0, 0.0
    for j in range(7):
        th0, dj, last = _TH0[j], _D[j], j == 6
        for w in range(W):
            x0, x1, x2 = buf[FR * W + w], buf[(FR + 1) * W + w], buf[(FR + 2) * W + w]
            y0, y1, y2 = buf[(FR + 3) * W + w], buf[(FR + 4) * W + w], buf[(FR + 5) * W + w]
            z0, z1, z2 = buf[(FR + 6) * W + w], buf[(FR + 7) * W + w], buf[(FR + 8) * W + w]
            p0, p1, p2 = buf[(FR + 9) * W + w], buf[(FR + 10) * W + w], buf[(FR + 11) * W + w]
            buf[(AX + 3 * j) * W + w], buf[(AX + 3 * j + 1) * W + w], buf[(AX + 3 * j + 2) * W + w] = z0, z1, z2
            buf[(OR + 3 * j) * W + w], buf[(OR + 3 * j + 1) * W + w], buf[(OR + 3 * j + 2) * W + w] = p0, p1, p2
            s, c = _sincos(buf[(QA + j) * W + w] + th0)
            buf[(FR + 9) * W + w] = p0 + dj * z0
            buf[(FR + 10) * W + w] = p1 + dj * z1
            buf[(FR + 11) * W + w] = p2 + dj * z2
            buf[FR * W + w], buf[(FR + 1) * W + w] = c * x0 + s * y0, c * x1 + s * y1
            buf[(FR + 2) * W + w] = c * x2 + s * y2
            u0, u1, u2 = s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2  # α = π/2; the last joint: α = π
            buf[(FR + 3) * W + w] = u0 if last else z0
            buf[(FR + 4) * W + w] = u1 if last else z1
            buf[(FR + 5) * W + w] = u2 if last else z2
            buf[(FR + 6) * W + w] = -z0 if last else u0
            buf[(FR + 7) * W + w] = -z1 if last else u1
            buf[(FR + 8) * W + w] = -z2 if last else u2
    for w in range(W):
        t = buf[TOOL * W + w]
        buf[(FR + 9) * W + w] += t * buf[(FR + 6) * W + w]
        buf[(FR + 10) * W + w] += t * buf[(FR + 7) * W + w]
        buf[(FR + 11) * W + w] += t * buf[(FR + 8) * W + w]


@_inline
def _rt(rv, v0, v1, v2):
    """R_Vᵀ v for R_V's rows rv (9 numbers: the lanes' helpers take numbers, not arrays)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = rv
    return r00 * v0 + r10 * v1 + r20 * v2, r01 * v0 + r11 * v1 + r21 * v2, r02 * v0 + r12 * v1 + r22 * v2


@_inline
def _unit_angle(sy, cx):
    """(cos, sin) of atan2(sy, cx) without the atan2: the point normalised ((1, 0) at the origin, as atan2)."""
    h2 = sy * sy + cx * cx
    h = math.sqrt(h2)
    return (1.0, 0.0) if h2 == 0.0 else (cx / h, sy / h)


@_inline
def _read(y, lim, max_torque, torque):
    """One channel of the sensor's reading y, clipped at its range lim: (the reading, saturated, a bad torque)."""
    vc = -lim if y < -lim else (lim if y > lim else y)
    return vc, abs(y) >= lim, torque & ((vc - vc != 0.0) | (abs(vc) > max_torque))  # vc − vc ≠ 0: not finite


@_jit
def _sense_lanes(buf, first_grasp):
    """The sense half of a tick for the W lanes (the numpy tick's, from `advance_batch` to the sensor's trips):
    q_t moves, the true chain, the deflection, the contact (eqs. 4–13) and the reading."""
    for j in range(7):  # the arm advances toward its goal; the true joints (with the offsets) deflect
        for w in range(W):
            qt, dti = buf[(QT + j) * W + w], buf[DT * W + w]
            lim = buf[(CAP + j) * W + w] * dti
            e = buf[(QC + j) * W + w] - qt
            moved = qt + (lim if e > lim else (-lim if e < -lim else e))
            qt = moved if buf[POS * W + w] != 0.0 else qt + buf[(QDC + j) * W + w] * dti
            buf[(QT + j) * W + w] = qt
            buf[(QA + j) * W + w] = (qt + buf[(OFF + j) * W + w]) + buf[(DD + j) * W + w]
    _chain_lanes(buf)
    for w in range(W):
        buf[FIN * W + w] = 1.0
    for j in range(7):  # Jᵀw / K for a pure torque; rigid arms (K = 0) do not deflect
        for w in range(W):
            kj = buf[STIFF * W + w]
            dj = (buf[(AX + 3 * j) * W + w] * buf[MM * W + w] + buf[(AX + 3 * j + 1) * W + w] * buf[(MM + 1) * W + w]
                  + buf[(AX + 3 * j + 2) * W + w] * buf[(MM + 2) * W + w]) / (kj if kj != 0.0 else 1.0)  # fmt: skip
            dn = dj if kj != 0.0 else 0.0
            buf[(DN + j) * W + w] = dn
            qn = buf[(QT + j) * W + w] + dn
            buf[FIN * W + w] = buf[FIN * W + w] if qn - qn == 0.0 else 0.0  # finite (isfinite is a call)
    for w in range(W):  # the valve pushes back (`tool_in_valve_batch`, `contact_batch`)
        r00, r01, r02 = buf[RV * W + w], buf[(RV + 1) * W + w], buf[(RV + 2) * W + w]  # R_V's rows
        r10, r11, r12 = buf[(RV + 4) * W + w], buf[(RV + 5) * W + w], buf[(RV + 6) * W + w]
        r20, r21, r22 = buf[(RV + 8) * W + w], buf[(RV + 9) * W + w], buf[(RV + 10) * W + w]
        rv = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        gx0, gx1, gx2 = _rt(rv, buf[FR * W + w], buf[(FR + 1) * W + w], buf[(FR + 2) * W + w])
        gz0, gz1, gz2 = _rt(rv, buf[(FR + 6) * W + w], buf[(FR + 7) * W + w], buf[(FR + 8) * W + w])
        pv0, pv1, pv2 = _rt(rv, buf[(FR + 9) * W + w] - buf[(RV + 3) * W + w],
                            buf[(FR + 10) * W + w] - buf[(RV + 7) * W + w],
                            buf[(FR + 11) * W + w] - buf[(RV + 11) * W + w])
        g0 = pv0 if first_grasp else buf[GP * W + w]  # the fingers close on the first grasp tick, where the tool is
        g1 = pv1 if first_grasp else buf[(GP + 1) * W + w]
        g2 = pv2 if first_grasp else buf[(GP + 2) * W + w]
        buf[GP * W + w], buf[(GP + 1) * W + w], buf[(GP + 2) * W + w] = g0, g1, g2
        px, py, pz = pv0 - g0, pv1 - g1, pv2 - g2
        # the valve frame (eqs. 1–2) and the spin angle θ, as cos θ and sin θ
        xg0, xg1, xg2, yg0, yg1, yg2 = _valve_frame(gz0, gz1, gz2)
        ct, st_ = _unit_angle(gx0 * yg0 + gx1 * yg1 + gx2 * yg2, gx0 * xg0 + gx1 * xg1 + gx2 * xg2)
        k, rg = buf[KN * W + w], buf[RG * W + w]
        a0, a1, a2 = rg * (ct * xg0 + st_ * yg0), rg * (ct * xg1 + st_ * yg1), rg * (ct * xg2 + st_ * yg2)
        ca, sa = _unit_angle(a1, a0)  # α*, eq. 10
        v0, v1 = buf[RVR * W + w] * ca, buf[RVR * W + w] * sa
        cg0, cg1, cg2 = a0 + px, a1 + py, a2 + pz  # eq. 4, the + pair
        e0, e1, e2 = k * (cg0 - v0), k * (cg1 - v1), k * cg2  # eqs. 11–12
        c0, c1, c2 = cg1 * e2 - cg2 * e1, cg2 * e0 - cg0 * e2, cg0 * e1 - cg1 * e0  # eq. 13
        cg0, cg1, cg2 = -a0 + px, -a1 + py, -a2 + pz  # the − pair
        e0, e1, e2 = k * (cg0 + v0), k * (cg1 + v1), k * cg2
        c0, c1, c2 = c0 + (cg1 * e2 - cg2 * e1), c1 + (cg2 * e0 - cg0 * e2), c2 + (cg0 * e1 - cg1 * e0)
        k2 = 2.0 * k
        touch = (math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) <= buf[CAPT * W + w]) & (gz2 > 0.0)
        clean0, clean1, clean2 = (k2 * px, k2 * py, k2 * pz) if touch else (0.0, 0.0, 0.0)
        clean3, clean4, clean5 = ((0.0 + c0, 0.0 + c1, 0.0 + c2) if touch else (0.0, 0.0, 0.0))
        mt = buf[MAXT * W + w]  # the sensor reads it; `check_sensor` and `check_arm`
        y0 = clean0 + buf[BIAS * W + w] + buf[NOISE * W + w]
        buf[VS * W + w], s0, _ = _read(y0, buf[LIM * W + w], mt, False)
        y1 = clean1 + buf[(BIAS + 1) * W + w] + buf[(NOISE + 1) * W + w]
        buf[(VS + 1) * W + w], s1, _ = _read(y1, buf[(LIM + 1) * W + w], mt, False)
        y2 = clean2 + buf[(BIAS + 2) * W + w] + buf[(NOISE + 2) * W + w]
        buf[(VS + 2) * W + w], s2, _ = _read(y2, buf[(LIM + 2) * W + w], mt, False)
        y3 = clean3 + buf[(BIAS + 3) * W + w] + buf[(NOISE + 3) * W + w]
        buf[(VS + 3) * W + w], s3, b3 = _read(y3, buf[(LIM + 3) * W + w], mt, True)
        y4 = clean4 + buf[(BIAS + 4) * W + w] + buf[(NOISE + 4) * W + w]
        buf[(VS + 4) * W + w], s4, b4 = _read(y4, buf[(LIM + 4) * W + w], mt, True)
        y5 = clean5 + buf[(BIAS + 5) * W + w] + buf[(NOISE + 5) * W + w]
        buf[(VS + 5) * W + w], s5, b5 = _read(y5, buf[(LIM + 5) * W + w], mt, True)
        sat = s0 | s1 | s2 | s3 | s4 | s5
        bad = b3 | b4 | b5  # the torques'
        buf[BAD * W + w] = 1.0 if (bad | sat) else 0.0
        for c in range(3):  # the torque −R_V τ the arm takes
            buf[(MN + c) * W + w] = buf[(RV + 4 * c) * W + w] * -clean3 + buf[(RV + 4 * c + 1) * W + w] * -clean4 \
                + buf[(RV + 4 * c + 2) * W + w] * -clean5  # fmt: skip


@_inline
def _cholesky6(g00, g01, g02, g03, g04, g05, g11, g12, g13, g14, g15, g22, g23, g24, g25, g33, g34, g35, g44, g45,
               g55):
    """UᵀU = g for g symmetric 6 × 6 (its upper triangle, row by row): U's upper triangle, row by row; a NaN
    or a diagonal ≤ 0 where g is not positive definite."""
    u00 = math.sqrt(g00)
    u01 = g01 / u00
    u02 = g02 / u00
    u03 = g03 / u00
    u04 = g04 / u00
    u05 = g05 / u00
    u11 = math.sqrt(g11 - u01 * u01)
    u12 = (g12 - u01 * u02) / u11
    u13 = (g13 - u01 * u03) / u11
    u14 = (g14 - u01 * u04) / u11
    u15 = (g15 - u01 * u05) / u11
    u22 = math.sqrt(g22 - u02 * u02 - u12 * u12)
    u23 = (g23 - u02 * u03 - u12 * u13) / u22
    u24 = (g24 - u02 * u04 - u12 * u14) / u22
    u25 = (g25 - u02 * u05 - u12 * u15) / u22
    u33 = math.sqrt(g33 - u03 * u03 - u13 * u13 - u23 * u23)
    u34 = (g34 - u03 * u04 - u13 * u14 - u23 * u24) / u33
    u35 = (g35 - u03 * u05 - u13 * u15 - u23 * u25) / u33
    u44 = math.sqrt(g44 - u04 * u04 - u14 * u14 - u24 * u24 - u34 * u34)
    u45 = (g45 - u04 * u05 - u14 * u15 - u24 * u25 - u34 * u35) / u44
    u55 = math.sqrt(g55 - u05 * u05 - u15 * u15 - u25 * u25 - u35 * u35 - u45 * u45)
    return (u00, u01, u02, u03, u04, u05, u11, u12, u13, u14, u15, u22, u23, u24, u25, u33, u34, u35, u44, u45, u55)


@_jit
def _solve_lanes(buf):
    """eq. 20's plain solve for the W lanes: a x = b through aᵀa x = aᵀb by Cholesky (where this solve is taken
    a's condition number is below σ_max/σ₀, so squaring it costs a few of 16 digits), and OK where aᵀa − σ₀²I is
    positive definite (σ_min(a) > σ₀: `kin._well_conditioned_batch`'s test; elsewhere the scalar loop takes the
    damped route). One loop over the lanes with every number in a register, written out entry by entry: LLVM
    vectorizes it, and not the loops over the entries it replaces (their rows' distances are not constants)."""
    for w in range(W):
        a00, a01, a02, a03, a04, a05 = (buf[(A + 0) * W + w], buf[(A + 1) * W + w], buf[(A + 2) * W + w],
                                        buf[(A + 3) * W + w], buf[(A + 4) * W + w], buf[(A + 5) * W + w])
        a10, a11, a12, a13, a14, a15 = (buf[(A + 6) * W + w], buf[(A + 7) * W + w], buf[(A + 8) * W + w],
                                        buf[(A + 9) * W + w], buf[(A + 10) * W + w], buf[(A + 11) * W + w])
        a20, a21, a22, a23, a24, a25 = (buf[(A + 12) * W + w], buf[(A + 13) * W + w], buf[(A + 14) * W + w],
                                        buf[(A + 15) * W + w], buf[(A + 16) * W + w], buf[(A + 17) * W + w])
        a30, a31, a32, a33, a34, a35 = (buf[(A + 18) * W + w], buf[(A + 19) * W + w], buf[(A + 20) * W + w],
                                        buf[(A + 21) * W + w], buf[(A + 22) * W + w], buf[(A + 23) * W + w])
        a40, a41, a42, a43, a44, a45 = (buf[(A + 24) * W + w], buf[(A + 25) * W + w], buf[(A + 26) * W + w],
                                        buf[(A + 27) * W + w], buf[(A + 28) * W + w], buf[(A + 29) * W + w])
        a50, a51, a52, a53, a54, a55 = (buf[(A + 30) * W + w], buf[(A + 31) * W + w], buf[(A + 32) * W + w],
                                        buf[(A + 33) * W + w], buf[(A + 34) * W + w], buf[(A + 35) * W + w])
        b0, b1, b2, b3, b4, b5 = (buf[(B + 0) * W + w], buf[(B + 1) * W + w], buf[(B + 2) * W + w],
                                  buf[(B + 3) * W + w], buf[(B + 4) * W + w], buf[(B + 5) * W + w])
        # aᵀa's upper triangle and aᵀb, each entry summed over the rows in order
        g00 = a00 * a00 + a10 * a10 + a20 * a20 + a30 * a30 + a40 * a40 + a50 * a50
        g01 = a00 * a01 + a10 * a11 + a20 * a21 + a30 * a31 + a40 * a41 + a50 * a51
        g02 = a00 * a02 + a10 * a12 + a20 * a22 + a30 * a32 + a40 * a42 + a50 * a52
        g03 = a00 * a03 + a10 * a13 + a20 * a23 + a30 * a33 + a40 * a43 + a50 * a53
        g04 = a00 * a04 + a10 * a14 + a20 * a24 + a30 * a34 + a40 * a44 + a50 * a54
        g05 = a00 * a05 + a10 * a15 + a20 * a25 + a30 * a35 + a40 * a45 + a50 * a55
        g11 = a01 * a01 + a11 * a11 + a21 * a21 + a31 * a31 + a41 * a41 + a51 * a51
        g12 = a01 * a02 + a11 * a12 + a21 * a22 + a31 * a32 + a41 * a42 + a51 * a52
        g13 = a01 * a03 + a11 * a13 + a21 * a23 + a31 * a33 + a41 * a43 + a51 * a53
        g14 = a01 * a04 + a11 * a14 + a21 * a24 + a31 * a34 + a41 * a44 + a51 * a54
        g15 = a01 * a05 + a11 * a15 + a21 * a25 + a31 * a35 + a41 * a45 + a51 * a55
        g22 = a02 * a02 + a12 * a12 + a22 * a22 + a32 * a32 + a42 * a42 + a52 * a52
        g23 = a02 * a03 + a12 * a13 + a22 * a23 + a32 * a33 + a42 * a43 + a52 * a53
        g24 = a02 * a04 + a12 * a14 + a22 * a24 + a32 * a34 + a42 * a44 + a52 * a54
        g25 = a02 * a05 + a12 * a15 + a22 * a25 + a32 * a35 + a42 * a45 + a52 * a55
        g33 = a03 * a03 + a13 * a13 + a23 * a23 + a33 * a33 + a43 * a43 + a53 * a53
        g34 = a03 * a04 + a13 * a14 + a23 * a24 + a33 * a34 + a43 * a44 + a53 * a54
        g35 = a03 * a05 + a13 * a15 + a23 * a25 + a33 * a35 + a43 * a45 + a53 * a55
        g44 = a04 * a04 + a14 * a14 + a24 * a24 + a34 * a34 + a44 * a44 + a54 * a54
        g45 = a04 * a05 + a14 * a15 + a24 * a25 + a34 * a35 + a44 * a45 + a54 * a55
        g55 = a05 * a05 + a15 * a15 + a25 * a25 + a35 * a35 + a45 * a45 + a55 * a55
        y0 = a00 * b0 + a10 * b1 + a20 * b2 + a30 * b3 + a40 * b4 + a50 * b5
        y1 = a01 * b0 + a11 * b1 + a21 * b2 + a31 * b3 + a41 * b4 + a51 * b5
        y2 = a02 * b0 + a12 * b1 + a22 * b2 + a32 * b3 + a42 * b4 + a52 * b5
        y3 = a03 * b0 + a13 * b1 + a23 * b2 + a33 * b3 + a43 * b4 + a53 * b5
        y4 = a04 * b0 + a14 * b1 + a24 * b2 + a34 * b3 + a44 * b4 + a54 * b5
        y5 = a05 * b0 + a15 * b1 + a25 * b2 + a35 * b3 + a45 * b4 + a55 * b5
        s0 = _SIGMA0 * _SIGMA0
        v = _cholesky6(g00 - s0, g01, g02, g03, g04, g05, g11 - s0, g12, g13, g14, g15, g22 - s0, g23, g24, g25,
                       g33 - s0, g34, g35, g44 - s0, g45, g55 - s0)
        ok = (v[0] > 0.0) & (v[6] > 0.0) & (v[11] > 0.0) & (v[15] > 0.0) & (v[18] > 0.0) & (v[20] > 0.0)
        (u00, u01, u02, u03, u04, u05, u11, u12, u13, u14, u15, u22, u23, u24, u25, u33, u34, u35, u44, u45, u55) = (
            _cholesky6(g00, g01, g02, g03, g04, g05, g11, g12, g13, g14, g15, g22, g23, g24, g25, g33, g34, g35, g44,
                       g45, g55))
        z0 = y0 / u00  # Uᵀz = aᵀb
        z1 = (y1 - u01 * z0) / u11
        z2 = (y2 - u02 * z0 - u12 * z1) / u22
        z3 = (y3 - u03 * z0 - u13 * z1 - u23 * z2) / u33
        z4 = (y4 - u04 * z0 - u14 * z1 - u24 * z2 - u34 * z3) / u44
        z5 = (y5 - u05 * z0 - u15 * z1 - u25 * z2 - u35 * z3 - u45 * z4) / u55
        x5 = z5 / u55  # U x = z
        x4 = (z4 - u45 * x5) / u44
        x3 = (z3 - u34 * x4 - u35 * x5) / u33
        x2 = (z2 - u23 * x3 - u24 * x4 - u25 * x5) / u22
        x1 = (z1 - u12 * x2 - u13 * x3 - u14 * x4 - u15 * x5) / u11
        x0 = (z0 - u01 * x1 - u02 * x2 - u03 * x3 - u04 * x4 - u05 * x5) / u00
        buf[(X + 0) * W + w], buf[(X + 1) * W + w], buf[(X + 2) * W + w] = x0, x1, x2
        buf[(X + 3) * W + w], buf[(X + 4) * W + w], buf[(X + 5) * W + w] = x3, x4, x5
        buf[OK * W + w] = 1.0 if ok else 0.0



@_jit
def _correct_lanes(buf):
    """The geometry, β's rate limit, the law (eqs. 14–18) and eq. 20's matrices and plain solve for the W lanes,
    at the angles buf[QA:QA+7] (the measured joints q_t + d_new). OK: σ_min(a) > σ₀ (else the scalar loop takes
    the damped route)."""
    for j in range(7):  # the measured joints q_t + d_new
        for w in range(W):
            buf[(QA + j) * W + w] = buf[(QT + j) * W + w] + buf[(DN + j) * W + w]
    _chain_lanes(buf)
    for w in range(W):
        r00, r01, r02 = buf[RV * W + w], buf[(RV + 1) * W + w], buf[(RV + 2) * W + w]  # R_V's rows
        r10, r11, r12 = buf[(RV + 4) * W + w], buf[(RV + 5) * W + w], buf[(RV + 6) * W + w]
        r20, r21, r22 = buf[(RV + 8) * W + w], buf[(RV + 9) * W + w], buf[(RV + 10) * W + w]
        rv = (r00, r01, r02, r10, r11, r12, r20, r21, r22)
        xa0, xa1, xa2 = _rt(rv, buf[FR * W + w], buf[(FR + 1) * W + w], buf[(FR + 2) * W + w])
        za0, za1, za2 = _rt(rv, buf[(FR + 6) * W + w], buf[(FR + 7) * W + w], buf[(FR + 8) * W + w])
        buf[XA * W + w], buf[(XA + 1) * W + w], buf[(XA + 2) * W + w] = xa0, xa1, xa2
        buf[ZA * W + w], buf[(ZA + 1) * W + w], buf[(ZA + 2) * W + w] = za0, za1, za2
        m1n, m2n = za0 / za2, za1 / za2
        buf[N1 * W + w], buf[N2 * W + w] = m1n, m2n
        t0, t1, t2 = buf[(VS + 3) * W + w], buf[(VS + 4) * W + w], 0.0  # τx, τy: eq. 30 drops τ_z
        sq = math.sqrt(m1n * m1n + m2n * m2n + 1.0)
        zc0, zc1, zc2 = m1n / sq, m2n / sq, 1.0 / sq
        buf[ZC * W + w], buf[(ZC + 1) * W + w], buf[(ZC + 2) * W + w] = zc0, zc1, zc2
        cr0, cr1, cr2 = t1 * zc2 - t2 * zc1, t2 * zc0 - t0 * zc2, t0 * zc1 - t1 * zc0
        rp = math.sqrt(cr0 * cr0 + cr1 * cr1 + cr2 * cr2)  # ‖τ × z_G‖
        buf[RP * W + w] = rp
        bt, b0, rr = buf[BT * W + w], buf[B0 * W + w], buf[RR * W + w]
        rr_new = _nmax(rr, b0 * rp)  # AdmittanceBatch.limit
        limited = _nmax(b0, rr_new / rp) if bt * rp > rr_new else bt
        rl = buf[RL * W + w] != 0.0
        buf[RR * W + w] = rr_new if rl else rr
        bt = limited if rl else bt
        bt = buf[MR * W + w] / rp if rp * bt > buf[MR * W + w] else bt
        buf[BT * W + w] = bt
        za, zb, zc = zc0, zc1, zc2  # eqs. 14–18 (omega_in_valve_batch)
        zda, zdb, zdc = -bt * (t1 * zc - t2 * zb), -bt * (t2 * za - t0 * zc), -bt * (t0 * zb - t1 * za)  # eq. 14
        norm = math.sqrt(zc * zc + zb * zb)  # hypot: a call, which no loop vectorizes
        yb, yc = zc / norm, -zb / norm
        ytdb, ytdc = zdc, -zdb
        proj = yb * ytdb + yc * ytdc
        ydb, ydc = (ytdb - yb * proj) / norm, (ytdc - yc * proj) / norm  # eq. 15
        xa, xb, xc = yb * zc - yc * zb, yc * za - 0.0 * zc, 0.0 * zb - yb * za
        xda = (ydb * zc - ydc * zb) + (yb * zdc - yc * zdb)  # eq. 16
        xdb = (ydc * za - 0.0 * zc) + (yc * zda - 0.0 * zdc)
        xdc = (0.0 * zb - ydb * za) + (0.0 * zdb - yb * zda)
        w0 = 0.0 + 0.5 * (xb * xdc - xc * xdb) + 0.5 * (yb * ydc - yc * ydb) + 0.5 * (zb * zdc - zc * zdb)  # 17–18
        w1 = 0.0 + 0.5 * (xc * xda - xa * xdc) + 0.5 * (yc * 0.0 - 0.0 * ydc) + 0.5 * (zc * zda - za * zdc)
        w2 = 0.0 + 0.5 * (xa * xdb - xb * xda) + 0.5 * (0.0 * ydb - yb * 0.0) + 0.5 * (za * zdb - zb * zda)
        for c in range(3):
            buf[(B + 3 + c) * W + w] = buf[(RV + 4 * c) * W + w] * w0 + buf[(RV + 4 * c + 1) * W + w] * w1 \
                + buf[(RV + 4 * c + 2) * W + w] * w2  # eq. 19: R_V Ω^∨
        buf[ND1 * W + w] = (zda * zc - za * zdc) / (zc * zc)  # n_dot_batch: the same ż
        buf[ND2 * W + w] = (zdb * zc - zb * zdc) / (zc * zc)
    for j in range(7):  # eq. 20: the Jacobian's first six columns; joint 7 spins the gripper
        for w in range(W):
            ax0, ax1, ax2 = buf[(AX + 3 * j) * W + w], buf[(AX + 3 * j + 1) * W + w], buf[(AX + 3 * j + 2) * W + w]
            r0 = buf[(FR + 9) * W + w] - buf[(OR + 3 * j) * W + w]
            r1 = buf[(FR + 10) * W + w] - buf[(OR + 3 * j + 1) * W + w]
            r2 = buf[(FR + 11) * W + w] - buf[(OR + 3 * j + 2) * W + w]
            l0, l1, l2 = ax1 * r2 - ax2 * r1, ax2 * r0 - ax0 * r2, ax0 * r1 - ax1 * r0
            if j < 6:
                buf[(A + j) * W + w], buf[(A + 6 + j) * W + w], buf[(A + 12 + j) * W + w] = l0, l1, l2
                buf[(A + 18 + j) * W + w], buf[(A + 24 + j) * W + w], buf[(A + 30 + j) * W + w] = ax0, ax1, ax2
            else:
                qd7 = -buf[SPIN * W + w]
                buf[B * W + w], buf[(B + 1) * W + w], buf[(B + 2) * W + w] = -l0 * qd7, -l1 * qd7, -l2 * qd7
    _solve_lanes(buf)


@_jit
def _tick(commit_only, s, alive, event, first_tick, period_ns, t_end_grasp, in_grasp, in_correct, t_start,
          q_t, q_cmd, qd_cmd, d, m, grasp_point,  # the arm's state
          arm, contact, sensor, noise,  # the arm's and the valve's and the sensor's parameters, this tick's noise
          sos, lp_state, primed, adm, adm_state, law, z_ref, n_ref,  # filter, admittance, law, references
          sc, st, prm, trace, slots, v, q_bad, gv22):  # fmt: skip
    """Tick s for every live condition (engine._grasp_and_correct's loop body): sets event[i] for what Python
    must do (EV_*), and the scratch `sc` with this tick's values. Conditions with an event do not commit.
    `commit_only`: finish tick s for the conditions whose event Python set to EV_COMMIT (EV_FINISHED where
    they end, EV_NONE elsewhere), from `sc`, and nothing else."""
    qd, q_next, n1, n2, tx, ty, beta, rpb, radius, tau_xy, v_lyap, v_dot, theta, t_c, first = sc
    _, _, theta_u, peak_tau, peak_rate, first_logged, last_logged, below_since = st  # q_cmd, qd_cmd: the arguments
    dt, duration, stop_radius, stop_hold, stop_min = prm
    n = q_t.shape[1]
    if not commit_only:
        _lanes_tick(s, alive, event, first_tick, period_ns, t_end_grasp, in_grasp, in_correct, t_start, q_t, q_cmd,
                    qd_cmd, d, m, grasp_point, arm, contact, sensor, noise, sos, lp_state, primed, adm, adm_state, law,
                    z_ref, n_ref, sc, v, q_bad, gv22)  # fmt: skip
    # the commit: the end of each condition's correction tick once its command passed the checks (the numpy
    # loop's `ok`): the command, the trace row, the peaks, the stop rule and the budget. Written here, not in
    # a helper: an inlined helper's array arguments cost two atomic reference counts each, a call
    for i in range(n):
        if event[i] != EV_COMMIT:
            continue
        t_s = ((first_tick[i] + s) * period_ns[i]) * 1e-9
        for j in range(7):
            q_cmd[j, i] = q_next[j, i]
            qd_cmd[j, i] = qd[j, i]
        tu = theta_u[i] + _remainder_2pi(theta[i] - theta_u[i])
        theta_u[i] = theta[i] if first[i] else tu
        rate = beta[i] * rpb[i]
        values = (t_s, theta_u[i], n1[i], n2[i], tx[i], ty[i], beta[i], v_lyap[i], v_dot[i], radius[i], rate,
                  _norm2(n1[i], n2[i]))  # TRACE_ORDER  # fmt: skip
        for f in range(12):
            if slots[f] >= 0:
                trace[slots[f], i, s] = values[f]
        peak_tau[i] = _nmax(peak_tau[i], tau_xy[i])
        peak_rate[i] = _nmax(peak_rate[i], rate)
        if first_logged[i] < 0:
            first_logged[i] = s
        last_logged[i] = s
        tc = t_c[i]
        ended = tc + dt[i] > duration[i] + 1e-9  # the correction budget
        # the stop rule: filtered ‖τ_xy‖ below the radius for the hold (and the minimum duration)
        below_since[i] = (tc if below_since[i] != below_since[i] else below_since[i]) \
            if radius[i] < stop_radius[i] else math.nan  # fmt: skip
        if stop_radius[i] > 0.0 and below_since[i] == below_since[i] and tc - below_since[i] >= stop_hold[i] \
                and tc >= stop_min[i]:  # fmt: skip
            ended = True
        event[i] = EV_FINISHED if ended else EV_NONE


@_jit
def _lanes_tick(s, alive, event, first_tick, period_ns, t_end_grasp, in_grasp, in_correct, t_start, q_t, q_cmd,
                qd_cmd, d, m, grasp_point, arm, contact, sensor, noise, sos, lp_state, primed, adm, adm_state, law,
                z_ref, n_ref, sc, v, q_bad, gv22):  # fmt: skip
    """Tick s up to its commits: the lanes' sense and correction halves, and what each condition's ends need
    (events; EV_COMMIT where the command passed the cheap checks)."""
    dt, cap, position_mode, offsets, tool, stiffness, max_joint_speed, cos_limit = arm
    r, k_n, r_g, r_v, capture = contact
    bias, limit, max_torque = sensor
    rate_limited, beta0, beta_max, max_rate = adm
    tau_ref, rate_ref = adm_state
    spin = law
    qd, q_next, n1, n2, tx, ty, beta, rpb, radius, tau_xy, v_lyap, v_dot, theta, t_c, first = sc
    n = q_t.shape[1]
    buf = np.zeros(ROWS * W)  # 1-D: buf[row * W + w], a stride LLVM knows (a 2-D array's is read at run time)
    lane = np.empty(W, dtype=np.int64)  # the condition in each lane, −1: none
    a = np.empty((6, 6))
    b = np.empty(6)
    x = np.empty(6)
    for base in range(0, n, W):  # n: a whole number of blocks (grasp_and_correct pads)
        live = 0
        for w in range(W):  # the live conditions' lanes (the others compute on their numbers too, unused)
            i = base + w
            event[i] = EV_NONE
            lane[w] = i if alive[i] else -1
            live += 1 if alive[i] else 0
        if live == 0:
            continue
        # gather: each row a copy of W consecutive conditions (the arrays are padded to whole blocks), the dead
        # lanes' numbers too
        for j in range(7):
            for w in range(W):
                buf[(QT + j) * W + w], buf[(QC + j) * W + w] = q_t[j, base + w], q_cmd[j, base + w]
                buf[(QDC + j) * W + w], buf[(CAP + j) * W + w] = qd_cmd[j, base + w], cap[j, base + w]
                buf[(OFF + j) * W + w], buf[(DD + j) * W + w] = offsets[j, base + w], d[j, base + w]
        for c in range(3):
            for w in range(W):
                buf[(MM + c) * W + w], buf[(GP + c) * W + w] = m[c, base + w], grasp_point[c, base + w]
            for col in range(4):
                for w in range(W):
                    buf[(RV + 4 * c + col) * W + w] = r[c, col, base + w]
        for c in range(6):
            for w in range(W):
                buf[(BIAS + c) * W + w], buf[(NOISE + c) * W + w] = bias[c, base + w], noise[c, base + w]
                buf[(LIM + c) * W + w] = limit[c, base + w]
        for w in range(W):
            i = base + w
            buf[DT * W + w], buf[POS * W + w], buf[TOOL * W + w] = dt[i], position_mode[i], tool[i]
            buf[STIFF * W + w] = stiffness[i]
            buf[KN * W + w], buf[RG * W + w], buf[RVR * W + w], buf[CAPT * W + w] = k_n[i], r_g[i], r_v[i], capture[i]
            buf[MAXT * W + w], buf[RL * W + w], buf[B0 * W + w] = max_torque[i], rate_limited[i], beta0[i]
            buf[RR * W + w], buf[MR * W + w], buf[SPIN * W + w] = rate_ref[i], max_rate[i], spin[i]
        _sense_lanes(buf, s == 0)
        correcting = 0
        for w in range(W):  # the sense half's ends: trips, the state, the grasp's end, the stop filter and β
            i = lane[w]
            if i < 0:
                continue
            t_s = ((first_tick[i] + s) * period_ns[i]) * 1e-9
            for j in range(7):
                q_t[j, i] = buf[(QT + j) * W + w]
            for c in range(6):
                v[c, i] = buf[(VS + c) * W + w]
            for c in range(3):
                grasp_point[c, i] = buf[(GP + c) * W + w]
            q_bad[i] = buf[FIN * W + w] == 0.0
            if buf[BAD * W + w] != 0.0 or q_bad[i]:
                event[i] = EV_TRIP
                lane[w] = -1
                continue
            for j in range(7):
                d[j, i] = buf[(DN + j) * W + w]
            for c in range(3):
                m[c, i] = buf[(MN + c) * W + w]
            if not in_correct[i]:
                # the grasp ends after the tick at which its time is up; the correction starts on the next tick
                if in_grasp[i] and t_s >= t_end_grasp[i]:
                    in_grasp[i], in_correct[i] = False, True
                lane[w] = -1
                continue
            correcting += 1
            first[i] = t_start[i] != t_start[i]
            if first[i]:
                t_start[i] = t_s
            t_c[i] = t_s - t_start[i]
            tx[i], ty[i] = v[3, i], v[4, i]
            fx = fy = 0.0
            for ch in range(2):  # `LowPassBatch`: direct form II transposed; the first sample starts it at steady state
                xf = tx[i] if ch == 0 else ty[i]
                if not primed[i]:  # `_prime`
                    xp = xf
                    for k in range(sos.shape[0]):
                        b0, b1, b2, a1, a2 = sos[k, 0, i], sos[k, 1, i], sos[k, 2, i], sos[k, 4, i], sos[k, 5, i]
                        yp = ((b0 + b1 + b2) / (1.0 + a1 + a2)) * xp
                        z1p = b2 * xp - a2 * yp
                        lp_state[k, 1, ch, i] = z1p
                        lp_state[k, 0, ch, i] = b1 * xp - a1 * yp + z1p
                        xp = yp
                for k in range(sos.shape[0]):
                    b0, b1, b2, a1, a2 = sos[k, 0, i], sos[k, 1, i], sos[k, 2, i], sos[k, 4, i], sos[k, 5, i]
                    z0, z1 = lp_state[k, 0, ch, i], lp_state[k, 1, ch, i]
                    y = b0 * xf + z0
                    lp_state[k, 0, ch, i] = b1 * xf - a1 * y + z1
                    lp_state[k, 1, ch, i] = b2 * xf - a2 * y
                    xf = y
                if ch == 0:
                    fx = xf
                else:
                    fy = xf
            primed[i] = True
            radius[i] = _norm2(fx, fy)
            tau_xy[i] = _norm2(tx[i], ty[i])
            bt = beta0[i]  # AdmittanceBatch.beta
            if rate_limited[i]:
                tau_ref[i] = _nmax(tau_ref[i], radius[i])
                scale = _nmax(radius[i], tau_xy[i])
                grown = _nmin(beta_max[i], beta0[i] * _nmax(1.0, tau_ref[i] / scale))
                bt = beta_max[i] if scale <= 0.0 else grown
            if tau_xy[i] * bt > max_rate[i]:
                bt = max_rate[i] / tau_xy[i]
            buf[BT * W + w] = bt
        if correcting == 0:
            continue
        _correct_lanes(buf)
        for w in range(W):  # the correction's ends: the tool's facing, the solve's guard, the checks, the commit
            i = lane[w]
            if i < 0:
                continue
            za2 = buf[(ZA + 2) * W + w]
            if not za2 > 1e-9:  # the tool axis does not face the valve: `haptic_step` raises
                gv22[i] = za2
                event[i] = EV_NOT_FACING
                continue
            n1[i], n2[i], rpb[i], beta[i] = buf[N1 * W + w], buf[N2 * W + w], buf[RP * W + w], buf[BT * W + w]
            if rate_limited[i]:
                rate_ref[i] = buf[RR * W + w]
            if buf[OK * W + w] != 0.0:
                for j in range(6):
                    qd[j, i] = buf[(X + j) * W + w]
            else:  # near a singularity (rare): `kin.dls_solve`'s damped route
                for row in range(6):
                    b[row] = buf[(B + row) * W + w]
                    for col in range(6):
                        a[row, col] = buf[(A + 6 * row + col) * W + w]
                _dls_svd(a, b, x)
                for j in range(6):
                    qd[j, i] = x[j]
            qd[6, i] = -spin[i]
            m1n, m2n = buf[N1 * W + w], buf[N2 * W + w]
            v_lyap[i] = 0.5 * (m1n * m1n + m2n * m2n)
            v_dot[i] = m1n * buf[ND1 * W + w] + m2n * buf[ND2 * W + w]
            theta[i] = _spin_angle(buf[XA * W + w], buf[(XA + 1) * W + w], buf[(XA + 2) * W + w], buf[ZA * W + w],
                                   buf[(ZA + 1) * W + w], za2)  # fmt: skip
            # the checks' cheap tests (engine: check_correction, check_command, check_position, the velocity
            # cap): they let every safe command through; Python's scalar checks decide the rest
            zc0, zc1, zc2 = buf[ZC * W + w], buf[(ZC + 1) * W + w], buf[(ZC + 2) * W + w]
            if first[i]:
                z_ref[0, i], z_ref[1, i], z_ref[2, i] = zc0, zc1, zc2  # safety._axis
                n_ref[0, i], n_ref[1, i] = m1n, m2n
            flagged = not (zc0 * z_ref[0, i] + zc1 * z_ref[1, i] + zc2 * z_ref[2, i] > cos_limit[i] + 1e-12)
            dti = dt[i]
            for j in range(7):
                q_next[j, i] = q_cmd[j, i] + qd[j, i] * dti
                speed = abs(qd[j, i])
                flagged = flagged or not (speed <= max_joint_speed[i])
                flagged = flagged or (not position_mode[i] and speed > cap[j, i] + 1e-12)
            for jj in range(_LIMITED.shape[0]):
                flagged = flagged or abs(q_next[_LIMITED[jj], i]) > _LIMIT_HI[jj] - PLAN_MARGIN_RAD
            if flagged:
                event[i] = EV_CHECK
                continue
            event[i] = EV_COMMIT


@_jit
def _ticks(s0, s1, chunk, chunk_at, n, alive, event, first_tick, period_ns, t_end_grasp, in_grasp, in_correct,
           t_start, q_t, q_cmd, qd_cmd, d, m, grasp_point, arm, contact, sensor, noise, sos, lp_state, primed, adm,
           adm_state, law, z_ref, n_ref, sc, st, prm, trace, slots, v, q_bad, gv22):  # fmt: skip
    """Ticks s0, s0 + 1, … < s1 (with `_tick`'s arguments), until one leaves an event for Python or no
    condition is alive; returns the tick to run next. Tick s's noise is chunk[i, s − chunk_at, :] for the n
    conditions (the pads' stays 0). One call runs many ticks: a call from Python costs ~35 µs of unboxing its
    ~90 arrays, a tick of 500 conditions ~750 µs."""
    for s in range(s0, s1):
        live = False
        for i in range(alive.shape[0]):
            if alive[i]:
                live = True
                break
        if not live:
            return s
        k = s - chunk_at
        for j in range(6):
            for i in range(n):
                noise[j, i] = chunk[i, k, j]
        _tick(False, s, alive, event, first_tick, period_ns, t_end_grasp, in_grasp, in_correct, t_start, q_t, q_cmd,
              qd_cmd, d, m, grasp_point, arm, contact, sensor, noise, sos, lp_state, primed, adm, adm_state, law,
              z_ref, n_ref, sc, st, prm, trace, slots, v, q_bad, gv22)  # fmt: skip
        for i in range(event.shape[0]):
            if event[i] != EV_NONE:
                return s + 1
    return s1


@_jit
def _moves(done, home, q_pre, q_grasp, period_ns, dt, arm_cap, position_mode, limit, gain, tolerance, margin,
           q_t, q_cmd, qd_cmd, end_tick, trip, trip_tick, trip_phase, trip_timeout, trip_q):  # fmt: skip
    """engine._move_loop, each condition on its own (they do not interact): approach to q_pre, then
    descend to q_grasp, on its simulated clock. Writes the arm's joints, the command, its velocity and the
    moves' last tick, per condition; a condition that trips stops there with trip[i] = 1 (a move timed out,
    trip_timeout[i] its timeout) or 2 (the next command leaves the joint limits less `margin`, trip_q[:, i]),
    at trip_tick[i] in move trip_phase[i] (0: approach, 1: descend). `limit` (N,): the moves' speed cap."""
    n = done.shape[0]
    err = np.empty(7)
    qd = np.empty(7)
    for i in range(n):
        for j in range(7):
            q_t[j, i] = home[j]
            q_cmd[j, i] = home[j]
            qd_cmd[j, i] = 0.0
        if done[i]:  # the plan failed: the arm stays home
            continue
        has_goal = False
        phase = 0
        start_t = math.nan
        timeout = math.inf
        g = 0
        while True:
            t_s = (g * period_ns[i]) * 1e-9
            step_dt = dt[i] if g > 0 else 0.0
            if step_dt > 0.0:  # drivers.sim.arm.advance_batch
                for j in range(7):
                    lim = arm_cap[j, i] * step_dt
                    if position_mode[i] and has_goal:
                        e = q_cmd[j, i] - q_t[j, i]
                        q_t[j, i] = q_t[j, i] + (lim if e > lim else (-lim if e < -lim else e))
                    else:
                        q_t[j, i] = q_t[j, i] + qd_cmd[j, i] * step_dt
            worst = 0.0
            for j in range(7):
                err[j] = (q_pre[j, i] if phase == 0 else q_grasp[j, i]) - q_t[j, i]
                worst = _nmax(worst, abs(err[j]))
            if start_t != start_t:  # a move's first tick: its timeout from this measurement
                start_t = t_s
                timeout = 3.0 * worst / limit[i] + 3.0
            conv = worst < tolerance
            if not conv and t_s - start_t > timeout:
                trip[i], trip_tick[i], trip_phase[i], trip_timeout[i] = 1, g, phase, timeout
                break
            beyond = False
            for j in range(7):
                qd[j] = 0.0 if conv else _nmin(_nmax(gain * err[j], -limit[i]), limit[i])
                trip_q[j, i] = q_cmd[j, i] + qd[j] * dt[i]
            for jj in range(_LIMITED.shape[0]):
                beyond = beyond or abs(trip_q[_LIMITED[jj], i]) > _LIMIT_HI[jj] - margin
            if beyond:
                trip[i], trip_tick[i], trip_phase[i] = 2, g, phase
                break
            for j in range(7):
                q_cmd[j, i] = trip_q[j, i]
                qd_cmd[j, i] = qd[j]
            has_goal = True
            if conv:
                phase += 1
                if phase == 2:
                    end_tick[i] = g
                    break
                start_t = math.nan
            g += 1


def move_loop(prm, ends, q_pre, q_grasp):
    """engine._move_loop on the compiled moves: the same arguments, results and ends."""
    from runner.trial.phases import MOVE_GAIN_PER_S, MOVE_TOLERANCE_RAD, SPEED_MARGIN
    from runner.trial.safety import SafetyMonitor

    n = prm.n
    q_t, q_cmd, qd_cmd, trip_q = (np.empty((7, n)) for _ in range(4))
    end_tick, trip_phase = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    trip, trip_tick = np.zeros(n, dtype=np.int64), np.full(n, np.iinfo(np.int64).max)
    trip_timeout = np.zeros(n)
    done = ends.done.copy()
    # phases.py's constants as arguments: numba's cache, keyed on this file, would keep their old values (the
    # joint limits are this file's globals, as in the tick)
    _moves(done, np.ascontiguousarray(kin.HOME_Q_RAD, dtype=float), np.ascontiguousarray(q_pre),
           np.ascontiguousarray(q_grasp), np.asarray(prm.period_ns, dtype=np.int64), np.asarray(prm.dt, dtype=float),
           np.ascontiguousarray(prm.arm_cap), np.asarray(prm.position_mode, dtype=np.bool_),
           np.asarray(prm.move_cap * SPEED_MARGIN, dtype=float), MOVE_GAIN_PER_S, MOVE_TOLERANCE_RAD, PLAN_MARGIN_RAD,
           q_t, q_cmd, qd_cmd, end_tick, trip, trip_tick, trip_phase, trip_timeout, trip_q)  # fmt: skip
    names = ("approach", "descend")
    for i in np.flatnonzero(trip).tolist():
        if trip[i] == 1:
            late = f"the arm did not reach its target in {trip_timeout[i]:.1f} s"
            ends.end(i, "aborted", f"{names[trip_phase[i]]}: {late}")
        else:
            ends.end(i, "aborted", SafetyMonitor(prm.limits(i)).check_position(trip_q[:, i]) or "")
    return q_t, q_cmd, qd_cmd, end_tick, trip_tick


def grasp_and_correct(prm, ends, noise, q_t, q_cmd, qd_cmd, first_tick, record):
    """engine._grasp_and_correct on the compiled tick: the same arguments, the same rows (and traces)."""
    from runner.trial.filters import LowPassBatch
    from runner.trial.phases import GRIPPER_SETTLE_S, STOP_FILTER_CUTOFF_HZ
    from runner.trial.safety import SafetyMonitor

    from .engine import TRACE_FIELDS, NoiseBlocks, _command_checks, _rows, _sensor_reason

    n = prm.n
    grasp_steps = math.ceil(GRIPPER_SETTLE_S / float(prm.dt.min())) + 2
    correct_steps = int(np.max(np.floor((prm.duration_s + 1e-9) / prm.dt))) + 2
    steps = grasp_steps + correct_steps
    t_end_grasp = ((first_tick * prm.period_ns) * 1e-9) + GRIPPER_SETTLE_S

    npad = -(-n // W) * W  # whole blocks of lanes: the pads are conditions that are never alive

    def c(x, dtype=float):
        """x (…, n) as a contiguous array (…, npad), its last condition repeated in the pads."""
        x = np.asarray(x, dtype=dtype)
        return np.ascontiguousarray(np.concatenate([x, np.repeat(x[..., -1:], npad - n, axis=-1)], axis=-1))

    alive = np.zeros(npad, dtype=bool)
    alive[:n] = ~ends.done
    in_grasp, in_correct = alive.copy(), np.zeros(npad, dtype=bool)
    t_start = np.full(npad, np.nan)
    q_t, q_cmd, qd_cmd = c(q_t), c(q_cmd), c(qd_cmd)
    d, m, grasp_point = np.zeros((7, npad)), np.zeros((3, npad)), np.zeros((3, npad))
    arm = (c(prm.dt), c(prm.arm_cap), c(prm.position_mode, bool), c(prm.offsets), c(np.broadcast_to(prm.tool, (n,))),
           c(prm.stiffness), c(prm.max_joint_speed), c(np.cos(np.radians(prm.max_correction_deg))))  # fmt: skip
    ct = prm.contact
    contact = (c(prm.valve_rows), c(ct["k_n_per_m"]), c(ct["r_g_m"]), c(ct["r_v_m"]), c(ct["capture_radius_m"]))
    sensor = (c(prm.bias), c(prm.limit), c(prm.max_torque))
    lowpass = LowPassBatch(STOP_FILTER_CUTOFF_HZ, prm.rate_hz)  # its design; the state is walked here
    sos, primed = c(lowpass._sos), np.zeros(npad, dtype=bool)
    lp_state = np.zeros((*lowpass._state.shape[:-1], npad))
    adm = (c(prm.rate_limited, bool), c(prm.beta), c(prm.beta_max), c(prm.max_rate))
    adm_state = (np.zeros(npad), np.zeros(npad))
    z_ref, n_ref = np.zeros((3, npad)), np.zeros((2, npad))
    # this tick's values (qd, q_next, n1, n2, τx, τy, β, ‖τ × z_G‖, filtered radius, ‖τ_xy‖, V, V̇, θ, t_c, first)
    sc = (np.zeros((7, npad)), np.zeros((7, npad)), *(np.zeros(npad) for _ in range(12)), np.zeros(npad, dtype=bool))
    peak_tau, peak_rate = np.full(npad, -np.inf), np.full(npad, -np.inf)
    first_logged, last_logged = np.full(npad, -1, dtype=np.int64), np.full(npad, -1, dtype=np.int64)
    st = (q_cmd, qd_cmd, np.full(npad, np.nan), peak_tau, peak_rate, first_logged, last_logged, np.full(npad, np.nan))
    prm_t = (c(prm.dt), c(prm.duration_s), c(prm.stop_radius), c(prm.stop_hold), c(prm.stop_min))
    fields = (*TRACE_FIELDS, "n_norm") if record else ("theta_rad", "tau_radius_filtered_nm", "n_norm")
    slots = np.array([fields.index(f) if f in fields else -1 for f in TRACE_ORDER], dtype=np.int64)
    # each condition's trace contiguous (field, condition, tick): the rows read it per condition, and a tick's
    # writes, strided, stay in cache (a line per condition and field)
    trace = np.full((len(fields), npad, steps), np.nan)
    v, q_bad, gv22 = np.zeros((6, npad)), np.zeros(npad, dtype=bool), np.zeros(npad)
    event = np.zeros(npad, dtype=np.int64)
    qd, q_next, n1, n2 = sc[0], sc[1], sc[2], sc[3]
    spin, ticks, periods, t_end = c(prm.spin), c(first_tick, np.int64), c(prm.period_ns, np.int64), c(t_end_grasp)
    noise_s = np.zeros((6, npad))
    monitors: dict[int, SafetyMonitor] = {}
    blocks = NoiseBlocks(noise, n)
    state = (alive, event, ticks, periods, t_end, in_grasp, in_correct, t_start, q_t, q_cmd, qd_cmd, d, m,
             grasp_point, arm, contact, sensor, noise_s, sos, lp_state, primed, adm, adm_state, spin, z_ref, n_ref,
             sc, st, prm_t, trace, slots, v, q_bad, gv22)  # fmt: skip
    s_next = 0
    while s_next < steps:
        chunk, at = blocks.chunk(s_next)
        chunk = np.ascontiguousarray(chunk.transpose(2, 0, 1))  # (N, ticks, 6): as drawn, no copy
        s_next = _ticks(s_next, min(steps, at + chunk.shape[1]), chunk, at, n, *state)
        if not event.any():
            if alive.any():
                continue
            break
        s = s_next - 1  # the tick that left the events
        args = (s, *state)
        cleared = False
        for i in np.flatnonzero(event).tolist():  # what needs words, in the numpy loop's order of checks
            ev = event[i]
            if ev == EV_TRIP:
                mon = monitors.setdefault(i, SafetyMonitor(prm.limits(i)))
                reason = ("arm reports non-finite joint positions" if q_bad[i]
                          else _sensor_reason(i, prm, mon, bool((np.abs(v[:, i]) >= prm.limit[:, i]).any()),
                                              v[3:, i]))  # fmt: skip
                ends.end(i, "aborted", reason or "")
            elif ev == EV_NOT_FACING:
                ends.end(i, "failed", f"ValueError: tool axis has z_V component {gv22[i]:.3g}: "
                         "the gripper does not face the valve")  # fmt: skip
            elif ev == EV_CHECK:
                reason, status = _command_checks(i, prm, monitors, n_ref[:, i], (n1[i], n2[i]), qd[:, i],
                                                 q_next[:, i])  # fmt: skip
                if reason:
                    ends.end(i, status, reason)
                else:
                    event[i], cleared = EV_COMMIT, True
                    continue
            else:
                ends.end(i, "finished", "")
            event[i] = EV_NONE
        if cleared:  # the commands Python's checks let through finish their tick
            _tick(True, *args)
            for i in np.flatnonzero(event == EV_FINISHED).tolist():
                ends.end(i, "finished", "")
                event[i] = EV_NONE
        alive[:n] = ~ends.done
    return _rows(prm, ends, {f: trace[k, :n].T for k, f in enumerate(fields)}, fields, first_logged[:n],
                 last_logged[:n], first_tick, peak_tau[:n], peak_rate[:n], record)  # fmt: skip
