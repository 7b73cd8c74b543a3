"""The simulated Gen3 behind the kortex_api double (not part of the real API).

A test registers a `FakeGen3` for 127.0.0.1; the double's transports "connect" to it (any other address
or port gets a real socket, see TCPTransport) and its client stubs call `FakeGen3.rpc`. It keeps joint
positions in degrees (reported in [0, 360), as the arm does), integrates commanded joint speeds over host
time in single-level servoing, follows position frames in low-level servoing (a step larger than
`following_error_deg` trips a following-error fault, as on the arm), runs stored actions on a thread that
fires ACTION_PREPROCESS_START / _END, ACTION_START, then ACTION_END or ACTION_ABORT (or only
ACTION_PREPROCESS_ABORT) to the subscribers, faults on an injected fault or when a limited joint passes
its hardware limit, and records every call, in order, in `calls`. It validates what the driver sends
(all seven joint speeds, hardware speed limits, frame and command ids, flags) and answers a bad request
with a KServerException built as the wheel builds it (from a frame whose payload is the Error), with
Kinova's real codes (Errors_pb2): ERROR_DEVICE and a sub-code such as WRONG_SERVOING_MODE (75) or
ROBOT_IN_FAULT (22).

Where Kinova's documentation does not say what the arm does, the double makes a choice and says so here,
and docs/kortex.md lists it under what only a real arm can confirm:
- Base.Stop() in LOW_LEVEL_SERVOING is refused with ROBOT_NOT_MOVING (the base runs no motion of its own
  there; the sub-code is the one Kinova documents for a refused stop);
- an actuator drops a frame whose frame_id is not newer than the last one it took, and that memory
  survives a change of servoing mode within the session;
- after ClearFaults() the arm may go on reporting ARMSTATE_IN_FAULT for `settle_reads` state reads;
- SetAdmittance needs single-level servoing and an arm not in fault; `guided_q_deg` stands for the
  operator's hand while admittance is on.
"""

from __future__ import annotations

import copy
import dataclasses
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from . import BitMaskTools
from .autogen.messages import Base_pb2, BaseCyclic_pb2, Common_pb2, DeviceConfig_pb2, Errors_pb2, Frame_pb2, Session_pb2
from .Exceptions.KServerException import KServerException

LOOPBACK = "127.0.0.1"
TCP_PORT = 10000
UDP_PORT = 10001
N_JOINTS = 7
HOME_DEG = (0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0)
RETRACT_DEG = (0.0, 340.0, 180.0, 214.0, 0.0, 310.0, 90.0)
HW_SPEED_LIMIT_DEG_S = (80.0, 80.0, 80.0, 80.0, 70.0, 70.0, 70.0)
HW_POSITION_LIMIT_DEG = (None, 128.9, None, 147.8, None, 120.3, None)

E = Errors_pb2  # the sub-codes the double answers with: METHOD_FAILED, INVALID_PARAM, ROBOT_IN_FAULT, ...

_ROBOTS: dict[str, FakeGen3] = {}
_REGISTRY_LOCK = threading.Lock()


def register(robot: FakeGen3) -> FakeGen3:
    """Make `robot` answer at its host (loopback only: the double never reaches anything else)."""
    if robot.host != LOOPBACK:
        raise ValueError(f"the double only simulates arms at {LOOPBACK}, not {robot.host!r}")
    with _REGISTRY_LOCK:
        _ROBOTS[robot.host] = robot
    return robot


def unregister(host: str = LOOPBACK) -> None:
    with _REGISTRY_LOCK:
        robot = _ROBOTS.pop(host, None)
    if robot is not None:
        robot.shutdown()


def lookup(host: str, port: int) -> FakeGen3 | None:
    """The simulated arm serving host:port, or None (the transport then makes a real connection)."""
    with _REGISTRY_LOCK:
        robot = _ROBOTS.get(host)
    return robot if robot is not None and port in (robot.tcp_port, robot.udp_port) else None


def server_error(sub_code: int, text: str, code: int = Errors_pb2.ERROR_DEVICE) -> KServerException:
    """The KServerException the wheel raises for an error answer: built from the answer's frame."""
    error = Frame_pb2.Error(error_code=code, error_sub_code=sub_code, error_sub_string=text)
    frame = Frame_pb2.Frame()
    frame.header.frame_info = BitMaskTools.changeErrorSubCode(sub_code, BitMaskTools.changeErrorCode(code))
    frame.payload = error.SerializeToString()
    return KServerException(frame)


