"""The Kinova Gen3 driver against the kortex_api test double (tests/fakes/kortex_api): no network at all.

Nothing here asserts a duration: threads are awaited on events and on the double's call log, with timeouts.
"""

from __future__ import annotations

import importlib
import itertools
import json
import logging
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from drivers.base import Arm
from drivers.kortex import (
    KortexActionError,
    KortexApiMissingError,
    KortexArm,
    KortexConfig,
    KortexConnectionError,
    KortexCredentials,
    KortexCredentialsError,
    KortexError,
    KortexFaultError,
    KortexLimitError,
    KortexLinkError,
    KortexNotReadyError,
    KortexRpcError,
    KortexWatchdogError,
    next_frame_id,
    wrap_to_pi,
)
from tests.loopback import closed_port, mute_port, unanswered_port

FAKES = Path(__file__).parent / "fakes"
REPO = Path(__file__).resolve().parents[1]
HOST = "127.0.0.1"
USER = "lab-operator-7"
PASSWORD = "pw-Zq81-not-admin"
CREDS = KortexCredentials(USER, PASSWORD)
SINGLE, LOW = 2, 3  # Base_pb2.SINGLE_LEVEL_SERVOING, LOW_LEVEL_SERVOING
CAP = math.radians(20.0)
WAIT_S = 3.0  # generous upper bound for a thread to do something; never a measured duration


@pytest.fixture(autouse=True)
def _loopback_only_and_threads_joined(loopback_only):
    """No test reaches an address other than 127.0.0.1, and every driver and double thread is joined."""
    yield
    leftover = [t.name for t in threading.enumerate() if t.name.startswith(("kortex", "fake-gen3"))]
    assert not leftover, f"threads left running: {leftover}"


@pytest.fixture
def double(monkeypatch):
    monkeypatch.syspath_prepend(str(FAKES))
    return importlib.import_module("kortex_api._sim")


@pytest.fixture
def gen3(double):
    robot = double.register(double.FakeGen3(username=USER, password=PASSWORD))
    yield robot
    double.unregister(robot.host)


def make(mode: str = "high_level", **config) -> KortexArm:
    return KortexArm(HOST, mode=mode, config=KortexConfig(**config), credentials=CREDS)


def ticks(robot, name: str = "RefreshFeedback", more: int = 3) -> None:
    """Wait until the driver's thread has made `more` further calls named `name`."""
    assert robot.wait_for(name, count=len(robot.calls_named(name)) + more, timeout=WAIT_S)


def speeds_sent(robot) -> list[list[float]]:
    return [[s.value for s in c.msg.joint_speeds] for c in robot.calls_named("SendJointSpeedsCommand")]


def frames(robot) -> list:
    """The low-level frames the arm took (not the ones refused once it had left low-level servoing)."""
    return [c.msg for c in robot.calls_named("Refresh") if not c.error]


def frame_positions(frame) -> list[float]:
    return [a.position for a in frame.actuators]


def assert_stopped_and_released(robot, start: int = 0) -> None:
    """Stop() then SINGLE_LEVEL_SERVOING then CloseSession then disconnect, per channel, and nothing after.

    Motion is what the arm took: a frame sent while the base was taking the arm back is refused, not motion."""
    calls = robot.calls[start:]
    names = [c.name for c in calls]
    stops = [i for i, n in enumerate(names) if n == "Stop"]
    singles = [i for i, c in enumerate(calls) if c.name == "SetServoingMode" and c.msg.servoing_mode == SINGLE]
    assert stops and singles, names
    closes = {c.channel: i for i, c in enumerate(calls) if c.name == "CloseSession"}
    disconnects = {c.channel: i for i, c in enumerate(calls) if c.name == "disconnect"}
    assert set(closes) == set(disconnects) == {"tcp", "udp"}, names
    moving = {"Refresh", "ExecuteAction", "ExecuteActionFromReference"}
    motion = [
        i
        for i, c in enumerate(calls)
        if not c.error
        and (c.name in moving or (c.name == "SendJointSpeedsCommand" and any(v.value for v in c.msg.joint_speeds)))
    ]
    assert motion and motion[-1] < stops[-1] < singles[-1] < min(closes.values()), names
    for channel in ("tcp", "udp"):
        assert closes[channel] < disconnects[channel], names
    assert max(disconnects.values()) == len(names) - 1, names  # nothing sent after the disconnects
    assert robot.servoing_mode == SINGLE
    assert robot.qd_deg_s == [0.0] * 7
    assert not any(robot.sessions.values()) and not robot.connections


# ---- units at the boundary ----------------------------------------------------------------------------------


def test_feedback_degrees_become_radians_and_359_becomes_minus_1(gen3):
    gen3.q_deg = [359.0, 359.0, 10.0, 230.0, 0.0, 55.0, 90.0]
    gen3.qd_deg_s = [0.0, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0]
    arm = make()
    arm.connect()
    try:
        state = arm.read_state()
    finally:
        arm.close()
    assert state.q_rad[0] == pytest.approx(-0.0174533, abs=1e-6)  # 359° -> -1°, continuous joint 1
    assert state.q_rad[1] == pytest.approx(-0.0174533, abs=1e-6)  # 359° -> -1°, limited joint 2
    assert state.q_rad[3] == pytest.approx(math.radians(-130.0), abs=1e-6)  # 230° -> -130°
    assert state.qd_rad_s[2] == pytest.approx(math.radians(10.0))
    assert state.tau_nm is not None and state.tau_nm[0] == pytest.approx(0.5)
    assert state.fault is False


def test_continuous_joint_is_unwrapped_through_180_and_0(gen3):
    arm = make()
    arm.connect()
    seen = []
    try:
        for k in range(7):  # joint 1 from 0° down to -360°, reported as 0, 300, 240, 180, 120, 60, 0
            gen3.q_deg[0] = -60.0 * k
            seen.append(arm.read_state().q_rad[0])
    finally:
        arm.close()
    assert seen == pytest.approx([math.radians(-60.0 * k) for k in range(7)], abs=1e-6)


# ---- packaging ------------------------------------------------------------------------------------------


