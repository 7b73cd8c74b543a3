"""The performance work: each fast path equals what it replaces, and `valve bench --quick` reports every
figure. Nothing here is timed: a slow machine passes, a wrong number fails."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import typer
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.signal import butter, sosfilt
from typer.testing import CliRunner

from drivers import kinematics as kin
from drivers.clock import SimClock
from drivers.sim import valve
from drivers.sim.world import SimWrenchSensor
from protocols.schema import load_protocol
from runner.bench import suite as bench
from runner.cli import bench as cli_bench
from runner.lab.devices import build_sim
from runner.trial import control
from runner.trial.control import _haptic_step_reference, haptic_step
from runner.trial.filters import LowPass, butter_lowpass_sos
from runner.trial.phases import plan_joint_targets, valve_transform

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
TOOL = kin.ROBOTIQ_2F85_OFFSET_M
STEP_FIELDS = ("n", "tau_in_valve_nm", "omega_base_rad_s", "qd_rad_s", "v", "v_dot", "t_gripper_in_valve")


@pytest.fixture(scope="module")
def grasp():
    protocol = load_protocol(HARDWARE, [])
    trial = protocol.trials()[-1]
    _, q = plan_joint_targets(protocol, trial, kin.HOME_Q_RAD)
    return protocol, trial, q, valve_transform(trial.valve.position_m, trial.valve.rpy_deg)


# The control step ---------------------------------------------------------------------------------


@settings(max_examples=150, deadline=None)
@given(
    arrays(np.float64, (7,), elements=st.floats(-0.1, 0.1, allow_nan=False)),
    arrays(np.float64, (3,), elements=st.floats(-0.5, 0.5, allow_nan=False)),
    st.floats(0.01, 2.0),
    st.floats(-1.0, 1.0, allow_nan=False),
)
def test_haptic_step_equals_the_step_through_the_public_functions(grasp, dq, tau, beta, spin) -> None:
    _, _, q, t_valve = grasp
    kw = {"beta": beta, "spin_rate": spin, "tool_offset_m": TOOL}
    fast, ref = haptic_step(q + dq, tau, t_valve, **kw), _haptic_step_reference(q + dq, tau, t_valve, **kw)
    for name in STEP_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(fast, name)), np.asarray(getattr(ref, name)),
                                   rtol=1e-12, atol=1e-15, err_msg=name)  # fmt: skip
    assert isinstance(fast.n, tuple) and fast.qd_rad_s.shape == (7,) and fast.t_gripper_in_valve.shape == (4, 4)


def test_haptic_step_refuses_what_the_public_functions_refuse(grasp) -> None:
    _, _, q, t_valve = grasp
    kw = {"beta": 0.18, "spin_rate": 0.5, "tool_offset_m": TOOL}
    with pytest.raises(ValueError, match="tau"):
        haptic_step(q, np.array([0.0, math.nan, 0.0]), t_valve, **kw)
    with pytest.raises(ValueError, match="q"):
        haptic_step(np.full(7, math.inf), np.zeros(3), t_valve, **kw)
    with pytest.raises(ValueError, match="beta"):
        haptic_step(q, np.zeros(3), t_valve, beta=-1.0, spin_rate=0.5, tool_offset_m=TOOL)
    with pytest.raises(ValueError, match="spin_rate"):
        haptic_step(q, np.zeros(3), t_valve, beta=0.18, spin_rate=math.nan, tool_offset_m=TOOL)
    flipped = t_valve.copy()
    flipped[:3, :3] = -flipped[:3, :3] @ np.diag([1.0, -1.0, 1.0])  # the valve faces away from the gripper
    with pytest.raises(ValueError, match="does not face the valve"):
        haptic_step(q, np.zeros(3), flipped, **kw)


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (7,), elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_scalar_kinematics_equals_the_arrays(q) -> None:
    cols, p, jac = kin.kinematics_scalar(q, TOOL)
    tool, j = kin.kinematics(q, TOOL)
    np.testing.assert_array_equal(np.array(cols).T, tool[:3, :3])
    np.testing.assert_array_equal(p, tool[:3, 3])
    np.testing.assert_array_equal(np.array(jac).T, j)
    np.testing.assert_array_equal(kin.forward_kinematics(q, TOOL), tool)
    np.testing.assert_array_equal(kin.geometric_jacobian(q, TOOL), j)


def test_the_cholesky_shortcut_solves_as_the_svd_does() -> None:
    rng = np.random.default_rng(7)
    fast_used = 0
    for _ in range(300):
        u, _, vt = np.linalg.svd(rng.normal(size=(6, 6)))
        sv = np.sort(rng.uniform(0.0, 2.0, 6))[::-1]
        sv[-1] = rng.choice([rng.uniform(0.0, 0.08), rng.uniform(0.08, 1.0)])  # either side of σ0 = 0.04
        a = (u * sv) @ vt
        b = rng.normal(size=6)
        x, ref = kin.dls_solve(a, b), kin._dls_svd(a, b)
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-12)
        fast_used += sv[-1] > kin._DLS_SIGMA_MIN
    assert fast_used > 50
    singular = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, 0.0])
    assert np.all(np.isfinite(kin.dls_solve(singular, np.ones(6))))  # damped, not a LinAlgError


@settings(max_examples=100, deadline=None)
@given(arrays(np.float64, (7,), elements=st.floats(-3.0, 3.0, allow_nan=False)))
def test_the_unrolled_chain_is_the_dh_product(q) -> None:
    """_chain_scalar (joints 1–6 in one branch-free loop, joint 7 written out) against T_i = Rz(θ)·Tz(d)·Rx(α)."""

    def rz(t):
        c, s = math.cos(t), math.sin(t)
        return np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])

    def rx(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[1, 0, 0, 0], [0, c, -s, 0], [0, s, c, 0], [0, 0, 0, 1]])

    t = rx(math.pi)  # base → 0
    axes, origins = [], []
    for qi, th0, d, alpha in zip(q, kin._THETA0, kin._D, kin._ALPHA, strict=True):
        axes.append(t[:3, 2])
        origins.append(t[:3, 3])
        t = t @ rz(qi + th0) @ kin.transform(np.eye(3), [0, 0, d]) @ rx(alpha)
    got_axes, got_origins, cols, p = kin._chain_scalar(q, TOOL)
    np.testing.assert_allclose(np.array(got_axes), np.array(axes), atol=1e-12)
    np.testing.assert_allclose(np.array(got_origins), np.array(origins), atol=1e-12)
    np.testing.assert_allclose(np.array(cols).T, t[:3, :3], atol=1e-12)
    np.testing.assert_allclose(p, t[:3, 3] + TOOL * t[:3, 2], atol=1e-12)


def test_the_one_call_gram_matrix_is_the_matmul() -> None:
    """dls_solve's aᵀa − σ₀²I by BLAS syrk (upper triangle, what the Cholesky reads) equals the numpy product."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        a = rng.normal(size=(6, 6))
        for m in (a, np.asfortranarray(a)):
            got = kin._syrk(1.0, m.T, beta=-1.0, c=kin._DLS_SIGMA_MIN2_I)
            np.testing.assert_allclose(np.triu(got), np.triu(m.T @ m - kin._DLS_SIGMA_MIN2_I), rtol=1e-13, atol=1e-14)
    np.testing.assert_array_equal(kin._DLS_SIGMA_MIN2_I, kin._DLS_SIGMA_MIN**2 * np.eye(6))  # not overwritten


