"""The high-level speed stream: joint speeds with `SendJointSpeedsCommand`, at most `command_rate_hz`.

The base takes one high-level command every 25 ms, so `send_joint_velocities` only stores the newest command
and this thread sends it: each cycle it reads the feedback (UDP) with the arm state and fault banks, runs the
watchdog, then sends the newest command if there is a new one. A speed holds on the arm until the next
command, so every way this stream ends sends zero speeds and Stop().

A failed send is retried on the next cycles while the failures last at most `watchdog_s` (the same budget
the watchdog gives a silent control loop; the arm keeps the previous command meanwhile). A failure that
lasts longer, or a refusal the arm would repeat (wrong servoing mode, in fault, a bad parameter), ends the
stream with the arm stopped.
"""

from __future__ import annotations

import logging
import time
from typing import TYPE_CHECKING

import numpy as np

from drivers.kortex.convert import check_velocity_heading
from drivers.kortex.errors import ROBOT_IN_FAULT, KortexLimitError, KortexLinkError, KortexRpcError
from drivers.kortex.threads import StreamThread, _Periodic

if TYPE_CHECKING:
    from drivers.kortex.arm import KortexArm

log = logging.getLogger("drivers.kortex")


class HighLevelStream(StreamThread):
    def __init__(self, arm: KortexArm) -> None:
        super().__init__()
        self._arm = arm
        self.sent_seq = -1
        self.moving = False
        self._last_fb_s = 0.0
        self._failing_since: float | None = None

    def start(self) -> None:
        arm = self._arm
        self.sent_seq, self.moving, self._failing_since = -1, False, None
        self._last_fb_s = time.monotonic()
        self._thread = _Periodic("kortex-high-level", 1.0 / arm.config.command_rate_hz, self._tick,
                                 self._on_crash, arm.config.rt_priority)  # fmt: skip
        self._thread.start()

    def stop(self) -> None:
        self._end_thread(self._arm.config.rpc_timeout_ms / 1000 + 1.0, "high-level")

    def halt(self) -> list[Exception]:
        """Zero speeds, then Stop(). A Base call stuck in flight delays them at most `critical_wait_ms`."""
        arm = self._arm
        locked = arm._tcp_lock.acquire(timeout=arm.config.critical_wait_ms / 1000)
        try:
            errors = arm._try(lambda: arm._base("SendJointSpeedsCommand", arm._speeds_msg(None), critical=True))
            errors += arm._try(lambda: arm._stop_base(critical=True))
            self.moving = False
        finally:
            if locked:
                arm._tcp_lock.release()
        for exc in errors:
            log.error("Gen3 at %s: stopping failed: %s", arm.host, exc)
        return errors

    def _on_crash(self, exc: BaseException) -> None:
        self._arm._latch(KortexLinkError(f"the high-level stream to {self._arm.host} failed: {exc!r}"))
        self.halt()

    def _tick(self) -> bool:
        """One cycle: feedback and fault banks, then the watchdog, then the newest command."""
        arm, cfg = self._arm, self._arm.config
        now = time.monotonic()
        try:
            state = arm._to_state(*arm._refresh_feedback())
            self._last_fb_s = now
        except Exception as exc:
            if now - self._last_fb_s <= cfg.feedback_loss_s:
                return True  # a lost datagram; the watchdog still runs below on the next good cycle
            arm._latch(
                KortexLinkError(f"no feedback from the Gen3 at {arm.host} for {now - self._last_fb_s:.3f} s: {exc}")
            )
            state = None
        with arm._tcp_lock:  # read the command under the Base lock: a concurrent call lands before or after it
            err, cmd = arm._snapshot()
            if err is not None:
                if self.moving:
                    self.halt()
                return True
            if not cmd.armed or cmd.value is None:
                return True
            age = now - cmd.t_s
            if age > cfg.watchdog_s:
                if arm._watchdog_expired(cmd, age, moving=self.moving):
                    self.halt()
                return True
            if cmd.seq == self.sent_seq or state is None:
                return True
            try:
                check_velocity_heading(
                    state.q_rad, cmd.value, cfg.watchdog_s + 2.0 / cfg.command_rate_hz, arm._lo, arm._hi
                )
            except KortexLimitError as exc:
                arm._latch(exc)
                self.halt()
                return True
            stops = arm._stops
            try:
                arm._base("SendJointSpeedsCommand", arm._speeds_msg(cmd.value))
            except KortexRpcError as exc:
                self._failed(exc, now)
                return True
            self._failing_since = None
            self.sent_seq, self.moving = cmd.seq, bool(np.any(cmd.value != 0.0))
            if arm._stops != stops:  # a stop() went out while this command was in flight: it may have lost
                self.halt()
        return True

    def _failed(self, exc: KortexRpcError, now: float) -> None:
        """Retry a failed send within the watchdog's budget; a refusal or a persistent failure stops the arm."""
        arm = self._arm
        if exc.sub_code == ROBOT_IN_FAULT:
            arm._note_fault(f"{exc.call} refused with ROBOT_IN_FAULT")
        elif exc.refused or (self._failing_since is not None and now - self._failing_since > arm.config.watchdog_s):
            since_ms = 0.0 if self._failing_since is None else (now - self._failing_since) * 1000
            arm._latch(KortexLinkError(f"{exc} (failing for {since_ms:.0f} ms): zero speed and Stop() sent"))
        else:
            if self._failing_since is None:
                self._failing_since = now
                log.warning("%s; retrying within the watchdog's %.0f ms", exc, arm.config.watchdog_s * 1000)
            return
        self.halt()