def test_missing_wheel_error_names_kortex_api_and_no_deps(monkeypatch):
    for name in [m for m in sys.modules if m == "kortex_api" or m.startswith("kortex_api.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "kortex_api", None)  # import kortex_api -> ModuleNotFoundError
    with pytest.raises(KortexApiMissingError) as info:
        KortexArm(HOST, credentials=CREDS)
    text = str(info.value)
    assert isinstance(info.value, ImportError)
    assert "kortex_api" in text and "--no-deps" in text
    assert "kortex_api-2.6.0.post3-py3-none-any.whl" in text and "protobuf==3.20.3 deprecated" in text


def test_driver_module_imports_without_the_wheel():
    code = "import sys, drivers.kortex; assert 'kortex_api' not in sys.modules"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr


# ---- limits: raised before anything is sent ----------------------------------------------------------------


def test_speed_over_cap_raises_and_nothing_is_sent(gen3):
    with make() as arm:
        qd = np.zeros(7)
        qd[2] = CAP + 0.01
        with pytest.raises(KortexLimitError, match=r"joint 3 \(index 2\) speed \+0\.3591"):
            arm.send_joint_velocities(qd)
        ticks(gen3)  # the sender thread ran and had nothing to send
        assert speeds_sent(gen3) == []
        with pytest.raises(KortexLimitError, match="joint 1"):
            arm.send_joint_velocities([math.nan] + [0.0] * 6)
        ticks(gen3)
        assert speeds_sent(gen3) == []


def test_speed_over_cap_in_low_level_leaves_the_setpoint_where_it_was(gen3):
    with make("low_level") as arm:
        with pytest.raises(KortexLimitError, match=r"joint 7 \(index 6\)"):
            arm.send_joint_velocities([0, 0, 0, 0, 0, 0, -(CAP + 0.05)])
        ticks(gen3, "Refresh", 5)
        sent = frames(gen3)
    first = frame_positions(sent[0])
    assert all(frame_positions(f) == pytest.approx(first, abs=1e-4) for f in sent)


def test_joint2_position_limit_refused(gen3):
    with make("low_level") as arm:
        q = arm.read_state().q_rad.copy()
        q[1] = math.radians(130.0)  # hardware limit ±128.9°
        with pytest.raises(KortexLimitError, match=r"joint 2 \(index 1\) position \+2\.2689 rad \(\+130\.0°\)"):
            arm.send_joint_positions(q)
        ticks(gen3, "Refresh", 5)
        sent = frames(gen3)
        with pytest.raises(KortexLimitError, match="joint 2"):
            arm.move_to_joints(q)
    assert all(frame_positions(f) == pytest.approx(frame_positions(sent[0]), abs=1e-4) for f in sent)
    assert gen3.calls_named("ExecuteAction") == []


def test_speed_toward_joint2_limit_refused_before_it_gets_there(gen3):
    gen3.q_deg[1] = 126.0  # limit 128.9° less the 2° margin: 126.9°
    with make() as arm:
        arm.read_state()
        with pytest.raises(KortexLimitError, match=r"joint 2 .* would pass the limit"):
            arm.send_joint_velocities([0, CAP, 0, 0, 0, 0, 0])
        arm.send_joint_velocities([0, -CAP, 0, 0, 0, 0, 0])  # away from the limit is fine
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
    assert speeds_sent(gen3)[0][1] == pytest.approx(-20.0)


def test_position_jump_refused(gen3):
    with make("low_level", watchdog_s=0.1) as arm:
        q = arm.read_state().q_rad.copy()
        q[4] += 0.1  # 0.1 rad cannot be covered at 0.349 rad/s within the 0.1 s deadline
        with pytest.raises(KortexLimitError, match=r"joint 5 .* from the setpoint"):
            arm.send_joint_positions(q)


def test_config_refuses_caps_above_the_hardware():
    with pytest.raises(ValueError, match=r"joint 5"):
        KortexConfig(speed_caps_rad_s=(CAP,) * 4 + (math.radians(75.0),) + (CAP,) * 2)
    with pytest.raises(ValueError, match=r"joint 4\) = 2.6180 rad: wider than the hardware limit"):
        limits = list(KortexConfig().position_limits_rad)
        limits[3] = math.radians(150.0)
        KortexConfig(position_limits_rad=tuple(limits))


# ---- high-level streaming and the watchdog -------------------------------------------------------------------


def test_high_level_sends_all_seven_joints_in_deg_s_newest_winning(gen3):
    with make() as arm:
        for k in range(5):  # faster than the sender: only the newest needs to reach the arm
            arm.send_joint_velocities([0.01 * k, 0, 0, 0, 0, 0, -0.1])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        ticks(gen3)
        sent = speeds_sent(gen3)
        ids = [s.joint_identifier for s in gen3.calls_named("SendJointSpeedsCommand")[0].msg.joint_speeds]
    assert ids == list(range(7))
    assert sent[-1] == pytest.approx([math.degrees(0.04), 0, 0, 0, 0, 0, math.degrees(-0.1)], abs=1e-4)
    assert len(sent) <= 5


def test_watchdog_sends_zero_speed_and_stop_when_commands_stop(gen3):
    with make(watchdog_s=0.05) as arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert arm.watchdog_tripped.wait(WAIT_S)
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)  # start() sent the first one
        names = gen3.names()
        last_stop = len(names) - 1 - names[::-1].index("Stop")
        assert names[last_stop - 1] == "SendJointSpeedsCommand"
        assert speeds_sent(gen3)[-1] == [0.0] * 7 and speeds_sent(gen3)[0][0] > 0
        assert gen3.qd_deg_s == [0.0] * 7
        with pytest.raises(KortexWatchdogError, match="no command from the control loop"):
            arm.send_joint_velocities(np.zeros(7))
        arm.rearm()
        assert not arm.watchdog_tripped.is_set()
        arm.send_joint_velocities([0.05, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", count=3, timeout=WAIT_S)


def test_watchdog_leaves_a_still_arm_alone(gen3):
    with make(watchdog_s=0.05) as arm:
        arm.send_joint_velocities(np.zeros(7))  # e.g. the loop holds still, then waits for the operator
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        stops = len(gen3.calls_named("Stop"))
        ticks(gen3, more=8)  # longer than the deadline
        assert not arm.watchdog_tripped.is_set()
        assert len(gen3.calls_named("Stop")) == stops
        arm.send_joint_velocities([0.05, 0, 0, 0, 0, 0, 0])  # and commanding again just works


def test_low_level_watchdog_holds_with_frames_while_the_base_takes_the_arm_back(gen3):
    """No blocking call on the 1 kHz thread: while the hand-over's Base calls hang, frames keep going out and
    hold the setpoint; then the arm is in single-level servoing and Stop() was sent, none of it from that thread."""
    with make("low_level", watchdog_s=0.05) as arm:
        arm.send_joint_velocities([0, 0, 0, 0, 0, 0, CAP])
        ticks(gen3, "Refresh", 5)
        stuck = threading.Event()
        gen3.gates.update(SetServoingMode=stuck, Stop=stuck)  # the next servoing-mode change or Stop() hangs
        try:
            assert arm.watchdog_tripped.wait(WAIT_S)  # the control loop went silent
            with gen3.changed:
                assert gen3.changed.wait_for(lambda: gen3.arrived, WAIT_S)  # a Base call is stuck on its way
            before = len(frames(gen3))
            ticks(gen3, "Refresh", 20)  # and the frames keep coming meanwhile
            held = frames(gen3)[before:]
        finally:
            gen3.gates.clear()
            stuck.set()
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)
        with pytest.raises(KortexWatchdogError):
            arm.send_joint_positions(arm.read_state().q_rad)
        calls = list(gen3.calls)
    assert all(frame_positions(f) == frame_positions(held[0]) for f in held)
    assert frame_positions(held[0])[6] != frame_positions(frames(gen3)[0])[6]  # it had moved before the trip
    assert not [c.name for c in calls if c.channel == "tcp" and c.thread == "kortex-cyclic"]
    first_frame = next(i for i, c in enumerate(calls) if c.name == "Refresh")
    single = next(i for i, c in enumerate(calls[first_frame:], first_frame)
                  if c.name == "SetServoingMode" and c.msg.servoing_mode == SINGLE)  # fmt: skip
    stop = next(i for i, c in enumerate(calls) if c.name == "Stop" and i > single)
    taken = [i for i, c in enumerate(calls) if c.name == "Refresh" and not c.error]
    assert taken[-1] < single < stop  # frames until the base has the arm, then Stop()
    assert gen3.rejected_frames == []


def test_low_level_fault_hands_over_without_a_base_call_on_the_cyclic_thread(gen3):
    with make("low_level") as arm:
        ticks(gen3, "Refresh", 3)
        gen3.inject_fault(joint=5)
        with gen3.changed:
            assert gen3.changed.wait_for(lambda: gen3.servoing_mode == SINGLE, WAIT_S)
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)
        with pytest.raises(KortexFaultError):
            arm.send_joint_velocities(np.zeros(7))
    assert not [c.name for c in gen3.calls if c.channel == "tcp" and c.thread == "kortex-cyclic"]


def test_stop_in_low_level_holds_and_does_not_raise(gen3):
    """In low-level servoing the frames hold the arm: stop() holds the setpoint, and the base's refusal of a
    Stop() it has nothing to stop for (ROBOT_NOT_MOVING) is not an error."""
    with make("low_level", watchdog_s=1.0) as arm:
        arm.send_joint_velocities([0, 0, 0, 0, 0, 0, CAP])
        ticks(gen3, "Refresh", 10)
        arm.stop()
        arm.stop()
        before = len(frames(gen3))
        ticks(gen3, "Refresh", 10)
        after = frames(gen3)[before:]
        assert all(frame_positions(f) == frame_positions(after[0]) for f in after)
        arm.send_joint_velocities([0, 0, 0, 0, 0, 0, -CAP])  # still streaming: nothing latched
        assert arm.error is None and not arm.watchdog_tripped.is_set()
    arm.stop()  # closed: nothing to do


# ---- low-level servoing --------------------------------------------------------------------------------------


def test_low_level_first_frame_is_the_measurement_and_ids_increment_mod_65536(gen3, double):
    gen3.q_deg = [10.5, 20.25, 359.5, 230.0, -1.0, 55.0, 90.0]
    measured = gen3.reported_positions_deg()
    arm = make("low_level")
    arm._ll.frame_id = 65533  # the last id sent, near the wrap to see it; the driver counts on from here
    with arm:
        ticks(gen3, "Refresh", 6)
    sent = frames(gen3)
    first = sent[0]
    assert frame_positions(first) == [double.BaseCyclic_pb2.ActuatorCommand(position=p).position for p in measured]
    assert [a.flags for a in first.actuators] == [1] * 7
    assert [f.frame_id for f in sent[:5]] == [65534, 65535, 0, 1, 2]  # incremented before every send
    for prev, cur in itertools.pairwise(sent):
        assert cur.frame_id == next_frame_id(prev.frame_id)
    assert all(a.command_id == f.frame_id for f in sent for a in f.actuators)
    names = gen3.names()
    low = next(i for i, c in enumerate(gen3.calls) if c.name == "SetServoingMode" and c.msg.servoing_mode == LOW)
    assert names.index("RefreshFeedback") < low < names.index("Refresh")
    assert gen3.rejected_frames == [] and gen3.arm_state != double.Common_pb2.ARMSTATE_IN_FAULT


def test_low_level_integrates_velocity_and_interpolates_positions(gen3):
    with make("low_level", watchdog_s=1.0) as arm:  # a loaded host may take 100 ms for ten frames
        q0 = arm.read_state().q_rad.copy()
        for _ in range(5):
            arm.send_joint_velocities([CAP, 0, 0, 0, 0, 0, 0])
            ticks(gen3, "Refresh", 10)
        moved = arm.read_state().q_rad[0] - q0[0]
        target = arm.read_state().q_rad.copy()
        target[5] += 0.01
        arm.send_joint_positions(target)
        with gen3.changed:
            assert gen3.changed.wait_for(lambda: abs(gen3.q_deg[5] - math.degrees(target[5])) < 1e-3, WAIT_S)
    assert moved > 0.0
    steps = np.diff([frame_positions(f) for f in frames(gen3)], axis=0)
    assert np.max(np.abs(steps)) <= math.degrees(CAP) * 0.002 + 1e-4  # capped per 1 ms frame, 2 ms at most
    assert gen3.rejected_frames == []


# ---- faults ----------------------------------------------------------------------------------------------


def test_refuses_to_start_in_fault_and_sends_no_motion(gen3, double):
    gen3.inject_fault(joint=3)
    arm = make("low_level")
    with pytest.raises(KortexFaultError, match=r"refusing to start.*joint 4 fault banks.*clear-faults"):
        arm.start()
    names = gen3.names()
    assert not {"Refresh", "SendJointSpeedsCommand", "SetServoingMode", "ClearFaults"} & set(names), names
    assert not any(gen3.sessions.values()) and not gen3.connections
    with pytest.raises(KortexError, match="closed"):
        arm.send_joint_velocities(np.zeros(7))


def test_refuses_to_start_when_not_ready(gen3, double):
    gen3.arm_state = double.Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL  # e.g. another client streams
    with pytest.raises(KortexNotReadyError, match="ARMSTATE_SERVOING_LOW_LEVEL"):
        make().start()


def test_fault_during_run_latches_until_the_operator_clears_it(gen3):
    with make() as arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        gen3.inject_fault(joint=0)
        ticks(gen3)
        assert isinstance(arm.error, KortexFaultError)
        assert arm.read_state().fault
        with pytest.raises(KortexFaultError, match="joint 1 fault banks"):
            arm.send_joint_velocities(np.zeros(7))
        assert "ClearFaults" not in gen3.names()
        with pytest.raises(KortexFaultError):
            arm.rearm()  # a fault is not a host-side trip
        status = arm.clear_faults()
        assert status.ready and arm.error is None
        arm.send_joint_velocities([0.05, 0, 0, 0, 0, 0, 0])
    assert gen3.names().count("ClearFaults") == 1


def test_lost_feedback_stops_the_arm(gen3):
    with make(feedback_loss_s=0.02) as arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        gen3.refresh_timeouts = 10**6
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)
        with pytest.raises(KortexLinkError, match="no feedback"):
            arm.send_joint_velocities(np.zeros(7))
        gen3.refresh_timeouts = 0


