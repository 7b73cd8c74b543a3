"""`KortexArm`: the Gen3 behind the project's `Arm` protocol, its lifecycle and the calls to the arm.

The streams (high_level.py, low_level.py) and the lab actions (actions.py) work through the few helpers here:
`_base` / `_rpc` (one call, with the Base lock and the driver's errors), `_refresh_feedback` / `_refresh`
(BaseCyclic on the UDP link), `_snapshot` (the newest command and the latched error), `_latch`.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers.base import N_JOINTS, JointState
from drivers.kortex.actions import LabActions
from drivers.kortex.api import dist_version, load_kortex_api
from drivers.kortex.config import MODE_FOR_COMMAND, MODES, KortexConfig, KortexCredentials, Mode
from drivers.kortex.convert import (
    _as_joint_vector,
    _FeedbackConverter,
    check_position_limits,
    check_position_step,
    check_speed_caps,
    check_velocity_heading,
    fault_summary,
)
from drivers.kortex.errors import (
    ROBOT_NOT_MOVING,
    KortexError,
    KortexFaultError,
    KortexLimitError,
    KortexLinkError,
    KortexNotReadyError,
    KortexRpcError,
    KortexWatchdogError,
    enum_name,
    rpc_error,
)
from drivers.kortex.exits import _EXIT_GUARD, _deferred_signals
from drivers.kortex.high_level import HighLevelStream
from drivers.kortex.link import Link, split_address
from drivers.kortex.low_level import LowLevelStream

log = logging.getLogger("drivers.kortex")


@dataclass(frozen=True, slots=True)
class KortexStatus:
    """What `valve robot check` shows."""

    active_state: str  # e.g. "ARMSTATE_SERVOING_READY"
    servoing_mode: str  # e.g. "SINGLE_LEVEL_SERVOING"
    in_fault: bool
    ready: bool
    faults: str  # "" when none
    base_fault_banks: tuple[int, int]
    actuator_fault_banks: tuple[tuple[int, int], ...]
    joint_state: JointState
    # The tool pose the arm reports (base.tool_pose_*): x y z in m, θx θy θz in degrees, extrinsic X-Y-Z.
    tool_pose_m_deg: tuple[float, float, float, float, float, float] | None = None


@dataclass
class _Command:
    """The control loop's newest command (guarded by KortexArm._state_lock)."""

    kind: str | None = None  # "velocity" (rad/s) or "position" (rad)
    value: np.ndarray | None = None
    seq: int = 0
    t_s: float = 0.0  # monotonic
    interval_s: float = 0.0  # between the last two position commands, for interpolation
    armed: bool = False  # the watchdog watches only while a command stands

    def driving(self, setpoint: np.ndarray | None) -> bool:
        if not self.armed or self.value is None:
            return False
        if self.kind == "velocity":
            return bool(np.any(self.value != 0.0))
        return setpoint is None or bool(np.any(np.abs(self.value - setpoint) > 1e-9))


