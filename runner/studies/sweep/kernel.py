"""The batch engine's grasp and correction ticks, compiled (numba; the `fast` extra).

`grasp_and_correct` is the twin of engine._grasp_and_correct: the same lockstep loop over ticks, the same
operations in the same order, but each tick is one call of `_tick`, which walks the conditions one at a time in
scalars instead of one numpy operation at a time on (…, N) arrays. Why: the numpy tick costs 12–16 µs of CPU
per condition-tick on this machine, bound by numpy's per-call and per-element cost (~500 calls a tick); the
compiled one 2.5–3.8 µs (docs/performance.md).

What needs words stays in Python, as in the numpy loop: a tick's trips are flagged by the kernel and worded
by engine._sensor_reason and the scalar SafetyMonitor; a command the cheap tests flag goes to
engine._command_checks, and when that lets it through a second `_tick` call (`commit_only`) finishes its tick.

Agreement: tests/test_sweep.py holds this loop to the numpy one and to the per-trial dry run (to rounding:
eq. 20's solve eliminates in another order than LAPACK's gesv), and its solve to `kin.dls_solve`.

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
# The helpers are inlined into `_tick`: up to ~10 % faster ticks (the best of four alternated runs; the medians
# were equal), for 29 s of first compile instead of 20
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
def _chain(q, tool, axes, origins, cols, p):
    """`kin.chain_batch` for one configuration q (7,), into axes (7, 3), origins (7, 3), cols (3, 3), p (3,)."""
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0  # base → 0: Rx(π)
    p0 = p1 = p2 = 0.0
    for i in range(6):  # α = π/2
        axes[i, 0], axes[i, 1], axes[i, 2] = z0, z1, z2
        origins[i, 0], origins[i, 1], origins[i, 2] = p0, p1, p2
        th = q[i] + _TH0[i]
        c, s = math.cos(th), math.sin(th)
        d = _D[i]
        p0, p1, p2 = p0 + d * z0, p1 + d * z1, p2 + d * z2
        x0, x1, x2, y0, y1, y2, z0, z1, z2 = (c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2, z0, z1, z2,
                                              s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2)  # fmt: skip
    axes[6, 0], axes[6, 1], axes[6, 2] = z0, z1, z2
    origins[6, 0], origins[6, 1], origins[6, 2] = p0, p1, p2
    th = q[6] + _TH0[6]
    c, s = math.cos(th), math.sin(th)
    d = _D[6]
    p0, p1, p2 = p0 + d * z0, p1 + d * z1, p2 + d * z2
    x0, x1, x2, y0, y1, y2, z0, z1, z2 = (c * x0 + s * y0, c * x1 + s * y1, c * x2 + s * y2,
                                          s * x0 - c * y0, s * x1 - c * y1, s * x2 - c * y2, -z0, -z1, -z2)  # fmt: skip
    cols[0, 0], cols[0, 1], cols[0, 2] = x0, x1, x2
    cols[1, 0], cols[1, 1], cols[1, 2] = y0, y1, y2
    cols[2, 0], cols[2, 1], cols[2, 2] = z0, z1, z2
    p[0], p[1], p[2] = p0 + tool * z0, p1 + tool * z1, p2 + tool * z2


@_inline
def _in_valve(r, i, v0, v1, v2):
    """R_Vᵀ v for the valve rows r (3, 4, N) of condition i: Σ_k r[k, c] v_k, summed over k in order."""
    return (r[0, 0, i] * v0 + r[1, 0, i] * v1 + r[2, 0, i] * v2,
            r[0, 1, i] * v0 + r[1, 1, i] * v1 + r[2, 1, i] * v2,
            r[0, 2, i] * v0 + r[1, 2, i] * v1 + r[2, 2, i] * v2)  # fmt: skip


@_inline
def _spin_angle(x0, x1, x2, z0, z1, z2):
    """`valve.spin_angle_batch` with its frame (`_frame_batch`, eqs. 1–2) for one pose: (θ, x_G, y_G)."""
    n1, n2 = z0 / z2, z1 / z2
    s = math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    r1 = math.sqrt(n2 * n2 + 1.0)
    r1s = r1 * s
    xg0, xg1, xg2, yg0, yg1, yg2 = (1.0 + n2 * n2) / r1s, -n1 * n2 / r1s, -n1 / r1s, 0.0, 1.0 / r1, -n2 / r1
    theta = math.atan2(x0 * yg0 + x1 * yg1 + x2 * yg2, x0 * xg0 + x1 * xg1 + x2 * xg2)
    return theta, xg0, xg1, xg2, yg0, yg1, yg2


@_inline
def _positive_definite(m, shift):
    """m − shift·I positive definite (Cholesky's pivots all > 0), for m = aᵀa (6 × 6, its upper triangle;
    overwritten): `kin._well_conditioned_batch`'s test."""
    for k in range(6):
        m[k, k] -= shift
    for k in range(6):
        dk = m[k, k]
        if not dk > 0.0:
            return False
        for a in range(k + 1, 6):
            col = m[k, a] / dk  # m symmetric: m[a, k] = m[k, a]
            for b in range(a, 6):
                m[a, b] -= col * m[k, b]
    return True