# ---- every exit path stops the arm and returns to single-level servoing ------------------------------------


class _Boom(Exception):
    pass


def _exit_by(how: str, arm: KortexArm, robot) -> None:
    arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, -0.1])
    name = "SendJointSpeedsCommand" if arm.mode == "high_level" else "Refresh"
    assert robot.wait_for(name, timeout=WAIT_S)
    if how == "exception":
        raise _Boom
    if how == "ctrl-c":
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
        signal.raise_signal(signal.SIGINT)
    if how == "sigterm":
        assert signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL  # or this test would kill pytest
        signal.raise_signal(signal.SIGTERM)
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:  # the signal handler runs at the next bytecode boundary
        time.sleep(0.001)
    raise AssertionError("the signal did not interrupt")


@pytest.mark.parametrize("mode", ["high_level", "low_level"])
@pytest.mark.parametrize(
    ("how", "raised"), [("exception", _Boom), ("ctrl-c", KeyboardInterrupt), ("sigterm", SystemExit)]
)
def test_every_exit_path_stops_and_returns_to_single_level(gen3, mode, how, raised):
    with pytest.raises(raised), make(mode) as arm:
        _exit_by(how, arm, gen3)
    assert_stopped_and_released(gen3)
    if mode == "high_level":
        stop = len(gen3.names()) - 1 - gen3.names()[::-1].index("Stop")
        assert gen3.calls[stop - 1].name == "SendJointSpeedsCommand"
        assert speeds_sent(gen3)[-1] == [0.0] * 7
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL  # handed back


