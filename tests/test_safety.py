"""Every host-side safety check trips in a simulated fault, stops the arm and ends the trial as aborted
with the check's reason, in the result, the log's outcome and its /events. Simulated clock throughout
(no timing is asserted; the overrun test uses a clock that stalls by construction)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import orjson
import pytest
from mcap.reader import make_reader

from drivers import kinematics as kin
from drivers.base import JointState, SensorHealth
from drivers.clock import SimClock
from protocols import record
from protocols.schema import load_protocol
from runner.lab.devices import build_sim
from runner.lab.session import trial_meta
from runner.log.writer import TrialLog
from runner.trial.phases import ABORTED, FINISHED, TrialSetup, run_trial, sensor_mount, valve_transform
from runner.trial.safety import SafetyLimits, SafetyMonitor

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
SHORT = ["controller.duration_s=4", "controller.stop.hold_s=0"]


def _run(tmp_path: Path, overrides=(), *, clock=None, q0=None, patch=None, trial_index: int = 5):
    """One trial (valve A, θy0 = +15° by default) with an optional fault patched into its devices."""
    protocol = load_protocol(HARDWARE, [*SHORT, *overrides])
    trial = protocol.trials()[trial_index]
    clock = clock or SimClock()
    devices = build_sim(protocol, trial, clock, q0_rad=q0)
    if patch is not None:
        patch(devices)
    log = TrialLog(tmp_path / "t.mcap", trial_meta=trial_meta(protocol, trial, "sim"),
                   protocol_json=protocol.to_json(), protocol_sha256=protocol.sha256())  # fmt: skip
    with log:
        t_valve = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
        setup = TrialSetup(protocol, trial, devices.arm, devices.sensor, clock, log, t_valve, sensor_mount(protocol))
        result = run_trial(setup)
    return result, devices


def _logged(path: Path) -> tuple[dict, list[dict]]:
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    with open(path, "rb") as f:
        events = [orjson.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=[record.EVENTS])]
    return meta[record.META_OUTCOME], events


def _assert_tripped(result, devices, *needles: str) -> list[dict]:
    assert result.status == ABORTED, (result.status, result.reason)
    for needle in needles:
        assert needle in result.reason, result.reason
    assert devices.arm.stopped  # the arm was stopped on the way out
    outcome, events = _logged(Path(result.path))
    assert outcome["status"] == ABORTED and outcome["reason"] == result.reason
    safety = [e for e in events if e["kind"] == record.EVENT_SAFETY]
    assert [e["text"] for e in safety] == [result.reason]
    return events


def test_the_unfaulted_trial_finishes(tmp_path: Path) -> None:
    """The baseline every fault below departs from: no check trips."""
    result, _ = _run(tmp_path)
    assert result.status == FINISHED, result.reason


def test_a_sticking_valve_trips_max_torque(tmp_path: Path) -> None:
    """The valve stops turning: the spinning gripper winds up a torque about the valve axis."""

    def stick(devices) -> None:
        world, arm = devices.world, devices.arm
        clean = world.sensor_reading
        start: list[float] = []

        def reading():
            force, torque = clean()
            if not world.in_contact:
                return force, torque
            q7 = float(arm.read_state().q_rad[6])
            start[:] = start or [q7]
            return force, torque + np.array([0.0, 0.0, 0.5 * abs(q7 - start[0])])  # 0.5 N·m per radian wound

        world.sensor_reading = reading

    result, devices = _run(tmp_path, ["safety.max_torque_nm=0.6"], patch=stick)
    events = _assert_tripped(result, devices, "max_torque_nm", "exceeds")
    assert "correct" in [e["phase"] for e in events if e["kind"] == record.EVENT_SAFETY]


def test_a_correction_beyond_the_envelope_trips(tmp_path: Path) -> None:
    result, devices = _run(tmp_path, ["safety.max_correction_deg=3"])
    _assert_tripped(result, devices, "max_correction_deg")


def test_a_command_faster_than_the_cap_trips_before_it_is_sent(tmp_path: Path) -> None:
    """A spin above safety.max_joint_speed_rad_s: the check runs before the arm sees the command."""
    result, devices = _run(tmp_path, ["controller.spin_rate_rad_s=0.75"])
    _assert_tripped(result, devices, "joint 7 speed", "max_joint_speed_rad_s")
    assert result.status == ABORTED  # not a driver error: the host refused it first


def test_a_command_toward_a_joint_limit_trips_before_it_is_sent(tmp_path: Path) -> None:
    """The arm starts 1° inside joint 2's limit, within the 2° margin: the first command is refused."""
    q0 = kin.HOME_Q_RAD.copy()
    q0[1] = kin.JOINT_LIMITS_RAD[1, 1] - math.radians(1.0)
    result, devices = _run(tmp_path, q0=q0)
    _assert_tripped(result, devices, "joint 2", "outside its limits")