@_inline
def _solve6(a, b, x, aug):
    """x with a·x = b (6 × 6): Gaussian elimination with partial pivoting, as `kin._solve_batch`; aug (6, 7) is
    scratch."""
    for row in range(6):
        for col in range(6):
            aug[row, col] = a[row, col]
        aug[row, 6] = b[row]
    for k in range(6):
        piv, best = k, abs(aug[k, k])
        for row in range(k + 1, 6):  # the first largest, as argmax
            if abs(aug[row, k]) > best:
                piv, best = row, abs(aug[row, k])
        if piv != k:
            for col in range(7):
                aug[k, col], aug[piv, col] = aug[piv, col], aug[k, col]
        for row in range(k + 1, 6):
            f = aug[row, k] / aug[k, k]
            for col in range(k, 7):
                aug[row, col] -= f * aug[k, col]
    for k in range(5, -1, -1):
        acc = aug[k, 6]
        if k < 5:
            s = aug[k, k + 1] * x[k + 1]
            for j in range(k + 2, 6):
                s = s + aug[k, j] * x[j]
            acc = acc - s
        x[k] = acc / aug[k, k]


@_inline
def _dls_solve(a, b, x, ata, aug):
    """`kin.dls_solve`: the plain solve where σ_min(a) > σ₀ (the Cholesky test), else the damped SVD route.
    ata (6, 6) and aug (6, 7) are scratch."""
    for j in range(6):  # aᵀa's upper triangle, each entry summed over the rows in order
        for k in range(j, 6):
            acc = a[0, j] * a[0, k]
            for row in range(1, 6):
                acc = acc + a[row, j] * a[row, k]
            ata[j, k] = acc
    if _positive_definite(ata, _SIGMA0 * _SIGMA0):
        _solve6(a, b, x, aug)
        return
    u, sv, vt = np.linalg.svd(a)  # near a singularity (rare): `_dls_svd`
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
def _lowpass(sos, st, primed, i, ch, x):
    """`LowPassBatch` for channel ch of condition i: one sample x through the sections (direct form II
    transposed); the first sample starts the filter at steady state (`_prime`)."""
    if not primed:
        xp = x
        for k in range(sos.shape[0]):
            b0, b1, b2, a1, a2 = sos[k, 0, i], sos[k, 1, i], sos[k, 2, i], sos[k, 4, i], sos[k, 5, i]
            gain = (b0 + b1 + b2) / (1.0 + a1 + a2)
            y = gain * xp
            z1 = b2 * xp - a2 * y
            st[k, 1, ch, i] = z1
            st[k, 0, ch, i] = b1 * xp - a1 * y + z1
            xp = y
    for k in range(sos.shape[0]):
        b0, b1, b2, a1, a2 = sos[k, 0, i], sos[k, 1, i], sos[k, 2, i], sos[k, 4, i], sos[k, 5, i]
        z0, z1 = st[k, 0, ch, i], st[k, 1, ch, i]
        y = b0 * x + z0
        st[k, 0, ch, i] = b1 * x - a1 * y + z1
        st[k, 1, ch, i] = b2 * x - a2 * y
        x = y
    return x


@_inline
def _remainder_2pi(x):
    """engine._remainder_2pi (math.remainder(x, 2π), exactly)."""
    r = np.fmod(x, _TWO_PI)
    return r - _TWO_PI if r > math.pi else (r + _TWO_PI if r < -math.pi else r)


