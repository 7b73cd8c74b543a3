"""Host-side safety checks, evaluated every tick before a command is sent.

Each check returns a reason string when it trips; the trial then stops the arm, ends as aborted
with that reason, and the session pauses for the operator or moves on (protocol safety.on_trip).

The checks, and where the trial runs them each tick:
- sense: arm fault or non-finite joints (`check_arm`), sensor health (stale, device error, no sample)
  and max |τ| on any axis of the valve frame (`check_sensor`), a streak of loop overruns (`check_timing`);
- correct: the gripper axis's angle from where the correction started (`check_correction`);
- before every command is sent: the joint speed (`check_command`) and where the command leads, inside the
  joint limits less a margin (`check_position`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drivers import kinematics as kin
from drivers.base import JointState, SensorHealth


@dataclass(frozen=True, slots=True)
class SafetyLimits:
    max_torque_nm: float
    max_correction_deg: float
    max_joint_speed_rad_s: float
    max_overrun_streak: int
    joint_margin_rad: float = 0.0  # commanded positions stay this far inside the joint limits


class SafetyMonitor:
    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self._z0: tuple[float, float, float] | None = None

    def set_reference_axis(self, n: tuple[float, float]) -> None:
        """The gripper axis at the start of the correction; the correction is measured from it."""
        self._z0 = _axis(n)

    def check_sensor(
        self, health: SensorHealth, torque_in_valve_nm: np.ndarray | tuple[float, float, float] | None
    ) -> str | None:
        if not health.ok:
            return f"wrench sensor: {health.reason}"
        if torque_in_valve_nm is not None:
            t = torque_in_valve_nm  # an array, or the 3-tuple a wrench sample carries (the trial's fast path)
            values = [abs(v) for v in (t.tolist() if type(t) is np.ndarray else t)]
            if not all(map(math.isfinite, values)):  # max() would skip a NaN that is not first
                return "wrench sensor: non-finite torque"
            peak = max(values)
            if peak > self.limits.max_torque_nm:
                return f"torque {peak:.3f} N·m exceeds max_torque_nm {self.limits.max_torque_nm:.3f}"
        return None

    def check_arm(self, state: JointState) -> str | None:
        if state.fault:
            return "arm reports a fault"
        if not math.isfinite(sum(state.q_rad.tolist())):
            return "arm reports non-finite joint positions"
        return None

    def check_correction(self, n: tuple[float, float]) -> str | None:
        if self._z0 is None:
            return None
        a0, a1, a2 = _axis(n)
        b0, b1, b2 = self._z0
        cos = a0 * b0 + a1 * b1 + a2 * b2  # z_G · z_G0, in scalars
        if not math.isfinite(cos):  # the clamp below would turn a NaN into 0°, which never trips
            return f"correction: non-finite gripper axis n = ({n[0]}, {n[1]})"
        angle = math.degrees(math.acos(max(-1.0, min(1.0, cos))))
        if angle > self.limits.max_correction_deg:
            limit = self.limits.max_correction_deg
            return f"correction {angle:.1f}° from the start pose exceeds max_correction_deg {limit}"
        return None

    def check_command(self, qd_rad_s: np.ndarray) -> str | None:
        speeds = [abs(v) for v in qd_rad_s.tolist()]
        if not all(map(math.isfinite, speeds)):
            return "non-finite joint speed command"
        peak = max(speeds)
        if peak > self.limits.max_joint_speed_rad_s:
            j = speeds.index(peak)
            return (
                f"joint {j + 1} speed {math.degrees(peak):.1f}°/s exceeds max_joint_speed_rad_s "
                f"({math.degrees(self.limits.max_joint_speed_rad_s):.1f}°/s)"
            )
        return None

    def check_position(self, q_rad: np.ndarray) -> str | None:
        try:
            kin.check_joint_limits(q_rad, margin_rad=self.limits.joint_margin_rad)
        except ValueError as exc:
            return f"commanded {exc}"
        return None

    def check_timing(self, overrun_streak: int) -> str | None:
        if overrun_streak >= self.limits.max_overrun_streak:
            return f"{overrun_streak} loop overruns in a row (max_overrun_streak {self.limits.max_overrun_streak})"
        return None


def _axis(n: tuple[float, float]) -> tuple[float, float, float]:
    """z_G = (n1, n2, 1)/σ as 3 floats (scalars: this runs every tick)."""
    s = math.sqrt(n[0] * n[0] + n[1] * n[1] + 1.0)
    return n[0] / s, n[1] / s, 1.0 / s
