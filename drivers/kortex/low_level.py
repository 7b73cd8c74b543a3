"""The low-level cyclic loop: one `BaseCyclic.Command` frame every millisecond in LOW_LEVEL_SERVOING.

In low-level servoing the arm needs a frame every millisecond (Kinova's linked_md/python_servoing_modes.md),
so this thread calls nothing but `Refresh`, as Kinova's 108-Gen3_torque_control/01-torque_control_cyclic.py
does: no Base call, which is a blocking TCP round trip of 25 ms or more, ever runs on it.

The setpoint follows the control loop's commands: velocities are integrated, positions interpolated over the
interval between commands, every step capped by the speed caps and clipped to the limits. Before every send,
the first frame included, frame_id is incremented mod 65536 and copied into each actuator's command_id, and
the counter lives as long as the arm object: a frame after re-entering low-level servoing is always newer
than the last one the actuators took.

Any trip (the watchdog, a fault, lost frames, a latched error) hands the arm back to the base: the thread
goes on sending the held setpoint while another thread sets SINGLE_LEVEL_SERVOING (the base then holds the
arm with its own loop) and then sends Stop(). `stop()` (the leave path of `close()`, of a gripper command,
of clear_faults) does the same from the caller's thread.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.kortex.convert import _deg_wrapped, fault_summary, next_frame_id
from drivers.kortex.errors import KortexLinkError
from drivers.kortex.threads import StreamThread, _Periodic

if TYPE_CHECKING:
    from drivers.kortex.arm import KortexArm, _Command

log = logging.getLogger("drivers.kortex")


class LowLevelStream(StreamThread):
    def __init__(self, arm: KortexArm) -> None:
        super().__init__()
        self._arm = arm
        self.frame_id = 0  # the last frame_id sent; never reset, so a re-entry never repeats one
        self._frame: Any = None
        self.setpoint_rad: np.ndarray | None = None
        self._seq = -1
        self._seg_start: np.ndarray | None = None
        self._seg_t0 = 0.0
        self._seg_T = 0.0
        self._last_t = 0.0
        self._last_ok = 0.0
        self._leaving = threading.Event()  # a hand-over to the base is under way: hold, send nothing new
        self._handed_over = threading.Event()  # the base has been told to take the arm back
        self._exit_lock = threading.Lock()
        self._exit_thread: threading.Thread | None = None
        self.handover_errors: list[Exception] = []

    @property
    def leaving(self) -> bool:
        return self._leaving.is_set()

    # ---- entering ------------------------------------------------------------------------------------

    def start(self) -> None:
        """Kinova's order: measure, build the first frame from the measurement, switch mode, send it, stream."""
        arm = self._arm
        base_pb2 = arm._api.Base_pb2
        self.stop()  # a hand-over under way (a trip just now) finishes first: no two streams, no stray helper
        fb, t_ns = arm._refresh_feedback()
        state = arm._to_state(fb, t_ns)
        arm._raise_latched()
        frame = arm._api.BaseCyclic_pb2.Command()
        for measured in fb.actuators:
            actuator = frame.actuators.add()
            actuator.flags = 1  # servo enable
            actuator.position = measured.position  # first frame = measured positions, in the arm's own units
        self._frame = frame
        self.setpoint_rad = state.q_rad.copy()
        self._seq = arm._drop_command()
        self._leaving.clear()
        self._handed_over.clear()
        self._exit_thread = None
        self.handover_errors = []
        arm._base("SetServoingMode", arm._servoing_msg(base_pb2.LOW_LEVEL_SERVOING))
        try:
            self._send()
        except BaseException:
            for exc in arm._try(lambda: arm._base("SetServoingMode", arm._single_msg(), critical=True)):
                log.error("Gen3 at %s: back to single-level servoing after a failed first frame: %s", arm.host, exc)
            raise
        self._last_t = self._last_ok = time.monotonic()
        cfg = arm.config
        self._thread = _Periodic("kortex-cyclic", 1.0 / cfg.cyclic_rate_hz, self._tick, self._on_crash,
                                 cfg.rt_priority)  # fmt: skip
        self._thread.start()

    # ---- the 1 kHz thread ----------------------------------------------------------------------------

    def _tick(self) -> bool:
        """One frame: advance the setpoint, send it, check the answer. Only Refresh runs here."""
        arm, cfg = self._arm, self._arm.config
        now = time.monotonic()
        dt = min(now - self._last_t, 2.0 / cfg.cyclic_rate_hz)  # a late tick never turns into a big step
        self._last_t = now
        if self._leaving.is_set():
            if self._handed_over.is_set():
                return False
            self._hold()
            return True
        err, cmd = arm._snapshot()
        if err is None and cmd.armed and now - cmd.t_s > cfg.watchdog_s:
            arm._watchdog_expired(cmd, now - cmd.t_s, moving=False)
            err, cmd = arm._snapshot()
        if err is not None:
            self._begin_handover()
            self._hold()
            return True
        self.setpoint_rad = self._next_setpoint(cmd, cmd.armed, now, dt)
        self._fill(self.setpoint_rad)
        try:
            fb = self._send()
        except Exception as exc:
            if now - self._last_ok > cfg.feedback_loss_s:
                arm._latch(
                    KortexLinkError(
                        f"no low-level frame acknowledged by the Gen3 at {arm.host} for "
                        f"{now - self._last_ok:.3f} s: {exc!r}"
                    )
                )
                self._begin_handover()
            return True
        self._last_ok = now
        faults = fault_summary(fb, arm._api.Common_pb2.ARMSTATE_IN_FAULT)
        if faults:
            arm._note_fault(faults)
            self._begin_handover()
        return True

    def _on_crash(self, exc: BaseException) -> None:
        self._arm._latch(KortexLinkError(f"the low-level stream to {self._arm.host} failed: {exc!r}"))
        self._begin_handover()

    def _hold(self) -> None:
        """Send the held setpoint; once the base has taken over, it refuses frames, which is expected."""
        self._fill(self.setpoint_rad)
        with contextlib.suppress(Exception):
            self._send()

    def _send(self) -> Any:
        self.frame_id = next_frame_id(self.frame_id)
        frame = self._frame
        frame.frame_id = self.frame_id
        for actuator in frame.actuators:
            actuator.command_id = self.frame_id
        return self._arm._refresh(frame)

    def _fill(self, sp: np.ndarray | None) -> None:
        if sp is None:
            return
        for actuator, deg in zip(self._frame.actuators, _deg_wrapped(sp), strict=True):
            actuator.position = deg

    def _next_setpoint(self, cmd: _Command, active: bool, now: float, dt: float) -> np.ndarray:
        arm = self._arm
        sp = self.setpoint_rad
        assert sp is not None
        if not active or cmd.value is None:
            return sp  # hold
        if cmd.seq != self._seq:  # a new command starts a new segment from where the setpoint is
            self._seq, self._seg_start, self._seg_t0, self._seg_T = cmd.seq, sp.copy(), now, cmd.interval_s
        if cmd.kind == "velocity":
            desired = sp + cmd.value * dt
        else:
            alpha = 1.0 if self._seg_T <= 0 else min(1.0, (now - self._seg_t0) / self._seg_T)
            assert self._seg_start is not None
            desired = self._seg_start + alpha * (cmd.value - self._seg_start)
        limit = arm._caps * max(dt, 1e-6)
        return np.clip(sp + np.clip(desired - sp, -limit, limit), arm._lo, arm._hi)

    # ---- handing the arm back to the base ----------------------------------------------------------------

    def _begin_handover(self) -> None:
        """From the 1 kHz thread: hold here, and let a helper thread make the blocking Base calls."""
        with self._exit_lock:
            if self._leaving.is_set():
                return
            self._leaving.set()
            helper = threading.Thread(target=self._hand_over, name="kortex-handover", daemon=True)
            self._exit_thread = helper
        helper.start()

    def _hand_over(self) -> None:
        """SINGLE_LEVEL_SERVOING while the frames hold the arm, then the stream ends, then Stop()."""
        arm = self._arm
        errors = arm._try(lambda: arm._base("SetServoingMode", arm._single_msg(), critical=True))
        self._handed_over.set()
        thread = self._thread
        if thread is not None and not thread.is_current():
            thread.stop(arm.config.rpc_timeout_ms / 1000 + 1.0)
        stop_errors = arm._try(lambda: arm._stop_base(critical=True))
        for exc in errors + stop_errors:
            log.error("Gen3 at %s: leaving low-level servoing: %s", arm.host, exc)
        self.handover_errors = errors

    def stop(self) -> list[Exception]:
        """Leave low-level servoing from the caller's thread (never the 1 kHz one); returns what failed."""
        if self._thread is None:
            return []
        with self._exit_lock:
            mine = not self._leaving.is_set()
            self._leaving.set()
            helper = self._exit_thread
        if mine:
            self._hand_over()
        elif helper is not None:
            helper.join(self._arm.config.rpc_timeout_ms / 1000 * 3 + 1.0)
        self._end_thread(self._arm.config.rpc_timeout_ms / 1000 + 1.0, "low-level")
        return list(self.handover_errors)