def test_a_stale_sensor_trips(tmp_path: Path) -> None:
    """The sensor stops delivering (a cable pulled mid-trial): its newest sample ages past the limit."""

    def freeze(devices) -> None:
        real = devices.sensor
        calls = [0]

        class Frozen:
            def __getattr__(self, name):
                return getattr(real, name)

            def drain(self):
                calls[0] += 1
                return real.drain() if calls[0] < 200 else []

            def latest(self):
                return real.latest() if calls[0] < 200 else real._latest

        devices.sensor = Frozen()

    result, devices = _run(tmp_path, patch=freeze)
    _assert_tripped(result, devices, "wrench sensor", "old")


def test_a_saturated_sensor_trips(tmp_path: Path) -> None:
    """The Mini40 saturates: the status word turns non-zero and the sample is not trusted."""
    result, devices = _run(tmp_path, ["sim.saturation_torque_nm=0.05"])
    _assert_tripped(result, devices, "wrench sensor", "saturation")


def test_an_arm_fault_trips(tmp_path: Path) -> None:
    def fault_after(devices, n: int = 300) -> None:
        arm = devices.arm
        read = arm.read_state
        count = [0]

        def read_state() -> JointState:
            s = read()
            count[0] += 1
            return s if count[0] < n else JointState(s.q_rad, s.qd_rad_s, s.t_mono_ns, fault=True)

        arm.read_state = read_state

    result, devices = _run(tmp_path, patch=fault_after)
    _assert_tripped(result, devices, "arm reports a fault")


class _StallingClock(SimClock):
    """A wall-clock stand-in whose sleeps overshoot by three periods after a while: every tick is late."""

    simulated = False

    def __init__(self, after: int, period_ns: int) -> None:
        super().__init__()
        self.sleeps, self.after, self.period_ns = 0, after, period_ns

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self.sleeps += 1
        late = 3 * self.period_ns if self.sleeps > self.after else 0
        super().sleep_until_ns(deadline_ns + late)


def test_a_streak_of_overruns_trips(tmp_path: Path) -> None:
    result, devices = _run(tmp_path, clock=_StallingClock(after=100, period_ns=10_000_000))
    _assert_tripped(result, devices, "loop overruns in a row", "max_overrun_streak 10")
    assert result.overruns >= 10


# The monitor on its own: each check and its boundary -----------------------------------------------


@pytest.fixture
def monitor() -> SafetyMonitor:
    return SafetyMonitor(SafetyLimits(max_torque_nm=1.0, max_correction_deg=10.0, max_joint_speed_rad_s=0.5,
                                      max_overrun_streak=3, joint_margin_rad=math.radians(2.0)))  # fmt: skip


