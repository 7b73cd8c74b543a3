"""Admittance policies (docs/admittance.md): positive, finite, rate-bounded, and V̇ ≤ 0 along the loop."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers.sim.valve import gripper_torque
from runner.trial.control import (
    ConstantAdmittance,
    RateLimitedAdmittance,
    correction_rate,
    lyapunov_rate,
    make_admittance,
    misalignment_rate,
)
from runner.trial.filters import LowPass

radii = st.floats(0.0, 5.0, allow_nan=False)
K, R = 625.0, 0.02  # k r_G r_V = 0.25 N·m/rad, as protocols/paper-table1.toml
MAX_RATE = math.radians(5.0)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(radii, radii), min_size=1, max_size=50))
def test_policies_never_return_a_non_positive_or_non_finite_beta(samples) -> None:
    for policy in (ConstantAdmittance(0.52, max_rate_rad_s=MAX_RATE),
                   RateLimitedAdmittance(0.52, beta_max=2.0, max_rate_rad_s=MAX_RATE)):  # fmt: skip
        for raw, filtered in samples:
            beta = policy.beta(raw, filtered)
            assert math.isfinite(beta) and beta > 0.0
            assert beta * raw <= MAX_RATE * (1 + 1e-12)  # the rate bound, whatever the torque
            assert beta <= max(0.52, getattr(policy, "beta_max", 0.52)) + 1e-12


@settings(max_examples=200, deadline=None)
@given(st.floats(0.01, 10.0), st.lists(st.floats(0.0, 1.0, allow_nan=False), min_size=1, max_size=40))
def test_limit_keeps_beta_positive_and_the_rate_under_the_constant_laws_peak(beta: float, per_beta) -> None:
    policy = RateLimitedAdmittance(0.5, beta_max=10.0, max_rate_rad_s=MAX_RATE)
    peak_constant = 0.0
    for per in per_beta:
        peak_constant = max(peak_constant, 0.5 * per)
        limited = policy.limit(beta, per)
        assert math.isfinite(limited) and limited > 0.0
        assert limited * per <= max(peak_constant, 0.5 * per) * (1 + 1e-12) or limited == pytest.approx(0.5)
        assert limited * per <= MAX_RATE * (1 + 1e-12)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -1e-3])
def test_a_bad_torque_radius_is_refused_by_name(bad: float) -> None:
    policy = RateLimitedAdmittance(0.52, beta_max=2.0, max_rate_rad_s=MAX_RATE)
    with pytest.raises(ValueError, match="tau_xy_nm"):
        policy.beta(bad, 0.01)
    with pytest.raises(ValueError, match="tau_xy_filtered_nm"):
        policy.beta(0.01, bad)


def test_rate_limited_is_the_paper_beta_while_the_torque_grows_and_rises_as_it_shrinks() -> None:
    p = RateLimitedAdmittance(0.5, beta_max=2.0, max_rate_rad_s=MAX_RATE)
    assert p.beta(0.01, 0.01) == pytest.approx(0.5)
    assert p.beta(0.02, 0.02) == pytest.approx(0.5)  # still growing: the reference follows
    assert p.beta(0.01, 0.01) == pytest.approx(1.0)  # half the torque: twice the gain, same rate
    assert p.beta(1e-5, 1e-5) == pytest.approx(2.0)  # the ceiling
    assert p.beta(0.04, 0.01) == pytest.approx(0.5)  # a noisy spike: no more than the constant law would do


def test_the_rate_clamp_binds_both_policies() -> None:
    for policy in (ConstantAdmittance(0.5, max_rate_rad_s=0.01),
                   RateLimitedAdmittance(0.5, beta_max=2.0, max_rate_rad_s=0.01)):  # fmt: skip
        assert policy.beta(0.1, 0.1) == pytest.approx(0.1)  # 0.5 × 0.1 N·m would be 0.05 rad/s


def test_make_admittance_names_the_policies() -> None:
    assert isinstance(make_admittance("constant", beta=0.5, max_rate_rad_s=1.0), ConstantAdmittance)
    assert isinstance(make_admittance("rate-limited", beta=0.5, beta_max=1.0, max_rate_rad_s=1.0),
                      RateLimitedAdmittance)  # fmt: skip
    with pytest.raises(ValueError, match="unknown admittance policy 'fast'"):
        make_admittance("fast", beta=0.5, max_rate_rad_s=1.0)
    with pytest.raises(ValueError, match="beta_max"):
        RateLimitedAdmittance(0.5, beta_max=0.4, max_rate_rad_s=1.0)


def _closed_loop(policy, n0, *, spin=0.8, dt=0.01, seconds=30.0, noise_nm=0.0, seed=0):
    """The law at 100 Hz on the spring model with the policy's β, as the trial runs it."""
    rng = np.random.default_rng(seed)
    lowpass = LowPass(2.0, 1 / dt)
    n = np.array(n0, dtype=float)
    out = []
    for i in range(round(seconds / dt)):
        tau = gripper_torque(spin * i * dt, n[0], n[1], k=K, r_g=R, r_v=R)
        tau = tau + noise_nm * rng.standard_normal(3)
        tau[2] = 0.0
        fx, fy = lowpass([tau[0], tau[1]])
        beta = policy.beta(math.hypot(tau[0], tau[1]), math.hypot(fx, fy))
        beta = policy.limit(beta, correction_rate(n, tau, 1.0))
        n_dot = misalignment_rate(n, tau, beta)
        out.append((math.hypot(*n), lyapunov_rate(n, n_dot), correction_rate(n, tau, beta), beta))
        n = n + dt * n_dot
    return np.array(out)