@pytest.mark.parametrize("mode", ["high_level", "low_level"])
def test_close_stops_and_returns_to_single_level_once(gen3, mode):
    arm = make(mode)
    arm.start()
    arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
    assert gen3.wait_for("SendJointSpeedsCommand" if mode == "high_level" else "Refresh", timeout=WAIT_S)
    arm.close()
    assert_stopped_and_released(gen3)
    n = len(gen3.calls)
    arm.close()
    arm.stop()
    assert len(gen3.calls) == n


def test_stop_is_safe_any_time(gen3):
    arm = make()
    arm.stop()  # before connecting: nothing to do
    with arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        arm.stop()
        arm.stop()
        ticks(gen3)
        assert gen3.qd_deg_s == [0.0] * 7
        assert speeds_sent(gen3)[-1] == [0.0] * 7
        assert not arm.watchdog_tripped.is_set()


# ---- moves, gripper ------------------------------------------------------------------------------------


def test_home_waits_for_the_action_notification(gen3, double):
    gen3.q_deg = [5.0, 0.0, 170.0, 260.0, 0.0, 30.0, 80.0]
    arm = make()
    arm.connect()
    try:
        arm.move_to_action("Home", timeout_s=WAIT_S)
        state = arm.read_state()
    finally:
        arm.close()
    assert gen3.reported_positions_deg() == pytest.approx(double.HOME_DEG)
    assert state.q_rad[3] == pytest.approx(math.radians(230.0 - 360.0), abs=1e-5)
    names = gen3.names()
    subscribed, executed = names.index("OnNotificationActionTopic"), names.index("ExecuteActionFromReference")
    assert subscribed < executed < names.index("Unsubscribe")