def wrap360(deg: float) -> float:
    """The arm's position convention: [0, 360)."""
    wrapped = deg % 360.0
    return 0.0 if wrapped >= 360.0 else wrapped


def _shortest_deg(a: float, b: float) -> float:
    """b - a on the circle, in [-180, 180)."""
    return (b - a + 180.0) % 360.0 - 180.0


@dataclass(frozen=True)
class Call:
    """One request as the arm saw it: a snapshot of the message, so later mutation cannot rewrite history."""

    name: str
    channel: str  # "tcp" or "udp"
    msg: Any
    t_ns: int
    timeout_ms: float | None = None
    error: str = ""  # what the arm answered with when it refused or failed the call
    thread: str = ""  # the name of the client thread that made the call


class FakeGen3:
    """A simulated Kinova Gen3 7-DoF arm. Test controls are the public attributes and methods below."""

    def __init__(
        self,
        *,
        host: str = LOOPBACK,
        username: str = "admin",
        password: str = "admin",
        q_deg: tuple[float, ...] = HOME_DEG,
    ) -> None:
        self.host = host
        self.tcp_port, self.udp_port = TCP_PORT, UDP_PORT
        self.serial = "PID_SIM_000000000001"
        self.username = username
        self.password = password
        self.lock = threading.RLock()
        self.changed = threading.Condition(self.lock)
        self.calls: list[Call] = []
        self.q_deg = [float(v) for v in q_deg]  # unwrapped truth; reported wrapped to [0, 360)
        self.qd_deg_s = [0.0] * N_JOINTS
        self.torque_nm = [0.5 * (j + 1) for j in range(N_JOINTS)]
        self.servoing_mode = Base_pb2.SINGLE_LEVEL_SERVOING
        self.arm_state = Common_pb2.ARMSTATE_SERVOING_READY
        self.base_fault_bank_a = 0
        self.base_fault_bank_b = 0
        self.actuator_fault_bank_a = [0] * N_JOINTS
        self.fault_clearable = True
        self.gripper_position = 0.0
        self.following_error_deg = 2.0  # largest per-frame position step before a following-error fault
        self.action_behavior = "end"  # "end", "abort", "preprocess_abort" or "hang" (until Stop)
        self.action_duration_s = 0.02
        self.actions = {"Home": (1001, HOME_DEG), "Retract": (1002, RETRACT_DEG), "Zero": (1003, (0.0,) * 7)}
        self.refresh_timeouts = 0  # the next n Refresh/RefreshFeedback calls time out
        self.fail_next: dict[str, BaseException] = {}  # name -> exception raised once by the next such call
        self.failing: dict[str, BaseException] = {}  # name -> exception raised by every such call until removed
        self._fail_after: dict[str, list] = {}  # name -> [calls to let through, exception]: see fail_after()
        self.gates: dict[str, threading.Event] = {}  # name -> the next such call waits for the event (stuck)
        self.arrived: list[str] = []  # calls that reached a gate
        self.settle_reads = 0  # after ClearFaults, this many state reads still report ARMSTATE_IN_FAULT
        self._settling = 0
        self.admittance_mode = Base_pb2.DISABLED
        self.guided_q_deg: tuple[float, ...] | None = None  # where the operator's hand takes the arm in admittance
        self.session_managers: list[Any] = []
        self.rejected_frames: list[str] = []
        self.sessions: dict[str, bool] = {}
        self.connections: dict[str, int] = {}
        self._subscribers: dict[int, Callable[[Any], None]] = {}
        self._next_handle = 1
        self._last_frame_id: int | None = None
        self._t = time.monotonic()
        self._action_cancel: threading.Event | None = None
        self._threads: list[threading.Thread] = []

    # ---- test controls -------------------------------------------------------------------------------

    def inject_fault(self, *, joint: int | None = None, bank_a: int = 0x1) -> None:
        """Put the arm in fault: a base fault, or an actuator fault on `joint` (0..6)."""
        with self.lock:
            self._fault_locked(joint, bank_a)

    def names(self) -> list[str]:
        with self.lock:
            return [c.name for c in self.calls]

    def calls_named(self, name: str) -> list[Call]:
        with self.lock:
            return [c for c in self.calls if c.name == name]

    def wait_for(self, name: str, *, count: int = 1, timeout: float = 2.0) -> bool:
        """Block until `count` calls named `name` were recorded, or the timeout; no sleeping in tests."""
        with self.changed:
            return self.changed.wait_for(lambda: sum(c.name == name for c in self.calls) >= count, timeout)

    def fail_after(self, name: str, calls: int, exc: BaseException) -> None:
        """Let `calls` more calls named `name` through, then make the next one raise `exc`."""
        with self.lock:
            self._fail_after[name] = [calls, exc]

    def wait_arrived(self, name: str, *, timeout: float = 2.0) -> bool:
        """Block until a call named `name` waits at its gate (`gates`)."""
        with self.changed:
            return self.changed.wait_for(lambda: name in self.arrived, timeout)

    def expire_sessions(self) -> None:
        """What the wheel's session thread does after session_inactivity_timeout with nothing received."""
        with self.lock:
            managers = list(self.session_managers)
        for manager in managers:
            manager.m_connectionTimeoutCallback()

    def reported_positions_deg(self) -> list[float]:
        with self.lock:
            return [wrap360(q) for q in self.q_deg]

    def shutdown(self) -> None:
        """Abort a running action and join the double's threads."""
        with self.lock:
            if self._action_cancel is not None:
                self._action_cancel.set()
            threads, self._threads = self._threads, []
        for t in threads:
            t.join(timeout=5.0)

    # ---- transport and session --------------------------------------------------------------------------

    def on_connect(self, channel: str, port: int) -> None:
        expected = TCP_PORT if channel == "tcp" else UDP_PORT
        with self.changed:
            self._record("connect", channel, (self.host, port))
            if port != expected:
                raise ConnectionRefusedError(f"{channel} to port {port}: the Gen3 serves {channel} on {expected}")
            self.connections[channel] = port

    def on_disconnect(self, channel: str) -> None:
        with self.changed:
            self._record("disconnect", channel, None)
            self.connections.pop(channel, None)
            self.sessions.pop(channel, None)
            self.session_managers = [m for m in self.session_managers if m.router.transport.channel != channel]

    # ---- the RPC entry point -------------------------------------------------------------------------

    def rpc(self, channel: str, port: int, name: str, msg: Any, device_id: Any, options: Any) -> Any:
        if not isinstance(device_id, int) or device_id != 0:
            raise TypeError(f"{name}: deviceId must be the int 0 for the base, got {device_id!r}")
        if not hasattr(options, "timeout_ms"):
            raise TypeError(f"{name}: options must be a RouterClientSendOptions, got {options!r}")
        handler = getattr(self, f"_do_{name}", None)
        if handler is None:
            raise NotImplementedError(f"kortex_api double: {name} is not simulated")
        with self.lock:
            gate = self.gates.pop(name, None)
        if gate is not None:  # a call stuck on its way (outside the lock: the arm answers other calls)
            with self.changed:
                self.arrived.append(name)
                self.changed.notify_all()
            gate.wait()
        callbacks: list[tuple[Callable[[Any], None], Any]] = []
        with self.changed:
            self._advance_locked()
            self._record(name, channel, msg, options.timeout_ms)
            index = len(self.calls) - 1
            try:
                result = self._answer_locked(name, channel, msg, handler, callbacks)
            except BaseException as exc:
                self.calls[index] = dataclasses.replace(self.calls[index], error=f"{type(exc).__name__}: {exc}")
                raise
        for callback, notification in callbacks:  # outside the lock, like the API's receive thread
            callback(notification)
        return result

    def _answer_locked(self, name: str, channel: str, msg: Any, handler: Any, callbacks: list) -> Any:
        if name != "CreateSession" and not self.sessions.get(channel):
            raise server_error(E.INVALID_SESSION, f"{name}: no session on {channel}")
        if name in ("Refresh", "RefreshFeedback") and self.refresh_timeouts > 0:
            self.refresh_timeouts -= 1
            raise TimeoutError  # the wheel's future.result(timeout) raises it without a message
        failure = self.fail_next.pop(name, None) or self.failing.get(name)
        later = self._fail_after.get(name)
        if failure is None and later is not None:
            if later[0] == 0:
                failure = self._fail_after.pop(name)[1]
            later[0] -= 1
        if failure is not None:
            raise failure
        return handler(channel, msg, callbacks)

    # ---- handlers (called with the lock held) ------------------------------------------------------

    def _do_CreateSession(self, channel: str, info: Any, _cb: list) -> None:
        self._expect(info, Session_pb2.CreateSessionInfo, "CreateSession")
        if info.username != self.username:
            raise server_error(E.USER_NOT_FOUND, "Session creation failed: unknown user")
        if info.password != self.password:
            raise server_error(E.INVALID_PASSWORD, "Session creation failed: wrong password")
        if not info.session_inactivity_timeout or not info.connection_inactivity_timeout:
            raise server_error(E.INVALID_PARAM, "session timeouts must be set")
        self.sessions[channel] = True
        if channel == "udp":
            self._last_frame_id = None  # a new session: the actuators take any first frame

    def _do_CloseSession(self, channel: str, _msg: Any, _cb: list) -> None:
        self.sessions[channel] = False

    def _do_KeepAlive(self, channel: str, _msg: Any, _cb: list) -> None:
        pass

    def _do_GetArmState(self, channel: str, _msg: Any, _cb: list) -> Any:
        return Base_pb2.ArmStateInformation(active_state=self._reported_state_locked())

    def _do_GetActuatorCount(self, channel: str, _msg: Any, _cb: list) -> Any:
        return Base_pb2.ActuatorInformation(count=N_JOINTS)

    def _do_GetServoingMode(self, channel: str, _msg: Any, _cb: list) -> Any:
        return Base_pb2.ServoingModeInformation(servoing_mode=self.servoing_mode)

    def _do_SetServoingMode(self, channel: str, info: Any, cb: list) -> None:
        self._expect(info, Base_pb2.ServoingModeInformation, "SetServoingMode")
        mode = info.servoing_mode
        if mode not in (Base_pb2.SINGLE_LEVEL_SERVOING, Base_pb2.LOW_LEVEL_SERVOING):
            raise server_error(E.INVALID_PARAM, f"servoing mode {mode} not supported")
        self._abort_action_locked(cb)
        self.servoing_mode = mode
        self.qd_deg_s = [0.0] * N_JOINTS
        if mode == Base_pb2.LOW_LEVEL_SERVOING:
            self.admittance_mode = Base_pb2.DISABLED
        if self.arm_state != Common_pb2.ARMSTATE_IN_FAULT:
            low = mode == Base_pb2.LOW_LEVEL_SERVOING
            self.arm_state = Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL if low else Common_pb2.ARMSTATE_SERVOING_READY

    def _do_SendJointSpeedsCommand(self, channel: str, speeds: Any, _cb: list) -> None:
        self._expect(speeds, Base_pb2.JointSpeeds, "SendJointSpeedsCommand")
        self._require_single_level_ready("SendJointSpeedsCommand")
        ids = sorted(s.joint_identifier for s in speeds.joint_speeds)
        if ids != list(range(N_JOINTS)):
            raise server_error(E.INVALID_PARAM, f"joint identifiers {ids}: send all seven, 0..6")
        new = [0.0] * N_JOINTS
        for s in speeds.joint_speeds:
            if abs(s.value) > HW_SPEED_LIMIT_DEG_S[s.joint_identifier]:
                raise server_error(E.INVALID_PARAM, f"joint {s.joint_identifier}: {s.value} deg/s")
            new[s.joint_identifier] = s.value
        self.qd_deg_s = new

    def _do_SendGripperCommand(self, channel: str, command: Any, _cb: list) -> None:
        self._expect(command, Base_pb2.GripperCommand, "SendGripperCommand")
        self._require_single_level_ready("SendGripperCommand")
        fingers = list(command.gripper.finger)
        if command.mode != Base_pb2.GRIPPER_POSITION or len(fingers) != 1 or fingers[0].finger_identifier != 1:
            raise server_error(E.INVALID_PARAM, "expected one finger (id 1) in GRIPPER_POSITION")
        if not 0.0 <= fingers[0].value <= 1.0:
            raise server_error(E.INVALID_PARAM, f"gripper position {fingers[0].value}")
        self.gripper_position = fingers[0].value

    def _do_Stop(self, channel: str, _msg: Any, cb: list) -> None:
        if self.servoing_mode == Base_pb2.LOW_LEVEL_SERVOING:  # the double's choice: see the module docstring
            raise server_error(E.ROBOT_NOT_MOVING, "Stop: no base motion in low-level servoing")
        self.qd_deg_s = [0.0] * N_JOINTS
        self._abort_action_locked(cb)

    def _do_ApplyEmergencyStop(self, channel: str, _msg: Any, cb: list) -> None:
        self.qd_deg_s = [0.0] * N_JOINTS
        self._abort_action_locked(cb)
        self._fault_locked(None, 0x2)

    def _do_ClearFaults(self, channel: str, _msg: Any, _cb: list) -> None:
        if not self.fault_clearable:
            raise server_error(E.METHOD_FAILED, "fault cannot be cleared")
        self.base_fault_bank_a = self.base_fault_bank_b = 0
        self.actuator_fault_bank_a = [0] * N_JOINTS
        self.servoing_mode = Base_pb2.SINGLE_LEVEL_SERVOING
        self._settling = self.settle_reads
        if not self._settling:
            self.arm_state = Common_pb2.ARMSTATE_SERVOING_READY

    def _do_SetAdmittance(self, channel: str, admittance: Any, _cb: list) -> None:
        self._expect(admittance, Base_pb2.Admittance, "SetAdmittance")
        mode = admittance.admittance_mode
        if mode not in (Base_pb2.CARTESIAN, Base_pb2.JOINT, Base_pb2.NULL_SPACE, Base_pb2.DISABLED):
            raise server_error(E.INVALID_PARAM, "Invalid Control Mode")
        self._require_single_level_ready("SetAdmittance")
        self.admittance_mode = mode
        if mode != Base_pb2.DISABLED and self.guided_q_deg is not None:
            self.q_deg = [float(v) for v in self.guided_q_deg]  # the operator guides the arm there

    def _do_GetSerialNumber(self, channel: str, _msg: Any, _cb: list) -> Any:
        return DeviceConfig_pb2.SerialNumber(serial_number=self.serial)

    def _do_ReadAllActions(self, channel: str, request: Any, _cb: list) -> Any:
        self._expect(request, Base_pb2.RequestedActionType, "ReadAllActions")
        out = Base_pb2.ActionList()
        if request.action_type == Base_pb2.REACH_JOINT_ANGLES:
            for name, (ident, _q) in self.actions.items():
                action = out.action_list.add(name=name)
                action.handle.identifier = ident
                action.handle.action_type = Base_pb2.REACH_JOINT_ANGLES
        return out

    def _do_ExecuteActionFromReference(self, channel: str, handle: Any, cb: list) -> None:
        self._expect(handle, Base_pb2.ActionHandle, "ExecuteActionFromReference")
        for ident, q in self.actions.values():
            if ident == handle.identifier:
                self._start_action_locked(q, handle, cb)
                return
        raise server_error(E.INVALID_PARAM, f"no action with handle {handle.identifier}")

    def _do_ExecuteAction(self, channel: str, action: Any, cb: list) -> None:
        self._expect(action, Base_pb2.Action, "ExecuteAction")
        angles = list(action.reach_joint_angles.joint_angles.joint_angles)
        if sorted(a.joint_identifier for a in angles) != list(range(N_JOINTS)):
            raise server_error(E.INVALID_PARAM, "reach_joint_angles needs all seven joints")
        target = [0.0] * N_JOINTS
        for a in angles:
            target[a.joint_identifier] = a.value
        self._start_action_locked(tuple(target), action.handle, cb)

    def _do_OnNotificationActionTopic(self, channel: str, args: Any, _cb: list) -> Any:
        callback, options = args
        self._expect(options, Common_pb2.NotificationOptions, "OnNotificationActionTopic")
        handle = Common_pb2.NotificationHandle(identifier=self._next_handle)
        self._subscribers[self._next_handle] = callback
        self._next_handle += 1
        return handle

    def _do_Unsubscribe(self, channel: str, handle: Any, _cb: list) -> None:
        self._expect(handle, Common_pb2.NotificationHandle, "Unsubscribe")
        self._subscribers.pop(handle.identifier, None)

    def _do_RefreshFeedback(self, channel: str, _msg: Any, _cb: list) -> Any:
        return self._feedback_locked()

    def _do_Refresh(self, channel: str, command: Any, _cb: list) -> Any:
        self._expect(command, BaseCyclic_pb2.Command, "Refresh")
        if self.servoing_mode != Base_pb2.LOW_LEVEL_SERVOING:
            raise server_error(E.WRONG_SERVOING_MODE, "Refresh needs LOW_LEVEL_SERVOING")
        problem = self._frame_problem(command)
        if problem:
            self.rejected_frames.append(problem)
            return self._feedback_locked()
        if self.arm_state != Common_pb2.ARMSTATE_IN_FAULT:
            self._follow_locked(command)
        self._last_frame_id = command.frame_id
        return self._feedback_locked()

    # ---- simulation ---------------------------------------------------------------------------------

    def _record(self, name: str, channel: str, msg: Any, timeout_ms: float | None = None) -> None:
        snapshot = copy.deepcopy(msg[1] if name == "OnNotificationActionTopic" else msg)  # not the callback
        self.calls.append(Call(name, channel, snapshot, time.monotonic_ns(), timeout_ms,
                               thread=threading.current_thread().name))  # fmt: skip
        self.changed.notify_all()

    @staticmethod
    def _expect(msg: Any, cls: type, name: str) -> None:
        if not isinstance(msg, cls):
            raise TypeError(f"{name} expects {cls.__name__}, got {type(msg).__name__}")

    def _require_single_level_ready(self, name: str) -> None:
        if self.arm_state == Common_pb2.ARMSTATE_IN_FAULT:
            raise server_error(E.ROBOT_IN_FAULT, f"{name}: the arm is in fault")
        if self.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
            raise server_error(E.WRONG_SERVOING_MODE, f"{name} needs SINGLE_LEVEL_SERVOING")

    def _reported_state_locked(self) -> int:
        """The arm state as a state read sees it (counts the reads while the base settles after ClearFaults)."""
        if self._settling > 0:
            self._settling -= 1
            if self._settling == 0:
                self.arm_state = Common_pb2.ARMSTATE_SERVOING_READY
            return Common_pb2.ARMSTATE_IN_FAULT
        return self.arm_state

    def _fault_locked(self, joint: int | None, bank_a: int) -> None:
        self.qd_deg_s = [0.0] * N_JOINTS
        self.admittance_mode = Base_pb2.DISABLED
        self._settling = 0
        self.arm_state = Common_pb2.ARMSTATE_IN_FAULT
        self.base_fault_bank_a |= bank_a
        if joint is not None:
            self.actuator_fault_bank_a[joint] |= bank_a
        if self._action_cancel is not None:
            self._action_cancel.set()

    def _advance_locked(self) -> None:
        now = time.monotonic()
        dt, self._t = now - self._t, now
        if self.arm_state == Common_pb2.ARMSTATE_IN_FAULT or self.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
            return
        for j in range(N_JOINTS):
            self.q_deg[j] += self.qd_deg_s[j] * dt
        self._check_hw_limits_locked()

    def _check_hw_limits_locked(self) -> None:
        for j, limit in enumerate(HW_POSITION_LIMIT_DEG):
            if limit is not None and abs(_shortest_deg(0.0, self.q_deg[j])) > limit:
                self._fault_locked(j, 0x4)  # the arm's own joint-limit protection

    def _frame_problem(self, command: Any) -> str:
        actuators = list(command.actuators)
        if len(actuators) != N_JOINTS:
            return f"frame {command.frame_id}: {len(actuators)} actuator commands, expected {N_JOINTS}"
        if command.frame_id > 0xFFFF:
            return f"frame_id {command.frame_id} is not mod 65536"
        if any(a.command_id != command.frame_id for a in actuators):
            return f"frame {command.frame_id}: command_id differs from frame_id"
        if any(a.flags != 1 for a in actuators):
            return f"frame {command.frame_id}: flags must be 1 (servo enable)"
        last = self._last_frame_id
        if last is not None and not 0 < (command.frame_id - last) % 0x10000 < 0x8000:
            return f"frame {command.frame_id} after {last}: not newer, dropped as out of time"
        return ""

    def _follow_locked(self, command: Any) -> None:
        for j, a in enumerate(command.actuators):
            step = _shortest_deg(wrap360(self.q_deg[j]), a.position)
            if abs(step) > self.following_error_deg:
                self._fault_locked(j, 0x8)  # following error: the step was too large
                return
        for j, a in enumerate(command.actuators):
            step = _shortest_deg(wrap360(self.q_deg[j]), a.position)
            self.q_deg[j] += step
            self.qd_deg_s[j] = step * 1000.0  # at the nominal 1 kHz
        self._check_hw_limits_locked()

    def _feedback_locked(self) -> Any:
        fb = BaseCyclic_pb2.Feedback()
        fb.frame_id = self._last_frame_id or 0
        base = fb.base
        base.active_state = self._reported_state_locked()
        base.fault_bank_a = self.base_fault_bank_a
        base.fault_bank_b = self.base_fault_bank_b
        base.tool_pose_x, base.tool_pose_y, base.tool_pose_z = 0.4566, 0.0010, 0.4338
        base.tool_pose_theta_x, base.tool_pose_theta_y, base.tool_pose_theta_z = 90.0, 0.0, 90.0
        in_fault = self.arm_state == Common_pb2.ARMSTATE_IN_FAULT
        for j in range(N_JOINTS):
            a = fb.actuators.add()
            a.position = wrap360(self.q_deg[j])
            if a.position >= 360.0:  # float32 rounding of 359.99999...
                a.position = 0.0
            a.velocity = 0.0 if in_fault else self.qd_deg_s[j]
            a.torque = self.torque_nm[j]
            a.fault_bank_a = self.actuator_fault_bank_a[j]
            a.command_id = self._last_frame_id or 0
        return fb

    def _notify_locked(self, event: int, handle: Any, cb: list, abort_details: int = 0) -> None:
        note = Base_pb2.ActionNotification(action_event=event, abort_details=abort_details)
        if handle is not None:
            note.handle.CopyFrom(handle)
        cb.extend((callback, note) for callback in list(self._subscribers.values()))

    def _abort_action_locked(self, cb: list) -> None:
        # The action thread fires ACTION_ABORT itself.
        if self._action_cancel is not None and not self._action_cancel.is_set():
            self._action_cancel.set()

    def _start_action_locked(self, target_deg: tuple[float, ...], handle: Any, cb: list) -> None:
        if self.arm_state == Common_pb2.ARMSTATE_IN_FAULT:
            raise server_error(E.ROBOT_IN_FAULT, "cannot execute an action in fault")
        if self.servoing_mode != Base_pb2.SINGLE_LEVEL_SERVOING:
            raise server_error(E.WRONG_SERVOING_MODE, "actions need SINGLE_LEVEL_SERVOING")
        self._abort_action_locked(cb)
        cancel = threading.Event()
        self._action_cancel = cancel
        self.qd_deg_s = [0.0] * N_JOINTS
        handle_copy = copy.deepcopy(handle)
        thread = threading.Thread(
            target=self._run_action, args=(target_deg, handle_copy, cancel), name="fake-gen3-action", daemon=True
        )
        self._threads.append(thread)
        thread.start()

    def _run_action(self, target_deg: tuple[float, ...], handle: Any, cancel: threading.Event) -> None:
        self._fire(Base_pb2.ACTION_PREPROCESS_START, handle)
        if self.action_behavior == "preprocess_abort":  # e.g. the planner found no way there: no ACTION_ABORT
            with self.lock:
                if self._action_cancel is cancel:
                    self._action_cancel = None
            self._fire(Base_pb2.ACTION_PREPROCESS_ABORT, handle, E.CONTROL_JOINT_POSITION_LIMIT)
            return
        self._fire(Base_pb2.ACTION_PREPROCESS_END, handle)
        self._fire(Base_pb2.ACTION_START, handle)
        aborted = cancel.wait(self.action_duration_s)
        if self.action_behavior == "hang" and not aborted:
            cancel.wait()  # until Stop(), a fault or shutdown()
            aborted = True
        if aborted or self.action_behavior == "abort":
            self._fire(Base_pb2.ACTION_ABORT, handle)
            return
        with self.lock:
            if self._action_cancel is not cancel:
                return
            for j in range(N_JOINTS):
                self.q_deg[j] += _shortest_deg(wrap360(self.q_deg[j]), wrap360(target_deg[j]))
            self._action_cancel = None
        self._fire(Base_pb2.ACTION_END, handle)

    def _fire(self, event: int, handle: Any, abort_details: int = 0) -> None:
        callbacks: list = []
        with self.lock:
            self._notify_locked(event, handle, callbacks, abort_details)
        for callback, note in callbacks:
            callback(note)
