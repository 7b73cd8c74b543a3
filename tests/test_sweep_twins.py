"""Each batched twin (the sweep engine's parts) against its scalar original, at random points.

The twins do the scalar functions' operations in the same order on arrays; where numpy's routine is not the
scalar one (atan2, hypot, the 6×6 solve), the values agree to rounding, so the bounds here are a few ulps
scaled by the conditioning, not a loose tolerance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import kinematics as kin
from drivers.sim import valve
from drivers.sim.world import SensorNoiseBatch
from runner.trial import control
from runner.trial.filters import LowPass, LowPassBatch

RNG = np.random.default_rng(17)
N = 300


def _near_grasp_q(n: int) -> np.ndarray:
    """Joint configurations around a hardware-grid grasp (where the sweep runs), (7, n)."""
    q0 = np.radians([0.0, 40.0, 180.0, -100.0, 0.0, -50.0, 90.0])
    return q0[:, None] + RNG.normal(0.0, 0.4, (7, n))


def test_chain_and_jacobian_batch_equal_the_scalar_chain() -> None:
    q = RNG.uniform(-3.0, 3.0, (7, N))
    tool = RNG.uniform(0.0, 0.2, N)
    axes, origins, cols, p = kin.chain_batch(q, tool)
    jac = kin.jacobian_batch(axes, origins, p)
    for i in range(N):
        a, o, c, pp = kin._chain_scalar(q[:, i].tolist(), float(tool[i]))
        assert np.array_equal(axes[:, :, i], np.array(a))  # the same operations: bit for bit
        assert np.array_equal(origins[:, :, i], np.array(o))
        assert np.array_equal(cols[:, :, i], np.array(c))
        assert np.array_equal(p[:, i], np.array(pp))
        assert np.array_equal(jac[:, :, i], np.array(kin._jacobian_columns(a, o, pp)).T)


def test_joint_velocities_batch_solves_eq20_as_the_scalar_solve() -> None:
    q = _near_grasp_q(N)
    q[:, :5] = 0.0  # a few singular arms (joints aligned): the damped route must agree too
    axes, origins, _, p = kin.chain_batch(q, kin.ROBOTIQ_2F85_OFFSET_M)
    jac = kin.jacobian_batch(axes, origins, p)
    omega = RNG.normal(0.0, 0.05, (3, N))
    spin = RNG.uniform(-1.0, 1.0, N)
    qd = kin.joint_velocities_batch(jac, omega, spin)
    bad = ~kin._well_conditioned_batch(jac[:, :6])
    assert bad[:5].all() and not bad[5:].all()
    for i in range(N):
        cols = kin._jacobian_columns(*kin._chain_scalar(q[:, i].tolist(), kin.ROBOTIQ_2F85_OFFSET_M)[:2],
                                     p[:, i].tolist())  # fmt: skip
        ref = kin.joint_velocities_scalar(cols, omega[:, i].tolist(), float(spin[i]))
        scale = np.abs(ref).max() + 1e-300
        assert np.abs(qd[:, i] - ref).max() <= 1e-12 * scale, i


def test_the_batched_conditioning_test_is_the_cholesky_test() -> None:
    a = RNG.normal(0.0, 1.0, (6, 6, N))
    u, _, vt = np.linalg.svd(a.transpose(2, 0, 1))
    sv = RNG.uniform(0.0, 0.08, (N, 6))  # σ_min on both sides of σ₀ = 0.04
    a = np.einsum("nij,nj,njk->ikn", u, sv, vt)
    ok = kin._well_conditioned_batch(a)
    expect = sv.min(axis=1) > kin._DLS_SIGMA_MIN
    margin = np.abs(sv.min(axis=1) - kin._DLS_SIGMA_MIN) > 1e-9
    assert np.array_equal(ok[margin], expect[margin])
    assert ok.any() and not ok.all()


def test_inverse_kinematics_batch_finds_the_scalar_solutions() -> None:
    q_true = _near_grasp_q(40)
    targets = np.stack([kin.forward_kinematics(q_true[:, i], 0.12) for i in range(40)], axis=-1)
    seeds = q_true + RNG.normal(0.0, 0.05, q_true.shape)
    q, ok = kin.inverse_kinematics_batch(targets, seeds, 0.12)
    for i in range(40):
        try:
            ref = kin.inverse_kinematics(targets[:, :, i], seeds[:, i], 0.12)
        except ValueError:
            assert not ok[i]
            continue
        assert ok[i]
        assert np.abs(q[:, i] - ref).max() < 1e-9


def test_gripper_torque_and_spin_angle_batch_equal_the_scalars() -> None:
    theta = RNG.uniform(-7.0, 7.0, N)
    n1, n2 = RNG.uniform(-0.6, 0.6, N), RNG.uniform(-0.6, 0.6, N)
    k, rg, rv = RNG.uniform(100, 3000, N), RNG.uniform(0.005, 0.05, N), RNG.uniform(0.005, 0.05, N)
    p = RNG.normal(0.0, 1e-3, (3, N))
    tau = valve.gripper_torque_batch(theta, n1, n2, k, rg, rv, *p)
    r = RNG.normal(size=(3, 3, N))
    spins = valve.spin_angle_batch(r[0, 0], r[1, 0], r[2, 0], r[0, 2], r[1, 2], np.abs(r[2, 2]) + 0.1)
    for i in range(N):
        ref = valve._gripper_torque_scalars(theta[i], n1[i], n2[i], k[i], rg[i], rv[i], *p[:, i])
        # α* comes from atan2 (numpy's is 1 ulp off libm's at times): the terms of eq. 13 are k·(r_G + r_V)²
        bound = 1e-15 * k[i] * (rg[i] + rv[i]) ** 2
        assert max(abs(tau[j][i] - ref[j]) for j in range(3)) <= bound
        ref = valve._spin_angle_scalars(r[0, 0, i], r[1, 0, i], r[2, 0, i], r[0, 2, i], r[1, 2, i],
                                        abs(r[2, 2, i]) + 0.1)  # fmt: skip
        assert spins[0][i] == ref[0] and spins[1][i] == ref[1]
        assert abs(spins[2][i] - ref[2]) <= 4.5e-16 * max(1.0, abs(ref[2]))  # atan2: numpy's, not libm's


def test_haptic_step_batch_equals_haptic_step() -> None:
    q = _near_grasp_q(N) * 0.05 + np.radians([0.0, 40.0, 180.0, -100.0, 0.0, -50.0, 90.0])[:, None] * 0.95
    t_valve = kin.transform(kin.rotation_from_rpy(math.pi, 0.0, 0.0), [0.5, 0.0, 0.2])
    rows = t_valve[:3][:, :, None]
    t0, t1 = RNG.normal(0.0, 0.2, N), RNG.normal(0.0, 0.2, N)
    beta, spin = RNG.uniform(0.01, 2.0, N), RNG.uniform(-1.0, 1.0, N)
    geo, omega, qd, v, v_dot = control.haptic_step_batch(q, t0, t1, rows, beta=beta, spin_rate=spin,
                                                          tool_offset_m=0.12)  # fmt: skip
    rpb = control.rate_per_beta_batch(geo.n1, geo.n2, t0, t1, np.zeros(N))
    checked = 0
    for i in range(N):
        try:
            ref = control.haptic_step(q[:, i], np.array([t0[i], t1[i], 0.3]), t_valve, beta=float(beta[i]),
                                      spin_rate=float(spin[i]), tool_offset_m=0.12)  # fmt: skip
        except ValueError:
            assert not geo.facing[i]
            continue
        checked += 1
        assert geo.facing[i]
        assert np.array_equal(geo.gv[:, :, i], np.array(ref.gv_rows))
        assert (geo.n1[i], geo.n2[i]) == ref.n
        assert np.abs(omega[:, i] - ref.omega_base_rad_s).max() <= 1e-17 + 1e-15 * np.abs(ref.omega_base_rad_s).max()
        assert np.abs(qd[:, i] - ref.qd_rad_s).max() <= 1e-12 * np.abs(ref.qd_rad_s).max()
        assert v[i] == ref.v and math.isclose(v_dot[i], ref.v_dot, rel_tol=1e-14, abs_tol=1e-300)
        assert math.isclose(rpb[i], ref.rate_per_beta(), rel_tol=1e-15)
    assert checked > N // 2


@pytest.mark.parametrize("policy", ["constant", "rate-limited"])
def test_admittance_batch_follows_the_policies(policy: str) -> None:
    m, steps = 64, 200
    beta0, beta_max = RNG.uniform(0.05, 0.3, m), RNG.uniform(0.5, 2.0, m)
    max_rate = RNG.uniform(0.02, 0.2, m)
    scalar = [control.make_admittance(policy, beta=beta0[i], beta_max=beta_max[i], max_rate_rad_s=max_rate[i])
              for i in range(m)]  # fmt: skip
    batch = control.AdmittanceBatch(np.full(m, policy == "rate-limited"), beta0, beta_max, max_rate)
    active = np.ones(m, dtype=bool)
    for _ in range(steps):
        raw, filt, rpb = RNG.uniform(0, 0.4, m), RNG.uniform(0, 0.4, m), RNG.uniform(0, 0.4, m)
        raw[::7] = 0.0
        filt[::5] = 0.0
        b = batch.beta(raw, filt, active)
        lim = batch.limit(b, rpb, active)
        for i in range(m):
            bi = scalar[i].beta(raw[i], filt[i])
            assert b[i] == bi
            assert lim[i] == scalar[i].limit(bi, rpb[i])


def test_lowpass_batch_is_lowpass_per_condition() -> None:
    rates = np.array([100.0, 100.0, 250.0, 1000.0, 50.0])
    batch = LowPassBatch(2.0, rates)
    scalars = [LowPass(2.0, r) for r in rates]
    start = np.array([0, 3, 1, 0, 5])  # conditions start at different steps, as in the sweep engine
    for step in range(40):
        x = RNG.normal(size=(2, rates.size))
        active = step >= start
        y = batch(x, active)
        for i in np.flatnonzero(active):
            assert y[:, i].tolist() == scalars[i](x[:, i].tolist())


def test_the_tick_by_tick_solver_answers_as_dls_solve() -> None:
    """DlsSolverBatch along drifting systems (eq. 20 in a correction) that cross σ₀ both ways."""
    m = 64
    base = RNG.normal(0.0, 1.0, (6, 6, m))
    u, _, vt = np.linalg.svd(base.transpose(2, 0, 1))
    solver = kin.DlsSolverBatch()
    for step in range(60):
        sv = np.linspace(1.0, 0.12, 6)[None].repeat(m, 0)
        sv[:, -1] = 0.12 - 0.0017 * step * (np.arange(m) % 3 == 0)  # a third of them drift through σ₀ = 0.04
        a = np.einsum("nij,nj,njk->ikn", u, sv, vt) + 1e-4 * step * base
        b = RNG.normal(size=(6, m))
        x = solver.solve(a, b)
        for i in range(m):
            ref = kin.dls_solve(np.asfortranarray(a[:, :, i]), b[:, i].copy())
            assert np.abs(x[:, i] - ref).max() <= 1e-11 * max(1.0, np.abs(ref).max()), (step, i)


def test_the_batched_noise_is_each_sensors_own_stream() -> None:
    """SensorNoiseBatch's padded rows and blocks, however they are interleaved and whichever conditions they
    draw for, are the rows each `SimWrenchSensor` draws from `default_rng(seed)`: six σ-scaled normals per
    sample, in order."""
    seeds = [3, 0, 41, 7]
    sigma = RNG.uniform(1e-4, 1e-2, (len(seeds), 6))
    batch = SensorNoiseBatch(seeds, sigma)
    got: list[list[np.ndarray]] = [[] for _ in seeds]
    # the moves' draws: a different count each, for some of the conditions, then for all
    for columns, counts in (([1, 3], [6, 8]), ([0, 1, 2, 3], [3, 0, 7, 1])):
        padded = batch.rows_padded(np.array(columns), np.array(counts))
        assert padded.shape == (len(columns), max(counts), 6)
        for j, (i, c) in enumerate(zip(columns, counts, strict=True)):
            got[i].append(padded[j, :c])
            assert not padded[j, c:].any()  # zeros after a condition's own rows
    for n in (256, 3, 256):
        block = batch.block(n, np.arange(len(seeds)))
        assert block.shape == (n, 6, len(seeds))
        for i in range(len(seeds)):
            got[i].append(block[:, :, i])
    for i, seed in enumerate(seeds):
        rows = np.concatenate(got[i])
        ref = np.random.default_rng(seed).normal(0.0, 1.0, (rows.shape[0], 6)) * sigma[i]
        assert np.array_equal(rows, ref) and np.array_equal(np.signbit(rows), np.signbit(ref))