@settings(max_examples=200, deadline=None)
@given(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-1.0, 1.0),
       st.floats(0.01, 2.0))  # fmt: skip
def test_the_scalar_omega_turns_the_axis_as_eq14_says(n1, n2, t0, t1, t2, b) -> None:
    """The control step's scalar Ω (eqs. 15–18) against eq. 14 itself: Ω × z_G = ż_G = −β (τ × z_G)."""
    z = np.array([n1, n2, 1.0]) / math.sqrt(n1 * n1 + n2 * n2 + 1.0)
    omega = np.array(control._omega_in_valve(n1, n2, t0, t1, t2, b))
    np.testing.assert_allclose(np.cross(omega, z), -b * np.cross([t0, t1, t2], z), atol=1e-13)


@settings(max_examples=100, deadline=None)
@given(
    arrays(np.float64, (7,), elements=st.floats(-0.1, 0.1, allow_nan=False)),
    arrays(np.float64, (3,), elements=st.floats(-0.5, 0.5, allow_nan=False)),
    st.floats(0.01, 2.0),
)
def test_the_step_rate_per_beta_is_correction_rate(grasp, dq, tau, beta) -> None:
    """The trial logs β·step.rate_per_beta() for correction_rate(n, τ, β): the same bits, at any β (n, τ are
    independent of β), and a tuple torque (a wrench sample's) gives the step an array gives."""
    _, _, q, t_valve = grasp
    kw = {"spin_rate": 0.5, "tool_offset_m": TOOL}
    step = haptic_step(q + dq, tuple(tau.tolist()), t_valve, beta=beta, **kw)
    other = haptic_step(q + dq, tau, t_valve, beta=0.5 * beta, **kw)
    per = step.rate_per_beta()
    assert per == control.correction_rate(step.n, step.tau_in_valve_nm, 1.0) == other.rate_per_beta()
    assert beta * per == control.correction_rate(step.n, step.tau_in_valve_nm, beta)
    assert step.n == other.n and step.tau_xyz == other.tau_xyz
    same = haptic_step(q + dq, tau, t_valve, beta=beta, **kw)
    for name in STEP_FIELDS:
        np.testing.assert_array_equal(np.asarray(getattr(step, name)), np.asarray(getattr(same, name)), err_msg=name)
    # the scalars the trial reads are the arrays' values
    assert list(step.omega_xyz) == step.omega_base_rad_s.tolist()
    assert [list(r) for r in step.gv_rows] == step.t_gripper_in_valve[:3].tolist()
    assert step.t_gripper_in_valve[3].tolist() == [0.0, 0.0, 0.0, 1.0]
    ref = _haptic_step_reference(q + dq, tau, t_valve, beta=beta, **kw)  # the public constructor's scalars
    np.testing.assert_allclose(ref.gv_rows, step.gv_rows, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(ref.omega_xyz, step.omega_xyz, rtol=1e-12, atol=1e-15)
    assert ref.rate_per_beta() == pytest.approx(per, rel=1e-12, abs=1e-15)


def test_the_pinocchio_model_is_the_dh_table() -> None:
    pytest.importorskip("pinocchio")
    import pinocchio as pin

    model, data, frame = bench.gen3_pinocchio_model(TOOL)
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = kin.HOME_Q_RAD + rng.normal(0.0, 0.5, 7)
        jac = pin.computeFrameJacobian(model, data, q, frame, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        tool, j = kin.kinematics(q, TOOL)
        np.testing.assert_allclose(data.oMf[frame].homogeneous, tool, atol=1e-12)
        np.testing.assert_allclose(jac, j, atol=1e-12)


# The simulated world ------------------------------------------------------------------------------


def test_gripper_torque_and_spin_angle_scalars_equal_the_checked_functions() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        theta, n1, n2 = rng.uniform(-math.pi, math.pi), *rng.uniform(-0.4, 0.4, 2)
        p = rng.normal(0.0, 1e-3, 3)
        tau = valve.gripper_torque(theta, n1, n2, k=1500.0, r_g=0.02, r_v=0.02, p_g=p)
        assert valve._gripper_torque_scalars(theta, n1, n2, 1500.0, 0.02, 0.02, *p) == tuple(tau.tolist())
        r = valve.gripper_frame(n1, n2) @ np.array([[math.cos(theta), -math.sin(theta), 0.0],
                                                    [math.sin(theta), math.cos(theta), 0.0], [0.0, 0.0, 1.0]])
        got = valve.spin_angle(r)
        assert got == pytest.approx((n1, n2, theta), abs=1e-12)


class _PerReadNoise(SimWrenchSensor):
    """The sensor as it drew its noise before: one draw of n rows per read."""

    def _noise_block(self, n: int) -> list[list[float]]:
        return (self._rng.normal(0.0, 1.0, (n, 6)) * self._sigma).tolist()


def test_sensor_noise_drawn_in_blocks_is_the_per_read_stream(grasp) -> None:
    protocol, trial, q, _ = grasp
    runs = []
    for cls in (SimWrenchSensor, _PerReadNoise):
        clock = SimClock()
        d = build_sim(protocol, trial, clock, q0_rad=q)
        d.arm.set_gripper(1.0)
        sensor = cls(clock, d.world, rate_hz=7000.0, seed=11)
        samples = []
        for _ in range(300):  # ~70 samples a read: the 1024-row blocks run out mid-read several times
            clock.sleep_until_ns(clock.now_ns() + 10_000_000)
            samples += sensor.drain()
        runs.append(samples)
    assert len(runs[0]) > 3 * 1024
    assert runs[0] == runs[1]


def test_the_world_scalar_path_and_the_arrays_agree(grasp) -> None:
    protocol, trial, q, _ = grasp
    sims = []
    for _ in range(2):
        clock = SimClock()
        d = build_sim(protocol, trial, clock, q0_rad=q)
        d.arm.set_gripper(1.0)
        sims.append((clock, d))
    for i in range(20):
        for clock, d in sims:
            clock.sleep_until_ns((i + 1) * 10_000_000)
            d.arm.send_joint_positions(q + 0.002 * i)
        (_, a), (_, b) = sims
        q_true = np.array(a.arm._q_target) + np.array(a.arm._offsets) + np.array(a.arm._deflection_value)
        force, tau = a.world.wrench_on_valve()
        fs, ts = b.world._wrench_scalars()
        assert a.world.in_contact and b.world.in_contact
        assert (tuple(force.tolist()), tuple(tau.tolist())) == (fs, ts)
        np.testing.assert_array_equal(a.arm.external_wrench_in_base, b.arm.external_wrench_in_base)
        r = a.world.t_valve_in_base[:3, :3]
        np.testing.assert_allclose(a.arm.external_wrench_in_base, [0.0, 0.0, 0.0, *(r @ -tau)], atol=1e-15)
        # the pose the contact used: FK of the true joints at the previous update's deflection
        np.testing.assert_allclose(kin._transform_from_scalars(a.arm._true_cols, a.arm._true_p),
                                   kin.forward_kinematics(q_true, TOOL), atol=1e-14)  # fmt: skip


# The filter ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("order", [1, 2, 3, 4, 5])
def test_butterworth_design_equals_scipy(order: int) -> None:
    ours = np.array(butter_lowpass_sos(order, 2.0, 100.0))
    theirs = butter(order, 2.0, fs=100.0, output="sos")
    x = np.random.default_rng(order).normal(size=3000)
    np.testing.assert_allclose(sosfilt(ours, x), sosfilt(theirs, x), atol=1e-12)
    if order == 2:
        np.testing.assert_allclose(ours, theirs, rtol=1e-13)
    lp = LowPass(2.0, 100.0, order=order, channels=1)
    assert lp([0.3])[0] == pytest.approx(0.3, abs=1e-12)  # primed at steady state
    with pytest.raises(ValueError):
        butter_lowpass_sos(order, 60.0, 100.0)


# The benchmark ------------------------------------------------------------------------------------


def test_percentiles_and_spreads() -> None:
    assert bench.percentile([3.0, 1.0, 2.0], 50.0) == 2.0
    assert bench.percentile(list(map(float, range(1, 101))), 99.0) == 99.0
    assert math.isnan(bench.percentile([], 50.0))
    assert bench._spread("x", [1.0, 2.0, 3.0], unit="_us") == {"x_us_median": 2.0, "x_us_p99": 3.0}
    assert bench._spread("r", [1.0, 2.0, 3.0], higher_is_better=True) == {"r": 2.0, "r_p99": 1.0}
    assert bench.missing_or_not_finite({}) == list(bench.REQUIRED_KEYS)


def test_protobuf_messages_carry_the_record_format() -> None:
    pytest.importorskip("google.protobuf")
    from protocols import record

    classes = bench.protobuf_classes()
    assert set(classes) == set(record.TOPICS)
    msg = classes[record.JOINT_STATE](t_s=0.5, q_rad=np.arange(7.0), qd_rad_s=[0.0] * 7)
    back = classes[record.JOINT_STATE].FromString(msg.SerializeToString())
    assert back.t_s == 0.5 and list(back.q_rad) == list(range(7))


def _bench_app() -> typer.Typer:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """valve"""

    cli_bench.register(app)
    return app


def test_valve_bench_quick_reports_every_figure(tmp_path: Path) -> None:
    """The whole quick benchmark: every figure present and finite (how fast is not checked)."""
    out = tmp_path / "bench.json"
    result = CliRunner().invoke(_bench_app(), ["bench", "--quick", "--json", str(out)])
    assert result.exit_code == 0, result.output
    data = json.loads(out.read_text())
    assert bench.missing_or_not_finite(data) == []
    for when in ("start", "end"):  # the host's speed, by the same workload, at both ends of the run
        assert math.isfinite(data["machine"][f"reference_ms_{when}"]) and data["machine"][f"reference_ms_{when}"] > 0
    assert "reference workload:" in result.output
    for name in bench.LOOP_NAMES[:5]:  # every wall-clock loop of the quick run says how its trial ended
        assert data[f"loop_{name}_status"] in ("finished", "aborted"), name
    for name in bench.loop_trips(data):
        assert f"loop_{name} tripped" in result.output
    assert set(data["targets"]) == set(bench.TARGETS)
    for key in bench.TARGETS:
        assert key in result.output
    for peer, key in (("pinocchio", "kinematics_vs_pinocchio_ratio"), ("protobuf", "json_vs_protobuf_encode_ratio"),
                      ("NetFT", "netft_reader_vs_package_cpu_ratio")):  # fmt: skip
        assert (key in data and math.isfinite(data[key])) or peer in data["skipped"], peer


def test_the_cli_starts_without_the_plotting_and_signal_libraries() -> None:
    """Every `valve` command (and every dry-run start) imports runner.cli: matplotlib (0.35 s) and
    scipy.signal (0.5 s) are imported only by what plots or filters offline."""
    import subprocess
    import sys

    code = ("import sys, runner.cli; heavy = {'matplotlib', 'scipy.signal', 'pandas'} & set(sys.modules); "
            "assert not heavy, sorted(heavy)")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])