def test_monitor_checks_trip_past_their_limits_only(monitor: SafetyMonitor) -> None:
    ok = SensorHealth(ok=True, age_s=0.001)
    assert monitor.check_sensor(ok, np.array([0.0, 0.99, -0.99])) is None
    assert "max_torque_nm" in monitor.check_sensor(ok, np.array([0.0, 0.0, -1.01]))
    assert "non-finite" in monitor.check_sensor(ok, np.array([0.0, math.nan, 0.0]))
    assert "stale" in monitor.check_sensor(SensorHealth(ok=False, age_s=1.0, reason="stale"), None)
    assert monitor.check_command(np.full(7, 0.5)) is None
    assert "joint 3" in monitor.check_command(np.array([0, 0, -0.51, 0, 0, 0, 0.0]))
    assert "non-finite" in monitor.check_command(np.array([0, math.nan, 0, 0, 0, 0, 0.0]))
    assert monitor.check_timing(2) is None and "3 loop overruns" in monitor.check_timing(3)
    q = np.zeros(7)
    assert monitor.check_position(q) is None
    q[3] = kin.JOINT_LIMITS_RAD[3, 1] - math.radians(1.0)
    assert "joint 4" in monitor.check_position(q)
    state = JointState(np.zeros(7), np.zeros(7), 0)
    assert monitor.check_arm(state) is None
    assert "fault" in monitor.check_arm(JointState(np.zeros(7), np.zeros(7), 0, fault=True))
    assert monitor.check_correction((0.1, 0.0)) is None  # no reference yet
    monitor.set_reference_axis((0.0, 0.0))
    assert monitor.check_correction((math.tan(math.radians(9.9)), 0.0)) is None
    assert "max_correction_deg" in monitor.check_correction((math.tan(math.radians(10.1)), 0.0))


def test_monitor_takes_a_wrench_samples_tuple_as_it_takes_the_array(monitor: SafetyMonitor) -> None:
    """The trial hands check_sensor the sample's 3-tuple when the mount is the identity: the same verdicts."""
    ok = SensorHealth(ok=True, age_s=0.001)
    for torque in ((0.0, 0.99, -0.99), (0.0, 0.0, -1.01), (0.0, math.nan, 0.0), (math.nan, 0.0, 2.0), (math.inf, 0, 0)):
        assert monitor.check_sensor(ok, torque) == monitor.check_sensor(ok, np.array(torque, dtype=float))
    assert "non-finite" in monitor.check_sensor(ok, (math.nan, 0.0, 2.0))  # a NaN first or not, it trips


def test_the_scalar_correction_angle_is_the_vector_one(monitor: SafetyMonitor) -> None:
    """check_correction's angle in scalars against the same angle from numpy vectors, either side of the limit."""
    rng = np.random.default_rng(4)
    monitor.set_reference_axis((0.05, -0.03))
    z0 = np.array([0.05, -0.03, 1.0]) / math.sqrt(0.05**2 + 0.03**2 + 1.0)
    tripped = 0
    for _ in range(300):
        n = tuple(rng.uniform(-0.4, 0.4, 2).tolist())
        z = np.array([n[0], n[1], 1.0]) / math.sqrt(n[0] ** 2 + n[1] ** 2 + 1.0)
        angle = math.degrees(math.acos(float(np.clip(z @ z0, -1.0, 1.0))))
        if abs(angle - 10.0) < 1e-9:
            continue  # a rounding apart from the limit: either verdict is right
        reason = monitor.check_correction(n)
        assert (reason is not None) == (angle > 10.0), (n, angle, reason)
        tripped += reason is not None
        if reason is not None:
            assert f"correction {angle:.1f}° from the start pose" in reason
    assert 30 < tripped < 270


@pytest.mark.parametrize("n", [(math.nan, 0.0), (0.0, math.nan), (math.inf, 0.0), (-math.inf, math.nan)])
def test_a_non_finite_gripper_axis_trips_the_correction_check(monitor: SafetyMonitor, n) -> None:
    """acos of a clamped NaN is 0°: without its own check a NaN axis would pass as 'no correction'."""
    monitor.set_reference_axis((0.0, 0.0))
    reason = monitor.check_correction(n)
    assert reason is not None and "non-finite" in reason