@_inline
def _commit(i, s, t_s, sc, st, prm, trace, slots):
    """The end of condition i's correction tick s once its command passed the checks (the numpy loop's
    `ok`): the command, the trace row, the peaks, the stop rule and the budget. True when it ends here."""
    q_cmd, qd_cmd, theta_u, peak_tau, peak_rate, first_logged, last_logged, below_since = st
    qd, q_next, n1, n2, tx, ty, beta, rpb, radius, tau_xy, v_lyap, v_dot, theta, t_c, first = sc
    dt, duration, stop_radius, stop_hold, stop_min = prm
    for j in range(7):
        q_cmd[j, i] = q_next[j, i]
        qd_cmd[j, i] = qd[j, i]
    tu = theta_u[i] + _remainder_2pi(theta[i] - theta_u[i])
    theta_u[i] = theta[i] if first[i] else tu
    rate = beta[i] * rpb[i]
    values = (t_s, theta_u[i], n1[i], n2[i], tx[i], ty[i], beta[i], v_lyap[i], v_dot[i], radius[i], rate,
              math.hypot(n1[i], n2[i]))  # TRACE_ORDER  # fmt: skip
    for f in range(12):
        if slots[f] >= 0:
            trace[slots[f], s, i] = values[f]
    peak_tau[i] = _nmax(peak_tau[i], tau_xy[i])
    peak_rate[i] = _nmax(peak_rate[i], rate)
    if first_logged[i] < 0:
        first_logged[i] = s
    last_logged[i] = s
    tc = t_c[i]
    ended = tc + dt[i] > duration[i] + 1e-9  # the correction budget
    # the stop rule: filtered ‖τ_xy‖ below the radius for the hold (and the minimum duration)
    below_since[i] = (tc if below_since[i] != below_since[i] else below_since[i]) if radius[i] < stop_radius[i] \
        else math.nan  # fmt: skip
    if stop_radius[i] > 0.0 and below_since[i] == below_since[i] and tc - below_since[i] >= stop_hold[i] \
            and tc >= stop_min[i]:  # fmt: skip
        ended = True
    return ended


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
    dt, cap, position_mode, offsets, tool, stiffness, max_joint_speed, cos_limit = arm
    r, k_n, r_g, r_v, capture = contact
    bias, limit, max_torque = sensor
    rate_limited, beta0, beta_max, max_rate = adm
    tau_ref, rate_ref = adm_state
    spin = law
    qd, q_next, n1, n2, tx, ty, beta, rpb, radius, tau_xy, v_lyap, v_dot, theta, t_c, first = sc
    n = q_t.shape[1]
    axes = np.empty((7, 3))
    origins = np.empty((7, 3))
    cols = np.empty((3, 3))
    p = np.empty(3)
    qq = np.empty(7)
    qm = np.empty(7)
    a = np.empty((6, 6))
    b = np.empty(6)
    x = np.empty(6)
    ata = np.empty((6, 6))
    aug = np.empty((6, 7))
    for i in range(n):
        if commit_only:
            if event[i] == EV_COMMIT:
                t_s = ((first_tick[i] + s) * period_ns[i]) * 1e-9
                event[i] = EV_FINISHED if _commit(i, s, t_s, sc, st, prm, trace, slots) else EV_NONE
            continue
        event[i] = EV_NONE
        if not alive[i]:
            continue
        t_s = ((first_tick[i] + s) * period_ns[i]) * 1e-9
        # sense: the arm advances toward its goal (`advance_batch`), its true joints (with the calibration
        # offsets) deflect under the last contact torque (`chain_batch`, `deflection_batch`)
        dti = dt[i]
        for j in range(7):
            qt = q_t[j, i]
            if position_mode[i]:
                lim = cap[j, i] * dti
                e = q_cmd[j, i] - qt
                qt = qt + (lim if e > lim else (-lim if e < -lim else e))
            else:
                qt = qt + qd_cmd[j, i] * dti
            q_t[j, i] = qt
            qq[j] = (qt + offsets[j, i]) + d[j, i]
        _chain(qq, tool[i], axes, origins, cols, p)
        m0, m1, m2 = m[0, i], m[1, i], m[2, i]
        kj = stiffness[i]
        finite = True
        for j in range(7):  # Jᵀw / K for a pure torque; rigid arms (K = 0) do not deflect
            dj = (axes[j, 0] * m0 + axes[j, 1] * m1 + axes[j, 2] * m2) / (kj if kj != 0.0 else 1.0)
            qq[j] = dj if kj != 0.0 else 0.0  # d_new
            finite = finite and math.isfinite(q_t[j, i] + qq[j])
        # the valve pushes back (`tool_in_valve_batch`, `contact_batch`: eqs. 4–13)
        gx0, gx1, gx2 = _in_valve(r, i, cols[0, 0], cols[0, 1], cols[0, 2])
        gz0, gz1, gz2 = _in_valve(r, i, cols[2, 0], cols[2, 1], cols[2, 2])
        pv0, pv1, pv2 = _in_valve(r, i, p[0] - r[0, 3, i], p[1] - r[1, 3, i], p[2] - r[2, 3, i])
        if s == 0:  # the fingers close on the first grasp tick: they centre the valve where the tool is
            grasp_point[0, i], grasp_point[1, i], grasp_point[2, i] = pv0, pv1, pv2
        g0, g1, g2 = grasp_point[0, i], grasp_point[1, i], grasp_point[2, i]
        px, py, pz = pv0 - g0, pv1 - g1, pv2 - g2
        f0 = f1 = f2 = c0 = c1 = c2 = 0.0
        if (math.sqrt(g0 * g0 + g1 * g1 + g2 * g2) <= capture[i]) and (gz2 > 0.0):
            th, xg0, xg1, xg2, yg0, yg1, yg2 = _spin_angle(gx0, gx1, gx2, gz0, gz1, gz2)
            k = k_n[i]
            rg = r_g[i]
            ct, st_ = math.cos(th), math.sin(th)
            a0, a1, a2 = rg * (ct * xg0 + st_ * yg0), rg * (ct * xg1 + st_ * yg1), rg * (ct * xg2 + st_ * yg2)
            alpha = math.atan2(a1, a0)  # α*, eq. 10
            v0, v1 = r_v[i] * math.cos(alpha), r_v[i] * math.sin(alpha)
            for sign in (1.0, -1.0):  # the + and − contact pairs, eqs. 5 and 7
                cg0, cg1, cg2 = sign * a0 + px, sign * a1 + py, sign * a2 + pz  # eq. 4
                e0, e1, e2 = k * (cg0 - sign * v0), k * (cg1 - sign * v1), k * cg2  # eqs. 11–12
                c0 = c0 + (cg1 * e2 - cg2 * e1)  # eq. 13
                c1 = c1 + (cg2 * e0 - cg0 * e2)
                c2 = c2 + (cg0 * e1 - cg1 * e0)
            k2 = 2.0 * k
            f0, f1, f2 = k2 * px, k2 * py, k2 * pz  # f⁺ + f⁻ (eqs. 11–12)
        # the sensor reads it (`sensor_sample_batch`); `check_sensor` and `check_arm` (`_sensor_trips`)
        clean = (f0, f1, f2, c0, c1, c2)
        sat = False
        for c in range(6):
            y = clean[c] + bias[c, i] + noise[c, i]
            lim = limit[c, i]
            sat = sat or abs(y) >= lim
            v[c, i] = -lim if y < -lim else (lim if y > lim else y)
        bad = sat
        for c in range(3, 6):
            bad = bad or not math.isfinite(v[c, i]) or abs(v[c, i]) > max_torque[i]
        q_bad[i] = not finite
        if bad or not finite:
            event[i] = EV_TRIP
            continue
        for j in range(7):
            d[j, i] = qq[j]
        for c in range(3):  # the torque −R_V τ the arm takes
            m[c, i] = r[c, 0, i] * -c0 + r[c, 1, i] * -c1 + r[c, 2, i] * -c2
        if not in_correct[i]:
            # the grasp ends after the tick at which its time is up; the correction starts on the next tick
            if in_grasp[i] and t_s >= t_end_grasp[i]:
                in_grasp[i], in_correct[i] = False, True
            continue
        # correct: the stop filter, β, the geometry (StepGeometryBatch), the law and eq. 20
        first[i] = t_start[i] != t_start[i]
        if first[i]:
            t_start[i] = t_s
        t_c[i] = t_s - t_start[i]
        tx[i], ty[i] = v[3, i], v[4, i]
        fx = _lowpass(sos, lp_state, primed[i], i, 0, tx[i])
        fy = _lowpass(sos, lp_state, primed[i], i, 1, ty[i])
        primed[i] = True
        radius[i] = math.hypot(fx, fy)
        tau_xy[i] = math.hypot(tx[i], ty[i])
        bt = beta0[i]  # AdmittanceBatch.beta
        if rate_limited[i]:
            tau_ref[i] = _nmax(tau_ref[i], radius[i])
            scale = _nmax(radius[i], tau_xy[i])
            grown = _nmin(beta_max[i], beta0[i] * _nmax(1.0, tau_ref[i] / scale))
            bt = beta_max[i] if scale <= 0.0 else grown
        if tau_xy[i] * bt > max_rate[i]:
            bt = max_rate[i] / tau_xy[i]
        for j in range(7):
            qm[j] = q_t[j, i] + qq[j]
        _chain(qm, tool[i], axes, origins, cols, p)  # at the measured joints q_t + d_new
        xa0, xa1, xa2 = _in_valve(r, i, cols[0, 0], cols[0, 1], cols[0, 2])  # T_G^V's x and z columns
        za0, za1, za2 = _in_valve(r, i, cols[2, 0], cols[2, 1], cols[2, 2])
        if not za2 > 1e-9:  # the tool axis does not face the valve: `haptic_step` raises
            gv22[i] = za2
            event[i] = EV_NOT_FACING
            continue
        m1n, m2n = za0 / za2, za1 / za2
        n1[i], n2[i] = m1n, m2n
        t0, t1, t2 = tx[i], ty[i], 0.0  # eq. 30 drops τ_z
        sq = math.sqrt(m1n * m1n + m2n * m2n + 1.0)
        zc0, zc1, zc2 = m1n / sq, m2n / sq, 1.0 / sq
        cr0, cr1, cr2 = t1 * zc2 - t2 * zc1, t2 * zc0 - t0 * zc2, t0 * zc1 - t1 * zc0
        rpb[i] = math.sqrt(cr0 * cr0 + cr1 * cr1 + cr2 * cr2)  # ‖τ × z_G‖
        rp = rpb[i]
        if rate_limited[i]:  # AdmittanceBatch.limit
            rate_ref[i] = _nmax(rate_ref[i], beta0[i] * rp)
            if bt * rp > rate_ref[i]:
                bt = _nmax(beta0[i], rate_ref[i] / rp)
        if rp * bt > max_rate[i]:
            bt = max_rate[i] / rp
        beta[i] = bt
        # eqs. 14–18 (omega_in_valve_batch)
        za, zb, zc = zc0, zc1, zc2
        zda, zdb, zdc = -bt * (t1 * zc - t2 * zb), -bt * (t2 * za - t0 * zc), -bt * (t0 * zb - t1 * za)  # eq. 14
        norm = math.hypot(zc, zb)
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
        # eq. 20 (joint_velocities_batch): the Jacobian's first six columns, joint 7 spins the gripper
        qd7 = -spin[i]
        for j in range(6):
            ax0, ax1, ax2 = axes[j, 0], axes[j, 1], axes[j, 2]
            r0, r1, r2 = p[0] - origins[j, 0], p[1] - origins[j, 1], p[2] - origins[j, 2]
            a[0, j], a[1, j], a[2, j] = ax1 * r2 - ax2 * r1, ax2 * r0 - ax0 * r2, ax0 * r1 - ax1 * r0
            a[3, j], a[4, j], a[5, j] = ax0, ax1, ax2
        ax0, ax1, ax2 = axes[6, 0], axes[6, 1], axes[6, 2]
        r0, r1, r2 = p[0] - origins[6, 0], p[1] - origins[6, 1], p[2] - origins[6, 2]
        b[0], b[1], b[2] = -(ax1 * r2 - ax2 * r1) * qd7, -(ax2 * r0 - ax0 * r2) * qd7, -(ax0 * r1 - ax1 * r0) * qd7
        for c in range(3):
            b[3 + c] = r[c, 0, i] * w0 + r[c, 1, i] * w1 + r[c, 2, i] * w2  # eq. 19: R_V Ω^∨
        _dls_solve(a, b, x, ata, aug)
        for j in range(6):
            qd[j, i] = x[j]
        qd[6, i] = qd7
        zd0, zd1, zd2 = zda, zdb, zdc  # n_dot_batch: the same ż
        nd1, nd2 = (zd0 * zc - za * zd2) / (zc * zc), (zd1 * zc - zb * zd2) / (zc * zc)
        v_lyap[i] = 0.5 * (m1n * m1n + m2n * m2n)
        v_dot[i] = m1n * nd1 + m2n * nd2
        theta[i] = _spin_angle(xa0, xa1, xa2, za0, za1, za2)[0]
        # the checks' cheap tests (engine: check_correction, check_command, check_position, the velocity cap):
        # they let every safe command through; Python's scalar checks decide the rest
        if first[i]:
            z_ref[0, i], z_ref[1, i], z_ref[2, i] = zc0, zc1, zc2  # safety._axis
            n_ref[0, i], n_ref[1, i] = m1n, m2n
        flagged = not (zc0 * z_ref[0, i] + zc1 * z_ref[1, i] + zc2 * z_ref[2, i] > cos_limit[i] + 1e-12)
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
        if _commit(i, s, t_s, sc, st, prm, trace, slots):
            event[i] = EV_FINISHED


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

    def c(x, dtype=float):
        return np.ascontiguousarray(x, dtype=dtype)

    alive = ~ends.done
    in_grasp, in_correct = alive.copy(), np.zeros(n, dtype=bool)
    t_start = np.full(n, np.nan)
    q_t, q_cmd, qd_cmd = c(q_t).copy(), c(q_cmd).copy(), c(qd_cmd).copy()
    d, m, grasp_point = np.zeros((7, n)), np.zeros((3, n)), np.zeros((3, n))
    arm = (c(prm.dt), c(prm.arm_cap), c(prm.position_mode, bool), c(prm.offsets), c(np.broadcast_to(prm.tool, (n,))),
           c(prm.stiffness), c(prm.max_joint_speed), c(np.cos(np.radians(prm.max_correction_deg))))  # fmt: skip
    ct = prm.contact
    contact = (c(prm.valve_rows), c(ct["k_n_per_m"]), c(ct["r_g_m"]), c(ct["r_v_m"]), c(ct["capture_radius_m"]))
    sensor = (c(prm.bias), c(prm.limit), c(prm.max_torque))
    lowpass = LowPassBatch(STOP_FILTER_CUTOFF_HZ, prm.rate_hz)  # its design; the state is walked here
    sos, lp_state, primed = c(lowpass._sos), np.zeros_like(lowpass._state), np.zeros(n, dtype=bool)
    adm = (c(prm.rate_limited, bool), c(prm.beta), c(prm.beta_max), c(prm.max_rate))
    adm_state = (np.zeros(n), np.zeros(n))
    z_ref, n_ref = np.zeros((3, n)), np.zeros((2, n))
    # this tick's values (qd, q_next, n1, n2, τx, τy, β, ‖τ × z_G‖, filtered radius, ‖τ_xy‖, V, V̇, θ, t_c, first)
    sc = (np.zeros((7, n)), np.zeros((7, n)), *(np.zeros(n) for _ in range(12)), np.zeros(n, dtype=bool))
    peak_tau, peak_rate = np.full(n, -np.inf), np.full(n, -np.inf)
    first_logged, last_logged = np.full(n, -1, dtype=np.int64), np.full(n, -1, dtype=np.int64)
    st = (q_cmd, qd_cmd, np.full(n, np.nan), peak_tau, peak_rate, first_logged, last_logged, np.full(n, np.nan))
    prm_t = (c(prm.dt), c(prm.duration_s), c(prm.stop_radius), c(prm.stop_hold), c(prm.stop_min))
    fields = (*TRACE_FIELDS, "n_norm") if record else ("theta_rad", "tau_radius_filtered_nm", "n_norm")
    slots = np.array([fields.index(f) if f in fields else -1 for f in TRACE_ORDER], dtype=np.int64)
    trace = np.full((len(fields), steps, n), np.nan)
    v, q_bad, gv22, event = np.zeros((6, n)), np.zeros(n, dtype=bool), np.zeros(n), np.zeros(n, dtype=np.int64)
    qd, q_next, n1, n2 = sc[0], sc[1], sc[2], sc[3]
    spin = c(prm.spin)
    monitors: dict[int, SafetyMonitor] = {}
    blocks = NoiseBlocks(noise, n)
    for s in range(steps):
        if not alive.any():
            break
        args = (s, alive, event, first_tick, prm.period_ns, t_end_grasp, in_grasp, in_correct, t_start,
                q_t, q_cmd, qd_cmd, d, m, grasp_point, arm, contact, sensor, blocks.at(s),
                sos, lp_state, primed, adm, adm_state, spin, z_ref, n_ref, sc, st, prm_t, trace, slots, v, q_bad,
                gv22)  # fmt: skip
        _tick(False, *args)
        if not event.any():
            continue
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
        alive = ~ends.done
    return _rows(prm, ends, {f: trace[k] for k, f in enumerate(fields)}, fields, first_logged, last_logged,
                 first_tick, peak_tau, peak_rate, record)  # fmt: skip