def test_a_loop_that_tripped_is_reported_not_counted_missing() -> None:
    """A trip before the first tick leaves that loop without timing: excused, and named by loop_trips."""
    complete = dict.fromkeys(bench.REQUIRED_KEYS, 1.0)
    assert bench.missing_or_not_finite(complete) == [] and bench.loop_trips(complete) == {}
    tripped = {**complete, "loop_1khz_loaded_status": "aborted", "loop_1khz_loaded_reason": "wrench sensor: stale",
               "loop_1khz_loaded_period_error_p99_frac": math.nan}  # fmt: skip
    assert bench.missing_or_not_finite(tripped) == []
    assert bench.loop_trips(tripped) == {"1khz_loaded": "aborted: wrench sensor: stale"}
    # a NaN without a trip is still a hole, and so is a key that is not there at all
    assert bench.missing_or_not_finite({**complete, "loop_1khz_period_error_p99_frac": math.nan}) == [
        "loop_1khz_period_error_p99_frac"]
    del tripped["loop_1khz_loaded_period_error_p99_frac"]
    assert bench.missing_or_not_finite(tripped) == ["loop_1khz_loaded_period_error_p99_frac"]


def test_steal_is_read_from_the_aggregate_cpu_line() -> None:
    stat = ("cpu  469770 0 42747 636285 3027 0 7970 382 0 0\n"
            "cpu0 192694 0 16580 365626 726 0 4299 205 0 0\n")  # fmt: skip
    assert bench.steal_from_proc_stat(stat, 100) == 3.82
    assert math.isnan(bench.steal_from_proc_stat("cpu0 1 2 3 4 5 6 7 8\n", 100))  # no aggregate line
    assert math.isnan(bench.steal_from_proc_stat("cpu  1 2 3 4\n", 100))  # a kernel without the column