@pytest.mark.parametrize("n0", [(0.0, -0.0524), (0.0699, -0.0262), (0.27, 0.0)])
def test_v_dot_never_positive_along_the_loop_with_the_rate_limited_policy(n0) -> None:
    trace = _closed_loop(RateLimitedAdmittance(0.52, beta_max=2.56, max_rate_rad_s=MAX_RATE), n0)
    assert np.all(trace[:, 1] <= 1e-15)  # V̇ = β·(V̇ at β = 1) ≤ 0 for any β > 0
    assert trace[-1, 0] < 0.01 * trace[0, 0]
    assert np.all(trace[:, 2] <= MAX_RATE * (1 + 1e-9))


def test_rate_limited_converges_faster_without_a_higher_peak_rate() -> None:
    n0 = (0.0349, -0.0524)
    const = _closed_loop(ConstantAdmittance(0.52, max_rate_rad_s=MAX_RATE), n0, noise_nm=6e-4)
    fast = _closed_loop(RateLimitedAdmittance(0.52, beta_max=2.56, max_rate_rad_s=MAX_RATE), n0, noise_nm=6e-4)

    def reach(trace, level=0.0025):
        above = np.flatnonzero(trace[:, 0] >= level)
        return (above[-1] + 1) * 0.01

    assert reach(fast) < 0.5 * reach(const)
    assert fast[:, 2].max() <= const[:, 2].max() * (1 + 1e-12)  # the exact bound: never above the paper's peak


def test_the_adaptive_protocol_runs_through_the_trial_loop(tmp_path) -> None:
    """paper-table1-adaptive through run_sim_trial: β rises above the paper's, V̇ ≤ 0 on every tick
    (noise off, so V̇ is the law's own), the rate stays within the limit, and ‖n‖ gets there sooner."""
    from pathlib import Path

    import orjson
    from mcap.reader import make_reader

    from protocols import record
    from protocols.schema import load_protocol
    from runner.lab.session import run_sim_trial

    root = Path(__file__).resolve().parents[1] / "protocols"
    quiet = ["sim.torque_noise_nm=0.0", "sim.force_noise_n=0.0"]
    states = {}
    for name in ("paper-table1", "paper-table1-adaptive"):
        protocol = load_protocol(root / f"{name}.toml", quiet)
        result = run_sim_trial(protocol, protocol.trials()[0], str(tmp_path / name))
        assert result.status == "finished", result.reason
        with open(result.path, "rb") as f:
            messages = make_reader(f).iter_messages(topics=[record.CONTROLLER_STATE])
            states[name] = [orjson.loads(m.data) for _, _, m in messages]
    adaptive, constant = states["paper-table1-adaptive"], states["paper-table1"]
    assert max(s["beta"] for s in adaptive) > 2.0 and {s["beta"] for s in constant} == {0.52}
    assert all(s["V_dot"] <= 1e-15 for s in adaptive)
    limit = math.radians(5.0)
    assert all(s["correction_rate_rad_s"] <= limit * (1 + 1e-9) for s in adaptive)
    peak = max(s["correction_rate_rad_s"] for s in adaptive)
    assert peak <= max(s["correction_rate_rad_s"] for s in constant) * (1 + 1e-9)

    def reach(trace, level=0.0025):
        t0 = trace[0]["t_s"]
        norms = [math.hypot(s["n1"], s["n2"]) for s in trace]
        last_above = max(i for i, v in enumerate(norms) if v >= level)
        return trace[last_above + 1]["t_s"] - t0

    assert reach(adaptive) < 0.5 * reach(constant)