class KortexArm(LabActions):
    """The Gen3 behind the `Arm` protocol. Use as a context manager: `with KortexArm(host) as arm: ...`.

    `host` is the arm's address, or address:port for a forwarded TCP port. `connect()` opens the links
    (status, faults, moves); `start()` checks the arm is ready and starts the command mode; `close()` stops
    the arm and tears everything down. All three are idempotent.
    """

    n_joints: int = N_JOINTS

    def __init__(
        self,
        host: str,
        *,
        mode: str = "high_level",
        config: KortexConfig | None = None,
        credentials: KortexCredentials | None = None,
    ) -> None:
        if not isinstance(host, str) or not host.strip():
            raise ValueError(f"KortexArm: host must be an address, got {host!r}")
        resolved = MODE_FOR_COMMAND.get(mode, mode)
        if resolved not in MODES:
            raise ValueError(f"KortexArm: mode must be one of {MODES} (or {tuple(MODE_FOR_COMMAND)}), got {mode!r}")
        self.host = host.strip()
        self.config = config if config is not None else KortexConfig()
        self._address, self._tcp_port = split_address(self.host, self.config.tcp_port)
        self.mode: Mode = resolved  # type: ignore[assignment]
        self._api = load_kortex_api()
        self._credentials = credentials if credentials is not None else KortexCredentials.resolve()
        self._caps = np.array(self.config.speed_caps_rad_s)
        self._lo, self._hi = self.config.soft_limits_rad()
        self._convert = _FeedbackConverter()
        self._link: Link | None = None
        self._op_lock = threading.RLock()  # lifecycle and moves
        self._tcp_lock = threading.RLock()  # one Base call at a time
        self._udp_lock = threading.Lock()  # one BaseCyclic call at a time
        self._state_lock = threading.Lock()  # command, error, latest feedback
        self._cmd = _Command()
        self._error: KortexError | None = None
        self._watchdog = threading.Event()
        self._fb: Any = None
        self._fb_t_ns = 0
        self._last_q: np.ndarray | None = None
        self._connected = False
        self._started = False
        self._closed = False
        self._commanded = False  # sent anything that moves the arm or changes its mode: close() must stop it
        self._admittance_on = False
        self._session_expired: str = ""  # set by kortex_api's connection-timeout callback
        self._stops = 0  # counts stop() calls: a speed command in flight during one is followed by a halt
        self._hl = HighLevelStream(self)
        self._ll = LowLevelStream(self)

    # ---- lifecycle -----------------------------------------------------------------------------------

    def connect(self) -> None:
        """Open the TCP and UDP sessions. Nothing moves; commands need start()."""
        with self._op_lock:
            self._require_open()
            if self._connected:
                return
            link = Link(self._api, self._address, self._tcp_port, self._credentials, self.config,
                        self._on_connection_timeout)  # fmt: skip
            self._link = link
            _EXIT_GUARD.watch(self)
            log.info("connecting to the Gen3 at %s (TCP %d, UDP %d)", self._address, link.tcp_port, link.udp_port)
            try:
                link.open()
                self._connected = True
                self._check_actuator_count()
            except BaseException:
                self.close()
                raise

    def start(self) -> None:
        """Refuse unless the arm is ready and not in fault, then start the command mode."""
        with self._op_lock:
            self._require_open()
            if self._started:
                return
            try:
                self.connect()
                self._check_ready("refusing to start")
                self._commanded = True
                self._base("SetServoingMode", self._single_msg())
                self._stop_base()
                self._start_stream()
                self._started = True
                log.info("Gen3 at %s started in %s mode", self.host, self.mode)
            except BaseException:
                self.close()
                raise

    def close(self) -> None:
        """Stop, back to single-level servoing, close both sessions, disconnect. Safe to call again."""
        with self._op_lock:
            if self._closed:
                return
            self._closed = True
            with _deferred_signals():
                self._teardown()
            _EXIT_GUARD.forget(self)  # after the deferral restored the handlers it replaced

    def _teardown(self) -> None:
        # The low-level stream ends by handing the arm to the base, which sends Stop() itself.
        handed_over = self.mode == "low_level" and self._ll.alive
        steps: list[tuple[str, Callable[[], Any]]] = [("stopping the command stream", self._stop_stream)]
        # A read-only session (status) leaves the arm alone: it may be another client's arm right now.
        if self._connected and self._commanded:
            if self.mode == "high_level" and self._started:
                zero = self._speeds_msg(None)
                steps.append(("zero joint speeds", lambda: self._base("SendJointSpeedsCommand", zero, critical=True)))
            if self._admittance_on:
                steps.append(("leaving admittance mode", self._leave_admittance_or_raise))
            if not handed_over:
                steps.append(("Stop()", lambda: self._stop_base(critical=True)))
            steps.append(
                ("SetServoingMode(SINGLE_LEVEL_SERVOING)",
                 lambda: self._base("SetServoingMode", self._single_msg(), critical=True))
            )  # fmt: skip
        for what, step in steps:
            try:
                step()
            except Exception as exc:
                log.error("closing the Gen3 at %s: %s failed: %s", self.host, what, exc)
        if self._link is not None:
            for exc in self._link.close():
                log.warning("closing the Gen3 sessions at %s: %s", self.host, exc)
        self._connected = False
        log.info("Gen3 at %s closed", self.host)

    def _leave_admittance_or_raise(self) -> None:
        errors = self._leave_admittance()
        if errors:
            raise errors[0]

    def __enter__(self) -> KortexArm:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "started" if self._started else "connected" if self._connected else "idle"
        return f"KortexArm(host={self.host!r}, mode={self.mode!r}, {state})"

    def describe(self) -> dict[str, Any]:
        """Driver facts for the log's metadata (JSON-safe, no credentials)."""
        cfg = self.config
        stream = self._ll if self.mode == "low_level" else self._hl
        return {
            "driver": "kortex",
            "host": self.host,
            "mode": self.mode,
            "tcp_port": self._tcp_port,
            "udp_port": cfg.udp_port,
            "kortex_api_version": dist_version("kortex_api"),
            "speed_caps_rad_s": list(cfg.speed_caps_rad_s),
            "position_limits_rad": [None if v is None else [-v, v] for v in cfg.position_limits_rad],
            "position_margin_rad": cfg.position_margin_rad,
            "watchdog_s": cfg.watchdog_s,
            "command_rate_hz": cfg.command_rate_hz,
            "cyclic_rate_hz": cfg.cyclic_rate_hz,
            "connect_timeout_s": cfg.connect_timeout_s,
            "session_inactivity_timeout_ms": cfg.session_inactivity_timeout_ms,
            "connection_inactivity_timeout_ms": cfg.connection_inactivity_timeout_ms,
            "rt_priority": cfg.rt_priority,
            "stream_rt_granted": stream.rt_granted,
        }

    # ---- the Arm protocol ------------------------------------------------------------------------------

    def read_state(self) -> JointState:
        """Measured joint state, SI, stamped on the host when the feedback arrived."""
        self._require_connected()
        fb, t_ns = self._feedback()
        return self._to_state(fb, t_ns)

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None:
        """Joint speeds in rad/s (all seven). Raises before sending past a cap or toward a limit."""
        qd = _as_joint_vector(qd_rad_s, "qd_rad_s")
        self._require_streaming()
        check_speed_caps(qd, self._caps)
        q_ref = self._ll.setpoint_rad if self.mode == "low_level" else self._last_q
        if q_ref is not None:
            horizon = self.config.watchdog_s + 2.0 / self._rate_hz()
            check_velocity_heading(q_ref, qd, horizon, self._lo, self._hi)
        self._set_command("velocity", qd)

    def send_joint_positions(self, q_rad: np.ndarray) -> None:
        """Joint position targets in rad (low-level mode), interpolated by the 1 kHz thread."""
        q = _as_joint_vector(q_rad, "q_rad")
        if self.mode != "low_level":
            raise KortexError("send_joint_positions streams low-level setpoints: use KortexArm(..., mode='low_level')")
        self._require_streaming()
        check_position_limits(q, self._lo, self._hi)
        with self._state_lock:
            ref = self._cmd.value if self._cmd.kind == "position" and self._cmd.armed else None
        ref = self._ll.setpoint_rad if ref is None else ref
        if ref is not None:
            check_position_step(q, ref, self._caps, self.config.watchdog_s)
        self._set_command("position", q)

    def set_gripper(self, closed_fraction: float) -> None:
        """0 = fully open, 1 = fully closed (GripperCommand in GRIPPER_POSITION)."""
        value = float(closed_fraction)
        if not (math.isfinite(value) and 0.0 <= value <= 1.0):
            raise KortexLimitError(f"gripper closed_fraction {closed_fraction!r} is not in [0, 1]; nothing was sent")
        self._require_connected()
        base_pb2 = self._api.Base_pb2
        command = base_pb2.GripperCommand()
        command.mode = base_pb2.GRIPPER_POSITION
        finger = command.gripper.finger.add()
        finger.finger_identifier = 1
        finger.value = value
        with self._single_level_section():
            self._base("SendGripperCommand", command)

    def open_gripper(self) -> None:
        self.set_gripper(0.0)

    def close_gripper(self) -> None:
        self.set_gripper(1.0)

    def stop(self) -> None:
        """Stop now: drop the command, then zero speeds and Stop() (high level) or hold (low level).

        Any time, any number of times. In low-level servoing the 1 kHz stream holds the setpoint from its
        next frame, which is the stop (Base.Stop() has no base motion to stop there); with no stream, Stop()
        goes to the base, and a refusal because nothing moves (ROBOT_NOT_MOVING) is a stopped arm."""
        if not self._connected or self._closed:
            return
        self._commanded = True
        with self._state_lock:
            self._cmd = _Command(seq=self._cmd.seq + 1)
            self._stops += 1
        if self.mode == "high_level":
            errors = self._hl.halt()
        elif self._ll.alive and not self._ll.leaving:
            return
        else:
            errors = self._try(lambda: self._stop_base(critical=True))
        if errors:
            raise KortexError(f"stopping the Gen3 at {self.host} failed: {errors[0]}") from errors[0]

    # ---- operations beyond the protocol --------------------------------------------------------------

    @property
    def watchdog_tripped(self) -> threading.Event:
        """Set when the watchdog stopped the arm; cleared by rearm()."""
        return self._watchdog

    @property
    def error(self) -> KortexError | None:
        """The latched safety trip or fault, if any."""
        return self._error

    def rearm(self) -> None:
        """Clear a host-side trip (watchdog, limit) once its cause is understood. Faults need clear_faults()."""
        with self._op_lock:
            with self._state_lock:
                err = self._error
                if err is not None and not isinstance(err, KortexWatchdogError | KortexLimitError):
                    raise type(err)(f"cannot rearm: {err}")
                self._error = None
                self._watchdog.clear()
            self._resume_stream()

    def status(self) -> KortexStatus:
        """Arm state, servoing mode, fault banks, the joint state and the reported tool pose."""
        self._require_connected()
        base_pb2, common_pb2 = self._api.Base_pb2, self._api.Common_pb2
        active = self._base("GetArmState").active_state
        servoing = self._base("GetServoingMode").servoing_mode
        fb, t_ns = self._feedback()
        faults = fault_summary(fb, common_pb2.ARMSTATE_IN_FAULT)
        return KortexStatus(
            active_state=enum_name(common_pb2.ArmState, active),
            servoing_mode=enum_name(base_pb2.ServoingMode, servoing),
            in_fault=bool(faults) or active == common_pb2.ARMSTATE_IN_FAULT,
            ready=active == common_pb2.ARMSTATE_SERVOING_READY and not faults,
            faults=faults,
            base_fault_banks=(fb.base.fault_bank_a, fb.base.fault_bank_b),
            actuator_fault_banks=tuple((a.fault_bank_a, a.fault_bank_b) for a in fb.actuators),
            joint_state=self._to_state(fb, t_ns),
            tool_pose_m_deg=_tool_pose(fb),
        )

    # ---- command streams -----------------------------------------------------------------------------

    def _start_stream(self) -> None:
        if self.mode == "low_level":
            self._ll.start()
        else:
            self._hl.start()

    def _stop_stream(self) -> None:
        if self.mode == "low_level":
            self._ll.stop()
        else:
            self._hl.stop()

    def _leave_low_level(self) -> None:
        """Hand the arm back to the base (single-level servoing) if this arm streams low-level frames."""
        if self.mode == "low_level" and self._ll.alive:
            errors = self._ll.stop()
            if errors:
                raise KortexError(f"the Gen3 at {self.host} did not leave low-level servoing: {errors[0]}")

    def _resume_stream(self) -> None:
        stream = self._ll if self.mode == "low_level" else self._hl
        if not self._started or self._closed or self._error is not None:
            return
        if self.mode == "low_level" and self._ll.leaving:
            self._ll.stop()  # a hand-over still under way finishes first
        if not stream.alive:
            self._start_stream()

    @contextlib.contextmanager
    def _single_level_section(self, *, check_ready: bool = False) -> Iterator[None]:
        """Run Base commands that need single-level servoing: pause the low-level stream, resume on success."""
        with self._op_lock:
            self._require_connected()
            resume = self.mode == "low_level" and self._ll.alive
            if resume:
                self._leave_low_level()
            elif check_ready and self._started:
                self.stop()
            if check_ready:
                self._check_ready("refusing to move")
            self._commanded = True
            yield
            if resume and not self._closed and self._error is None:
                self._ll.start()

    def _drop_command(self) -> int:
        """Forget the standing command (the streams then hold); returns the new command sequence number."""
        with self._state_lock:
            self._cmd = _Command(seq=self._cmd.seq + 1)
            return self._cmd.seq

    def _snapshot(self) -> tuple[KortexError | None, _Command]:
        with self._state_lock:
            return self._error, self._cmd

    def _watchdog_expired(self, cmd: _Command, age_s: float, *, moving: bool) -> bool:
        """The control loop went silent. Latch a trip and return True if the arm was being driven."""
        if not (moving or cmd.driving(self._ll.setpoint_rad if self.mode == "low_level" else None)):
            with self._state_lock:  # the arm was left still: nothing to stop, just stop watching
                if self._cmd.seq == cmd.seq:
                    self._cmd = _Command(seq=cmd.seq + 1)
            return False
        action = (
            "zero speed and Stop() sent" if self.mode == "high_level"
            else "position held, the arm handed back to the base (single-level servoing), Stop() sent"
        )  # fmt: skip
        self._latch(
            KortexWatchdogError(
                f"no command from the control loop for {age_s * 1000:.0f} ms (deadline "
                f"{self.config.watchdog_s * 1000:.0f} ms): {action}. rearm() to command again"
            )
        )
        return True

    # ---- feedback -------------------------------------------------------------------------------------

    def _refresh_feedback(self) -> tuple[Any, int]:
        link = self._link
        if link is None or link.base_cyclic is None:
            raise KortexError(f"{self!r} is not connected")
        options = self._options(self.config.feedback_timeout_ms)
        with self._udp_lock:
            try:
                fb = link.base_cyclic.RefreshFeedback(0, options)
            except Exception as exc:
                raise self._rpc_error("RefreshFeedback", exc, self.config.feedback_timeout_ms) from exc
            t_ns = time.monotonic_ns()
        with self._state_lock:
            self._fb, self._fb_t_ns = fb, t_ns
        return fb, t_ns

    def _refresh(self, frame: Any) -> Any:
        """One low-level frame (the 1 kHz thread only); returns the feedback it brought back."""
        link = self._link
        assert link is not None
        options = self._options(self.config.cyclic_timeout_ms)
        with self._udp_lock:
            fb = link.base_cyclic.Refresh(frame, 0, options)
            t_ns = time.monotonic_ns()
        with self._state_lock:
            self._fb, self._fb_t_ns = fb, t_ns
        return fb

    def _feedback(self) -> tuple[Any, int]:
        """The cyclic thread's latest frame while it streams, else a fresh RefreshFeedback."""
        if self.mode == "low_level" and self._ll.alive:
            stale_ns = int(max(0.01, 10.0 / self.config.cyclic_rate_hz) * 1e9)
            with self._state_lock:
                fb, t_ns = self._fb, self._fb_t_ns
            if fb is not None and time.monotonic_ns() - t_ns < stale_ns:
                return fb, t_ns
        return self._refresh_feedback()

    def _to_state(self, fb: Any, t_ns: int) -> JointState:
        faults = fault_summary(fb, self._api.Common_pb2.ARMSTATE_IN_FAULT)
        state = self._convert.state(fb, t_ns, bool(faults))
        self._last_q = state.q_rad
        if faults:
            self._note_fault(faults)
        return state

    def _note_fault(self, faults: str) -> None:
        self._latch(
            KortexFaultError(
                f"the Gen3 at {self.host} reports a fault: {faults}. Motion stopped; check the arm, then clear the "
                f"faults on request (`valve robot clear-faults --host {self.host}`)"
            )
        )

    def _latch(self, error: KortexError) -> bool:
        """Record the first trip or fault; commands raise it until it is cleared."""
        with self._state_lock:
            if self._error is not None:
                return False
            self._error = error
            self._cmd = _Command(seq=self._cmd.seq + 1)
        if isinstance(error, KortexWatchdogError):
            self._watchdog.set()
        # While commanding, a trip is an event worth an error; a fault read by `status` is just the state.
        log.log(logging.ERROR if self._started else logging.INFO, "%s", error)
        return True

    def _on_connection_timeout(self) -> None:
        """kortex_api's session thread: nothing received for session_inactivity_timeout (not 2 s: 60 s).

        The arm closes such a session on its own, so the link is gone: latch the error (a running stream
        stops the arm, as on any lost link, if its own feedback-loss check has not already), and fail later
        calls at once instead of letting each wait out its timeout."""
        seconds = self.config.session_inactivity_timeout_ms / 1000
        self._session_expired = (
            f"nothing received from the Gen3 at {self.host} for {seconds:g} s (the session inactivity timeout): "
            "the arm has closed the session; connect again"
        )
        self._latch(KortexLinkError(self._session_expired))

    # ---- checks and helpers --------------------------------------------------------------------------

    def _require_open(self) -> None:
        if self._closed:
            raise KortexError(f"{self!r} is closed; make a new KortexArm")

    def _require_connected(self) -> None:
        self._require_open()
        if not self._connected:
            raise KortexError(f"{self!r} is not connected: call connect() or start(), or use `with`")

    def _require_streaming(self) -> None:
        self._require_connected()
        if not self._started:
            raise KortexError(f"{self!r} is not started: call start(), or use `with KortexArm(...) as arm`")
        self._raise_latched()
        stream = self._ll if self.mode == "low_level" else self._hl
        if not stream.alive:
            raise KortexLinkError(f"the {self.mode} command stream to {self.host} is not running")

    def _raise_latched(self) -> None:
        err = self._error
        if err is not None:
            raise type(err)(*err.args)

    def _rate_hz(self) -> float:
        return self.config.cyclic_rate_hz if self.mode == "low_level" else self.config.command_rate_hz

    def _check_actuator_count(self) -> None:
        count = self._base("GetActuatorCount").count
        if count != N_JOINTS:
            raise KortexError(f"the arm at {self.host} has {count} actuators; this driver is for the 7-DoF Gen3")

    def _check_ready(self, why: str) -> None:
        common_pb2 = self._api.Common_pb2
        active = self._base("GetArmState").active_state
        fb, _ = self._refresh_feedback()
        faults = fault_summary(fb, common_pb2.ARMSTATE_IN_FAULT)
        if faults or active == common_pb2.ARMSTATE_IN_FAULT:
            raise KortexFaultError(
                f"{why}: the Gen3 at {self.host} is in fault ({faults or 'ARMSTATE_IN_FAULT'}). Check the arm, then "
                f"clear the faults on request (`valve robot clear-faults --host {self.host}`)"
            )
        if active == common_pb2.ARMSTATE_SERVOING_LOW_LEVEL:
            raise KortexNotReadyError(
                f"{why}: the Gen3 at {self.host} is in low-level servoing (ARMSTATE_SERVOING_LOW_LEVEL): another "
                f"client streams to it, or a process that did was killed. If none is running: "
                f"`valve robot recover --host {self.host}`"
            )
        if active != common_pb2.ARMSTATE_SERVOING_READY:
            raise KortexNotReadyError(
                f"{why}: the Gen3 at {self.host} is {enum_name(common_pb2.ArmState, active)}, not "
                f"ARMSTATE_SERVOING_READY (see `valve robot check --host {self.host}`)"
            )

    def _options(self, timeout_ms: float) -> Any:
        options = self._api.RouterClientSendOptions()
        options.timeout_ms = int(timeout_ms)
        return options

    def _base(self, name: str, *args: Any, critical: bool = False) -> Any:
        """One Base call, `Method(*args, deviceId=0, options)`."""
        link = self._link
        if link is None or link.base is None:
            raise KortexError(f"{self!r} is not connected")
        return self._rpc(link.base, name, *args, critical=critical)

    def _rpc(self, client: Any, name: str, *args: Any, critical: bool = False) -> Any:
        """One call on a TCP service, serialised with the others. A critical call (Stop, zero speeds, servoing
        mode) waits at most `critical_wait_ms` for a call in flight and is then sent anyway. Errors become
        KortexRpcError naming the host, the call and Kinova's codes."""
        if self._session_expired and not critical:
            raise KortexLinkError(self._session_expired)
        method = getattr(client, name)
        timeout_ms = self.config.rpc_timeout_ms
        options = self._options(timeout_ms)
        locked = self._tcp_lock.acquire(timeout=self.config.critical_wait_ms / 1000 if critical else -1)
        if not locked:
            log.warning("Base %s sent while another Base call is in flight", name)
        try:
            return method(*args, 0, options)
        except (self._api.KException, TimeoutError, OSError) as exc:
            raise self._rpc_error(name, exc, timeout_ms) from exc
        finally:
            if locked:
                self._tcp_lock.release()

    def _rpc_error(self, call: str, exc: BaseException, timeout_ms: float) -> KortexRpcError:
        return rpc_error(self.host, call, exc, self._api.Errors_pb2, timeout_ms)

    def _sub_code_name(self, sub_code: int) -> str:
        return enum_name(self._api.Errors_pb2.SubErrorCodes, sub_code)

    def _stop_base(self, *, critical: bool = False) -> None:
        """Base.Stop(); refused with ROBOT_NOT_MOVING means nothing moves, which is what Stop() is for."""
        try:
            self._base("Stop", critical=critical)
        except KortexRpcError as exc:
            if exc.sub_code != ROBOT_NOT_MOVING:
                raise
            log.debug("Stop(): %s", exc)

    @staticmethod
    def _try(step: Callable[[], Any]) -> list[Exception]:
        try:
            step()
        except Exception as exc:
            return [exc]
        return []

    def _servoing_msg(self, mode: int) -> Any:
        info = self._api.Base_pb2.ServoingModeInformation()
        info.servoing_mode = mode
        return info

    def _single_msg(self) -> Any:
        return self._servoing_msg(self._api.Base_pb2.SINGLE_LEVEL_SERVOING)

    def _speeds_msg(self, qd_rad_s: np.ndarray | None) -> Any:
        """JointSpeeds, all seven joints every time, deg/s (None: zero)."""
        speeds = self._api.Base_pb2.JointSpeeds()
        values = [0.0] * N_JOINTS if qd_rad_s is None else [float(v) for v in np.degrees(qd_rad_s)]
        for j, value in enumerate(values):
            speed = speeds.joint_speeds.add()
            speed.joint_identifier = j
            speed.value = value
            speed.duration = 0  # not implemented by the base: the speed holds until the next command
        return speeds

    def _set_command(self, kind: str, value: np.ndarray) -> None:
        now = time.monotonic()
        with self._state_lock:
            self._raise_latched()
            old = self._cmd
            interval = 0.0
            if kind == "position" and old.kind == "position" and old.armed:
                interval = min(max(now - old.t_s, 1.0 / self._rate_hz()), self.config.watchdog_s)
            self._cmd = _Command(kind, value.copy(), old.seq + 1, now, interval, armed=True)


def _tool_pose(fb: Any) -> tuple[float, float, float, float, float, float] | None:
    base = getattr(fb, "base", None)
    names = ("tool_pose_x", "tool_pose_y", "tool_pose_z", "tool_pose_theta_x", "tool_pose_theta_y", "tool_pose_theta_z")
    try:
        return tuple(float(getattr(base, n)) for n in names)  # type: ignore[return-value]
    except (AttributeError, TypeError, ValueError):
        return None
