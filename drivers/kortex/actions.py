"""The lab actions: stored and joint-pose moves, clearing faults, recovering an arm another process left in
low-level servoing, hand guiding (admittance) for teaching poses, and the arm's serial number.

These run in single-level servoing on the caller's thread. Fault clearing follows Kinova's ROS 2 driver
(ros2_kortex, kortex_driver/src/hardware_interface.cpp): single-level servoing, ApplyEmergencyStop (twice:
"calling it once appeared to be unreliable"), ClearFaults; then the driver waits for the base to leave
ARMSTATE_IN_FAULT before it reads the state back, because ClearFaults returns before the base has settled.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivers.base import N_JOINTS
from drivers.kortex.convert import _as_joint_vector, _deg_wrapped, check_position_limits, check_speed_caps
from drivers.kortex.errors import KortexActionError, KortexError, KortexFaultError, enum_name
from drivers.kortex.exits import _deferred_signals

if TYPE_CHECKING:
    from drivers.kortex.arm import KortexStatus

log = logging.getLogger("drivers.kortex")

ADMITTANCE_MODES = {"cartesian": "CARTESIAN", "joint": "JOINT", "null-space": "NULL_SPACE"}
_SETTLE_POLL_S = 0.05


@dataclass(frozen=True, slots=True)
class KortexRecovery:
    """What `KortexArm.recover()` found, did and left."""

    before: KortexStatus
    after: KortexStatus
    steps: tuple[str, ...]


class LabActions:
    """Mixed into KortexArm: everything here uses its Base calls, locks and state."""

    # ---- moves -------------------------------------------------------------------------------------

    def move_to_action(self, name: str = "Home", *, timeout_s: float | None = None) -> None:
        """Run a stored joint-angle action ("Home", "Retract") and wait for its end, at most `timeout_s`."""
        base_pb2 = self._api.Base_pb2
        with self._op_lock, self._single_level_section(check_ready=True):
            request = base_pb2.RequestedActionType()
            request.action_type = base_pb2.REACH_JOINT_ANGLES
            actions = self._base("ReadAllActions", request).action_list
            handle = next((a.handle for a in actions if a.name == name), None)
            if handle is None:
                found = ", ".join(repr(a.name) for a in actions) or "none"
                raise KortexActionError(
                    f"no stored joint-angle action {name!r} on the Gen3 at {self.host} (found: {found})"
                )
            log.info("moving the Gen3 at %s to its stored action %r", self.host, name)
            self._execute_and_wait(
                lambda: self._base("ExecuteActionFromReference", handle), f"action {name!r}", timeout_s
            )

    def move_to_joints(
        self, q_rad: np.ndarray, *, timeout_s: float | None = None, speed_rad_s: float | None = None
    ) -> None:
        """Move to a joint pose (ReachJointAngles) and wait. Without a speed the firmware picks the profile.

        Continuous joints end at the target modulo one turn: the arm takes angles in [0, 360).
        """
        q = _as_joint_vector(q_rad, "q_rad")
        check_position_limits(q, self._lo, self._hi)
        base_pb2 = self._api.Base_pb2
        action = base_pb2.Action()
        action.name = "valve move_to_joints"
        action.application_data = ""
        reach = action.reach_joint_angles
        for j, deg in enumerate(_deg_wrapped(q)):
            angle = reach.joint_angles.joint_angles.add()
            angle.joint_identifier = j
            angle.value = deg
        if speed_rad_s is not None:
            check_speed_caps(np.full(N_JOINTS, float(speed_rad_s)), self._caps)
            reach.constraint.type = base_pb2.JOINT_CONSTRAINT_SPEED
            reach.constraint.value = math.degrees(float(speed_rad_s))
        with self._op_lock, self._single_level_section(check_ready=True):
            self._execute_and_wait(lambda: self._base("ExecuteAction", action), "move_to_joints", timeout_s)

    def _execute_and_wait(self, execute: Callable[[], Any], what: str, timeout_s: float | None) -> None:
        """Subscribe, execute, wait for the action's end at most timeout_s; Stop() on timeout, fault or interrupt.

        The action ends with ACTION_END, or with an abort: ACTION_ABORT, or ACTION_PREPROCESS_ABORT /
        ACTION_POSTPROCESS_ABORT, after which no ACTION_ABORT follows (waiting for one would take the whole
        timeout)."""
        base_pb2 = self._api.Base_pb2
        ends = {base_pb2.ACTION_END, base_pb2.ACTION_ABORT, base_pb2.ACTION_PREPROCESS_ABORT,
                base_pb2.ACTION_POSTPROCESS_ABORT}  # fmt: skip
        timeout_s = self.config.action_timeout_s if timeout_s is None else float(timeout_s)
        done = threading.Event()
        events: list[tuple[int, int]] = []

        def on_action(notification: Any) -> None:  # on the API's thread
            if notification.action_event in ends and not done.is_set():
                events.append((notification.action_event, int(getattr(notification, "abort_details", 0))))
                done.set()

        handle = self._base("OnNotificationActionTopic", on_action, base_pb2.NotificationOptions())
        try:
            execute()
            deadline = time.monotonic() + timeout_s
            while not done.wait(0.05):
                if self.read_state().fault:
                    raise KortexFaultError(f"{what}: the Gen3 at {self.host} went into fault; Stop() sent")
                if time.monotonic() > deadline:
                    raise KortexActionError(f"{what} did not end within {timeout_s:g} s; Stop() sent")
        except BaseException:
            self._try(lambda: self._stop_base(critical=True))  # never leave an action running
            raise
        finally:
            for exc in self._try(lambda: self._base("Unsubscribe", handle)):
                log.warning("unsubscribing from action notifications: %s", exc)
        event, details = events[0]
        if event != base_pb2.ACTION_END:
            because = f": {self._sub_code_name(details)}" if details else ""
            raise KortexActionError(
                f"{what} was aborted by the Gen3 at {self.host} ({enum_name(base_pb2.ActionEvent, event)}{because})"
            )
        self.read_state()  # keep the unwrapping of continuous joints current after a long move

    # ---- faults and recovery -----------------------------------------------------------------------------

    def clear_faults(self) -> KortexStatus:
        """Clear the faults on the operator's explicit request; the arm stays stopped. Returns the new status.

        Single-level servoing, ApplyEmergencyStop, ClearFaults, then wait for the base to settle (at most
        `settle_timeout_s`) before the state is read back."""
        with self._op_lock:
            self._require_connected()
            log.info("clearing faults on the Gen3 at %s at the operator's request", self.host)
            self._commanded = True
            self._leave_low_level()
            self._reset_faults()
            self._forget_fault()
            status = self.status()
            if status.in_fault:
                raise KortexFaultError(
                    f"the Gen3 at {self.host} is still in fault {self.config.settle_timeout_s:g} s after "
                    f"ClearFaults(): {status.faults or status.active_state}"
                )
            self._resume_stream()
            return status

    def recover(self) -> KortexRecovery:
        """Bring back an arm another session left in low-level servoing or in fault (e.g. a killed process).

        Sets single-level servoing (the base then holds the arm with its own loop), sends Stop(), and clears
        the faults if there are any, as clear_faults() does. Not while this arm runs a command stream."""
        common_pb2 = self._api.Common_pb2
        with self._op_lock:
            self._require_connected()
            if self._started:
                raise KortexError(f"{self!r} runs a command stream: stop it (close()) instead of recovering")
            before = self.status()
            self._commanded = True
            steps = ["SetServoingMode(SINGLE_LEVEL_SERVOING)"]
            self._base("SetServoingMode", self._single_msg(), critical=True)
            refused = self._try(lambda: self._stop_base(critical=True))
            steps.append(f"Stop() (refused: {refused[0]})" if refused else "Stop()")
            active = self._base("GetArmState").active_state
            if before.in_fault or active == common_pb2.ARMSTATE_IN_FAULT:
                self._reset_faults()
                steps += ["ApplyEmergencyStop() ×2", "ClearFaults()", "waited for the base to settle"]
            self._forget_fault()
            after = self.status()
            log.info("recovered the Gen3 at %s: %s", self.host, ", ".join(steps))
            return KortexRecovery(before, after, tuple(steps))

    def _forget_fault(self) -> None:
        """The latched fault is history once the faults were cleared (a link error stays)."""
        with self._state_lock:
            if isinstance(self._error, KortexFaultError):
                self._error = None

    def _reset_faults(self) -> None:
        """ros2_kortex's fault reset: single-level servoing, ApplyEmergencyStop twice, ClearFaults; then settle."""
        self._base("SetServoingMode", self._single_msg(), critical=True)
        for _ in range(2):
            for exc in self._try(lambda: self._base("ApplyEmergencyStop", critical=True)):
                log.warning("Gen3 at %s: ApplyEmergencyStop before ClearFaults: %s", self.host, exc)
        self._base("ClearFaults")
        self._wait_settled()

    def _wait_settled(self) -> None:
        """Poll the arm state until it leaves ARMSTATE_IN_FAULT, at most settle_timeout_s."""
        in_fault = self._api.Common_pb2.ARMSTATE_IN_FAULT
        deadline = time.monotonic() + self.config.settle_timeout_s
        while self._base("GetArmState").active_state == in_fault and time.monotonic() < deadline:
            time.sleep(_SETTLE_POLL_S)

    # ---- hand guiding --------------------------------------------------------------------------------

    @contextlib.contextmanager
    def admittance(self, mode: str = "cartesian") -> Iterator[None]:
        """Hand guiding for the block: Base.SetAdmittance(mode), and DISABLED then Stop() on every way out.

        mode: "cartesian" (the tool follows the hand in position and orientation), "joint" or "null-space".
        Needs a connected arm without a command stream, ready and not in fault."""
        if mode not in ADMITTANCE_MODES:
            raise ValueError(f"admittance mode {mode!r}: expected one of {', '.join(ADMITTANCE_MODES)}")
        base_pb2 = self._api.Base_pb2
        with self._op_lock:
            self._require_connected()
            if self._started:
                raise KortexError(f"{self!r} runs a command stream: hand guiding needs a session without one")
            self._check_ready("refusing admittance mode")
            self._commanded = True
            self._base("SetServoingMode", self._single_msg())
            self._admittance_on = True  # before the call: close() disables it even if the answer got lost
            try:
                self._base("SetAdmittance", self._admittance_msg(base_pb2.AdmittanceMode.Value(ADMITTANCE_MODES[mode])))
            except BaseException:
                self._leave_admittance()
                raise
            log.info("Gen3 at %s in %s admittance (hand guiding)", self.host, mode)
        try:
            yield
        except GeneratorExit:  # the block was abandoned, not ended: close() (or the exit hook) leaves admittance
            raise
        except BaseException as exc:
            with _deferred_signals():
                errors = self._leave_admittance()
            if errors:  # what the operator must know now, more than why the block ended
                raise self._still_in_admittance(errors[0]) from exc
            raise
        with _deferred_signals():
            errors = self._leave_admittance()
        if errors:
            raise self._still_in_admittance(errors[0])

    def _still_in_admittance(self, cause: Exception) -> KortexError:
        return KortexError(
            f"the Gen3 at {self.host} may still be in admittance mode: SetAdmittance(DISABLED) failed: {cause}. "
            "Take it out of admittance in Kinova's Web App, or use the emergency stop"
        )

    def _leave_admittance(self) -> list[Exception]:
        base_pb2 = self._api.Base_pb2
        errors = self._try(lambda: self._base("SetAdmittance", self._admittance_msg(base_pb2.DISABLED), critical=True))
        if not errors:
            self._admittance_on = False
            log.info("Gen3 at %s out of admittance", self.host)
        for exc in self._try(lambda: self._stop_base(critical=True)):
            log.warning("Gen3 at %s: Stop() after admittance: %s", self.host, exc)
        return errors

    def _admittance_msg(self, value: int) -> Any:
        msg = self._api.Base_pb2.Admittance()
        msg.admittance_mode = value
        return msg

    # ---- identity ------------------------------------------------------------------------------------

    def serial_number(self) -> str:
        """The base's serial number (DeviceConfig.GetSerialNumber on device 0, the device the router reaches)."""
        self._require_connected()
        return str(self._rpc(self._link.device_config, "GetSerialNumber").serial_number).strip("\x00 ")