def test_move_that_never_ends_is_stopped_after_the_bounded_wait(gen3):
    gen3.action_behavior = "hang"
    arm = make()
    arm.connect()
    try:
        with pytest.raises(KortexActionError, match=r"did not end within 0\.1 s"):
            arm.move_to_action("Home", timeout_s=0.1)
        names = gen3.names()
        assert names.index("ExecuteActionFromReference") < names.index("Stop") < names.index("Unsubscribe")
        gen3.action_behavior = "abort"
        with pytest.raises(KortexActionError, match="aborted"):
            arm.move_to_action("Retract", timeout_s=WAIT_S)
        with pytest.raises(KortexActionError, match=r"no stored joint-angle action 'Nope'.*'Home'"):
            arm.move_to_action("Nope")
    finally:
        arm.close()


def test_ctrl_c_during_a_move_stops_the_arm(gen3):
    gen3.action_behavior = "hang"

    def interrupt_once_moving() -> None:
        if gen3.wait_for("ExecuteActionFromReference", timeout=WAIT_S):
            os.kill(os.getpid(), signal.SIGINT)  # delivered to the main thread, inside the bounded wait

    helper = threading.Thread(target=interrupt_once_moving, name="test-ctrl-c")
    arm = make()
    arm.connect()
    helper.start()
    try:
        with pytest.raises(KeyboardInterrupt):
            arm.move_to_action("Home", timeout_s=WAIT_S)
    finally:
        helper.join()
        arm.close()
    names = gen3.names()
    assert names.index("ExecuteActionFromReference") < names.index("Stop") < names.index("Unsubscribe")
    assert_stopped_and_released(gen3)


def test_move_to_joints_sends_degrees_in_0_360(gen3):
    with make() as arm:
        q = np.radians([-10.0, 20.0, 30.0, -100.0, 0.0, 40.0, 0.0])
        arm.move_to_joints(q, timeout_s=WAIT_S, speed_rad_s=CAP / 2)
        action = gen3.calls_named("ExecuteAction")[0].msg
        sent = [a.value for a in action.reach_joint_angles.joint_angles.joint_angles]
        assert sent == pytest.approx([350.0, 20.0, 30.0, 260.0, 0.0, 40.0, 0.0], abs=1e-4)
        assert action.reach_joint_angles.constraint.value == pytest.approx(10.0)
        assert wrap_to_pi(arm.read_state().q_rad - q) == pytest.approx(np.zeros(7), abs=1e-5)  # modulo a turn
        with pytest.raises(KortexLimitError):
            arm.move_to_joints(q, speed_rad_s=2 * CAP)


def test_gripper_position_command(gen3):
    with make() as arm:
        arm.set_gripper(0.7)
        assert gen3.gripper_position == pytest.approx(0.7)
        with pytest.raises(KortexLimitError):
            arm.set_gripper(1.5)
    assert len(gen3.calls_named("SendGripperCommand")) == 1


def test_gripper_in_low_level_pauses_and_resumes_the_stream(gen3):
    with make("low_level") as arm:
        ticks(gen3, "Refresh", 3)
        arm.close_gripper()
        assert gen3.gripper_position == pytest.approx(1.0)
        ticks(gen3, "Refresh", 3)
        modes = [c.msg.servoing_mode for c in gen3.calls_named("SetServoingMode")]
    assert modes[:4] == [SINGLE, LOW, SINGLE, LOW]
    assert gen3.rejected_frames == []


# ---- protocol, credentials ----------------------------------------------------------------------------------


def test_kortex_arm_is_an_arm(gen3):
    assert isinstance(make(), Arm)
    assert make(mode="position").mode == "low_level" and make(mode="velocity").mode == "high_level"


def test_credentials_never_in_repr_describe_or_logs(gen3, caplog):
    caplog.set_level(logging.DEBUG)
    arm = make("low_level")
    with arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        ticks(gen3, "Refresh", 3)
        texts = [repr(arm), str(arm), json.dumps(arm.describe()), repr(CREDS), str(CREDS), repr(arm.status())]
    gen3.password = "something-else"
    with pytest.raises(KortexError) as failed:
        make().start()
    texts.append(str(failed.value))
    texts += [r.getMessage() for r in caplog.records] + [repr(r.args) for r in caplog.records]
    assert caplog.records  # the driver did log
    for text in texts:
        assert PASSWORD not in text and USER not in text


def test_credentials_from_environment_or_file(tmp_path, caplog):
    env = {"VALVE_KORTEX_USER": USER, "VALVE_KORTEX_PASSWORD": PASSWORD}
    assert KortexCredentials.resolve(env=env) == CREDS
    with pytest.raises(KortexCredentialsError, match="VALVE_KORTEX_PASSWORD is not set"):
        KortexCredentials.resolve(env={"VALVE_KORTEX_USER": USER})
    path = tmp_path / "kortex.toml"
    path.write_text(f'[kortex]\nusername = "{USER}"\npassword = "{PASSWORD}"\n')
    path.chmod(0o644)
    with caplog.at_level(logging.WARNING):
        creds = KortexCredentials.resolve(env={"VALVE_KORTEX_CONFIG": str(path)})
    assert (creds.username, creds.password) == (USER, PASSWORD)
    assert "chmod 600" in caplog.text and PASSWORD not in caplog.text
    with pytest.raises(KortexCredentialsError, match="no Kortex credentials"):
        KortexCredentials.resolve(env={"VALVE_KORTEX_CONFIG": str(tmp_path / "missing.toml")})


def test_commands_need_start(gen3):
    arm = make()
    with pytest.raises(KortexError, match="not connected"):
        arm.read_state()
    arm.connect()
    try:
        with pytest.raises(KortexError, match="not started"):
            arm.send_joint_velocities(np.zeros(7))
        with pytest.raises(KortexError, match="mode='low_level'"):
            arm.send_joint_positions(np.zeros(7))
    finally:
        arm.close()


# ---- what a real arm on a real network does (issue 18) -------------------------------------------------------


def test_the_double_uses_kinovas_codes_and_builds_kserverexception_from_a_frame(double):
    """The numbers in Kinova's API reference (enums/Api/*ErrorCodes.md, enums/Common/NotificationType.md)."""
    errors = importlib.import_module("kortex_api.autogen.messages.Errors_pb2")
    assert (errors.ERROR_DEVICE, errors.ERROR_PROTOCOL_CLIENT) == (3, 2)
    assert errors.SubErrorCodes.Value("WRONG_SERVOING_MODE") == 75  # a sub-code, not an error code
    assert errors.SubErrorCodes.Value("ROBOT_IN_FAULT") == 22
    assert errors.SubErrorCodes.Value("ROBOT_NOT_MOVING") == 19
    with pytest.raises(ValueError):
        errors.ErrorCodes.Name(75)
    common = double.Common_pb2
    assert (common.NOTIFICATION_TYPE_THRESHOLD, common.NOTIFICATION_TYPE_FIX_RATE, common.NOTIFICATION_TYPE_EVENT) == (
        1, 2, 3)  # fmt: skip
    exc = double.server_error(errors.WRONG_SERVOING_MODE, "Refresh needs LOW_LEVEL_SERVOING")
    assert hasattr(exc, "frame") and (exc.get_error_code(), exc.get_error_sub_code()) == (3, 75)
    text = "Server error name=ERROR_DEVICE, sub name=WRONG_SERVOING_MODE => Refresh needs LOW_LEVEL_SERVOING \n"
    assert str(exc) == text  # the wheel's format
    kce = importlib.import_module("kortex_api.Exceptions.KClientException").KClientException
    client = kce(errors.UNSUPPORTED_NETWORK_TYPE, "udp port")  # (sub_code, description), as the wheel's
    assert not hasattr(client, "get_error_code") and client.error.error_code == errors.ERROR_PROTOCOL_CLIENT


@pytest.mark.parametrize(
    ("failure", "expected"),
    [
        ("server", r"GetArmState failed: ERROR_DEVICE/WRONG_SERVOING_MODE \(3/75\): GetArmState refused"),
        ("timeout", r"GetArmState failed: no answer within 2 s"),
        ("client", r"GetArmState failed: ERROR_PROTOCOL_CLIENT/UNIMPLEMENTED \(2/2\): Activation Status set to False"),
    ],
)
def test_api_errors_become_one_message_naming_host_call_and_codes(gen3, double, failure, expected):
    arm = make()
    arm.connect()
    try:
        if failure == "server":
            gen3.fail_next["GetArmState"] = double.server_error(double.E.WRONG_SERVOING_MODE, "GetArmState refused")
        elif failure == "timeout":
            gen3.fail_next["GetArmState"] = TimeoutError()
        else:
            arm._link._channels[0].router.SetActivationStatus(False)  # the TCP router, as after a teardown
        with pytest.raises(KortexRpcError, match=expected) as info:
            arm.status()
    finally:
        arm.close()
    assert str(info.value).startswith("the Gen3 at 127.0.0.1: ")
    if failure == "server":
        assert (info.value.code, info.value.sub_code) == (3, 75) and info.value.refused
    assert info.value.timed_out == (failure == "timeout")


def _connect_in_thread(arm: KortexArm) -> BaseException | None:
    """connect(), bounded by WAIT_S here so that a connect without its own timeout fails the test, not hangs it."""
    outcome: list[BaseException | None] = []

    def run() -> None:
        try:
            arm.connect()
            outcome.append(None)
        except BaseException as exc:
            outcome.append(exc)

    helper = threading.Thread(target=run, name="test-connect", daemon=True)
    helper.start()
    helper.join(WAIT_S)
    assert outcome, "connect() did not return: it is not bounded by a timeout"
    return outcome[0]


def test_a_closed_port_is_one_clear_connection_error(capfd):
    port = closed_port()
    arm = KortexArm(f"127.0.0.1:{port}", config=KortexConfig(connect_timeout_s=0.5), credentials=CREDS)
    exc = _connect_in_thread(arm)
    assert isinstance(exc, KortexConnectionError), exc
    assert str(exc) == (
        f"cannot reach the Gen3 at 127.0.0.1:{port}: connection refused on the TCP port (is this the arm's "
        "address, and has the arm finished booting?)"
    )
    assert "[TCPTransport.connect] ERROR" not in capfd.readouterr().err  # the wheel's own line stays in the log


def test_an_address_that_never_answers_the_connect_times_out(capfd):
    with unanswered_port() as port:
        arm = KortexArm(f"127.0.0.1:{port}", config=KortexConfig(connect_timeout_s=0.3), credentials=CREDS)
        exc = _connect_in_thread(arm)
    assert isinstance(exc, KortexConnectionError), exc
    assert str(exc) == (
        f"cannot reach the Gen3 at 127.0.0.1:{port}: no answer within 0.3 s (is the arm switched on and cabled "
        "to this computer?)"
    )
    assert "Traceback" not in capfd.readouterr().err


def test_a_port_that_accepts_but_never_answers_is_named(capfd):
    with mute_port() as port:  # connects, then says nothing: CreateSession times out
        arm = KortexArm(f"127.0.0.1:{port}", config=KortexConfig(rpc_timeout_ms=200), credentials=CREDS)
        exc = _connect_in_thread(arm)
    assert isinstance(exc, KortexConnectionError), exc
    assert "CreateSession got no answer within 0.2 s" in str(exc) and f"127.0.0.1:{port}" in str(exc)


def test_a_transient_send_error_in_the_speed_thread_is_retried(gen3, double):
    with make(watchdog_s=1.0) as arm:
        gen3.fail_next["SendJointSpeedsCommand"] = double.server_error(double.E.METHOD_TIMEOUT, "busy")
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", count=2, timeout=WAIT_S)
        ticks(gen3)
        assert arm.error is None
        sent = gen3.calls_named("SendJointSpeedsCommand")
        assert sent[0].error and not sent[1].error
        assert speeds_sent(gen3)[1][0] == pytest.approx(math.degrees(0.1), abs=1e-4)  # the same command, again
        assert gen3.qd_deg_s[0] == pytest.approx(math.degrees(0.1), abs=1e-4)
        arm.send_joint_velocities([0.05, 0, 0, 0, 0, 0, 0])  # and the trial goes on


def test_a_persistent_send_error_ends_the_stream_with_the_arm_stopped(gen3):
    with make(watchdog_s=0.3) as arm:
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        stops = len(gen3.calls_named("Stop"))
        gen3.failing["SendJointSpeedsCommand"] = TimeoutError()
        deadline = time.monotonic() + WAIT_S
        while arm.error is None and time.monotonic() < deadline:
            arm.send_joint_velocities([0.1 + 0.001 * (time.monotonic() % 1), 0, 0, 0, 0, 0, 0])  # a live loop
            time.sleep(0.01)
        assert isinstance(arm.error, KortexLinkError), arm.error
        assert "SendJointSpeedsCommand failed: no answer within 2 s" in str(arm.error)
        assert gen3.wait_for("Stop", count=stops + 1, timeout=WAIT_S)
        assert gen3.qd_deg_s == [0.0] * 7  # the zero speeds failed too, the Stop() did not
        gen3.failing.clear()


def test_a_refused_send_ends_the_stream_at_once(gen3, double):
    with make(watchdog_s=1.0) as arm:
        gen3.fail_next["SendJointSpeedsCommand"] = double.server_error(double.E.WRONG_SERVOING_MODE, "other client")
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)
        assert isinstance(arm.error, KortexLinkError) and "WRONG_SERVOING_MODE (3/75)" in str(arm.error)
        assert len(gen3.calls_named("SendJointSpeedsCommand")) == 2  # the refused one and the zero speeds


def test_stop_is_not_held_up_by_a_stuck_base_call(gen3):
    """A speed command hangs in flight (rpc timeout 10 s): stop() still reaches the arm at once, and if the
    stuck command lands after it, the stream stops the arm again."""
    with make(rpc_timeout_ms=10000, watchdog_s=1.0) as arm:
        stuck = threading.Event()
        gen3.gates["SendJointSpeedsCommand"] = stuck
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_arrived("SendJointSpeedsCommand", timeout=WAIT_S)
        stopper = threading.Thread(target=arm.stop, name="test-stop")
        stopper.start()
        try:
            assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)  # while the speed command is still stuck
        finally:
            gen3.gates.clear()
            stuck.set()
            stopper.join(WAIT_S)
        assert not stopper.is_alive()

        def late() -> int | None:  # the stuck speed command, once the arm has it
            moving = [i for i, c in enumerate(gen3.calls) if c.name == "SendJointSpeedsCommand"
                      and any(v.value for v in c.msg.joint_speeds)]  # fmt: skip
            return moving[-1] if moving else None

        with gen3.changed:
            assert gen3.changed.wait_for(lambda: late() is not None and "Stop" in gen3.names()[late() :], WAIT_S)
        names = gen3.names()
        assert names.index("Stop", late()) > late() and gen3.qd_deg_s == [0.0] * 7  # a late command, stopped again


def test_action_preprocess_abort_ends_the_wait(gen3):
    gen3.action_behavior = "preprocess_abort"  # no ACTION_ABORT follows it
    arm = make()
    arm.connect()
    try:
        with pytest.raises(
            KortexActionError, match=r"aborted by the Gen3 at 127\.0\.0\.1 \(ACTION_PREPROCESS_ABORT: CONTROL_JOINT"
        ):
            arm.move_to_action("Home", timeout_s=WAIT_S)
    finally:
        arm.close()
    names = gen3.names()
    assert names.index("ExecuteActionFromReference") < names.index("Unsubscribe")


def test_the_first_frame_after_reentering_low_level_is_newer(gen3):
    """Re-entering low-level servoing (after a gripper command, after a rearm) never repeats a frame id."""
    with make("low_level", watchdog_s=0.05) as arm:
        ticks(gen3, "Refresh", 3)
        last = frames(gen3)[-1].frame_id
        arm.close_gripper()
        ticks(gen3, "Refresh", 3)
        assert frames(gen3)[-1].frame_id != last and gen3.rejected_frames == []
        arm.send_joint_velocities([0, 0, 0, 0, 0, 0, CAP])
        assert arm.watchdog_tripped.wait(WAIT_S)
        assert gen3.wait_for("Stop", count=3, timeout=WAIT_S)
        arm.rearm()
        ticks(gen3, "Refresh", 3)
        arm.send_joint_velocities(np.zeros(7))
    ids = [c.msg.frame_id for c in gen3.calls_named("Refresh")]  # taken or refused: every frame sent
    assert all(b == next_frame_id(a) for a, b in itertools.pairwise(ids))  # one counter across three entries
    assert gen3.rejected_frames == []  # and the actuators never saw an id that was not newer


def test_rearm_during_the_hand_over_waits_for_it_then_streams_again(gen3):
    with make("low_level", watchdog_s=0.05) as arm:
        arm.send_joint_velocities([0, 0, 0, 0, 0, 0, CAP])
        stuck = threading.Event()
        gen3.gates["SetServoingMode"] = stuck  # the hand-over's call hangs
        assert arm.watchdog_tripped.wait(WAIT_S)
        assert gen3.wait_arrived("SetServoingMode", timeout=WAIT_S)
        rearm = threading.Thread(target=arm.rearm, name="test-rearm")
        rearm.start()
        stuck.set()
        rearm.join(WAIT_S)
        assert not rearm.is_alive()
        ticks(gen3, "Refresh", 5)
        arm.send_joint_velocities(np.zeros(7))  # streaming again
        assert gen3.servoing_mode == LOW
    assert gen3.rejected_frames == []


def test_the_session_timeout_callback_means_sixty_seconds_of_silence(gen3, caplog):
    with make(watchdog_s=1.0) as arm:  # the test sends one command: the watchdog must not trip first
        arm.send_joint_velocities([0.1, 0, 0, 0, 0, 0, 0])
        assert gen3.wait_for("SendJointSpeedsCommand", timeout=WAIT_S)
        gen3.expire_sessions()  # what kortex_api's session thread does after session_inactivity_timeout
        assert isinstance(arm.error, KortexLinkError)
        assert "for 60 s (the session inactivity timeout)" in str(arm.error)
        assert gen3.wait_for("Stop", count=2, timeout=WAIT_S)  # the stream stopped the arm
        n = len(gen3.calls)
        with pytest.raises(KortexLinkError, match="session inactivity timeout"):
            arm.status()  # at once: the session is gone, no call waits out its timeout
        assert len(gen3.calls) == n


def test_clear_faults_follows_ros2_kortex_and_waits_for_the_base_to_settle(gen3):
    gen3.settle_reads = 3  # the base reports IN_FAULT for a few reads after ClearFaults returned
    arm = make()
    arm.connect()
    try:
        gen3.inject_fault(joint=2)
        status = arm.clear_faults()
    finally:
        arm.close()
    assert status.ready and not status.in_fault
    names = gen3.names()
    single = next(i for i, c in enumerate(gen3.calls) if c.name == "SetServoingMode" and c.msg.servoing_mode == SINGLE)
    assert single < names.index("ApplyEmergencyStop") < names.index("ClearFaults")
    assert names[names.index("ClearFaults") + 1 :].count("GetArmState") >= 3


def test_recover_brings_back_an_arm_left_in_low_level_servoing(gen3, double):
    gen3.servoing_mode, gen3.arm_state = LOW, double.Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL  # a killed client
    with pytest.raises(KortexNotReadyError, match=r"valve robot recover --host 127\.0\.0\.1"):
        make("low_level").start()
    arm = make()
    arm.connect()
    try:
        report = arm.recover()
    finally:
        arm.close()
    assert report.before.servoing_mode == "LOW_LEVEL_SERVOING" and not report.before.ready
    assert report.after.servoing_mode == "SINGLE_LEVEL_SERVOING" and report.after.ready
    assert "ClearFaults" not in gen3.names()  # not in fault: nothing to clear
    with make("low_level") as again:
        ticks(gen3, "Refresh", 3)
        assert again.error is None


def test_recover_clears_the_faults_of_an_arm_left_in_fault(gen3):
    gen3.servoing_mode = LOW
    gen3.inject_fault(joint=1)
    gen3.settle_reads = 2
    arm = make()
    arm.connect()
    try:
        report = arm.recover()
    finally:
        arm.close()
    assert report.before.in_fault and report.after.ready
    assert report.steps[0] == "SetServoingMode(SINGLE_LEVEL_SERVOING)" and "ClearFaults()" in report.steps


@pytest.mark.parametrize("how", ["exception", "ctrl-c"])
def test_admittance_is_left_on_every_way_out(gen3, double, how):
    arm = make()
    arm.connect()
    try:
        with pytest.raises(_Boom if how == "exception" else KeyboardInterrupt), arm.admittance("cartesian"):
            assert gen3.admittance_mode == double.Base_pb2.CARTESIAN
            raise _Boom if how == "exception" else KeyboardInterrupt
        assert gen3.admittance_mode == double.Base_pb2.DISABLED
    finally:
        arm.close()
    modes = [c.msg.admittance_mode for c in gen3.calls_named("SetAdmittance")]
    assert modes == [double.Base_pb2.CARTESIAN, double.Base_pb2.DISABLED]


def test_a_failed_exit_from_admittance_is_told_and_close_tries_again(gen3, double):
    arm = make()
    arm.connect()
    try:
        gen3.fail_after("SetAdmittance", 1, TimeoutError())  # entering works, leaving times out
        with pytest.raises(KortexError, match="may still be in admittance mode") as info, arm.admittance():
            raise _Boom
        assert isinstance(info.value.__cause__, _Boom)
        assert gen3.admittance_mode == double.Base_pb2.CARTESIAN
    finally:
        arm.close()
    assert gen3.admittance_mode == double.Base_pb2.DISABLED


def test_close_leaves_admittance_when_the_block_never_ended(gen3, double):
    arm = make()
    arm.connect()
    block = arm.admittance("joint")
    block.__enter__()  # as if the process were torn down in the middle of the block
    assert gen3.admittance_mode == double.Base_pb2.JOINT
    arm.close()
    assert gen3.admittance_mode == double.Base_pb2.DISABLED
    names = gen3.names()
    assert names.index("SetAdmittance", names.index("SetAdmittance") + 1) < names.index("CloseSession")


def test_serial_number(gen3):
    arm = make()
    arm.connect()
    try:
        assert arm.serial_number() == gen3.serial
    finally:
        arm.close()


def _fake_wheel(tmp_path: Path, body: str, protobuf: str | None = None) -> Path:
    """A kortex_api whose import fails as the real one does (with a protobuf dist-info, if given)."""
    pkg = tmp_path / "kortex_api"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "RouterClient.py").write_text(body)
    if protobuf:
        info = tmp_path / f"protobuf-{protobuf}.dist-info"
        info.mkdir()
        (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: protobuf\nVersion: {protobuf}\n")
    return tmp_path


PROTOBUF4 = (
    "raise TypeError('Descriptors cannot be created directly.\\nIf this call came from a _pb2.py file, your "
    "generated code is out of date and must be regenerated with protoc >= 3.19.0.')\n"
)


@pytest.mark.parametrize(
    ("body", "protobuf", "first_line"),
    [
        (PROTOBUF4, "4.25.3", "`kortex_api` does not import with protobuf 4.25.3: its generated code needs "
                              "protobuf 3.x (Kinova's pin: protobuf==3.20.3) (TypeError: Descriptors cannot be "
                              "created directly.)"),
        ("import deprecated\n", None, "`kortex_api` is installed but its dependency `deprecated` is not (Kinova pins "
                                      "deprecated==1.2.7)."),
    ],
)  # fmt: skip
def test_install_problems_name_the_cause_and_kinovas_pins(tmp_path, body, protobuf, first_line):
    path = _fake_wheel(tmp_path, body, protobuf)
    code = (
        "import sys; sys.modules['deprecated'] = None\n"
        "from drivers.kortex import KortexApiMissingError, load_kortex_api\n"
        "try:\n    load_kortex_api()\nexcept KortexApiMissingError as exc:\n    print(exc)\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{path}{os.pathsep}{REPO}"}
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == first_line
    assert "pip install protobuf==3.20.3 deprecated==1.2.7" in done.stdout and "--no-deps" in done.stdout
