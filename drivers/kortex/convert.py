"""Units at the boundary and the checks made before anything is sent (pure functions).

SI inside (rad, rad/s, N·m); the arm speaks degrees, positions in [0, 360). `_FeedbackConverter` is the one
place feedback is converted, `_deg_wrapped` the one place commands are.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np

from drivers.base import N_JOINTS, JointState
from drivers.kortex.config import HW_POSITION_LIMITS_DEG
from drivers.kortex.errors import KortexLimitError

_FRAME_ID_MOD = 0x10000  # frame_id and command_id are 16-bit on the arm


def wrap_to_pi(q_rad: np.ndarray) -> np.ndarray:
    """Angles to [-pi, pi)."""
    return (np.asarray(q_rad, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


def _deg_wrapped(q_rad: np.ndarray) -> list[float]:
    """SI to the arm's command convention: degrees in [0, 360)."""
    deg = np.degrees(q_rad) % 360.0
    return [0.0 if v >= 360.0 else float(v) for v in deg]


def next_frame_id(frame_id: int) -> int:
    return (frame_id + 1) % _FRAME_ID_MOD


class _FeedbackConverter:
    """Feedback in degrees, [0, 360), to SI: the single place the arm's units are converted.

    Limited joints (2, 4, 6) map to [-180°, 180°), which is exact because their range is narrower; continuous
    joints are unwrapped against the previous reading, so they stay continuous through 0°/360°.
    """

    def __init__(self) -> None:
        self._continuous = np.array([v is None for v in HW_POSITION_LIMITS_DEG])
        self._prev: np.ndarray | None = None
        self._lock = threading.Lock()

    def positions_rad(self, positions_deg: np.ndarray) -> np.ndarray:
        q = wrap_to_pi(np.radians(positions_deg))
        with self._lock:
            if self._prev is not None:
                c = self._continuous
                q[c] = self._prev[c] + wrap_to_pi(q[c] - self._prev[c])
            self._prev = q.copy()
        return q

    def state(self, fb: Any, t_mono_ns: int, fault: bool) -> JointState:
        acts = fb.actuators
        pos = np.array([a.position for a in acts], dtype=float)
        vel = np.array([a.velocity for a in acts], dtype=float)
        tau = np.array([a.torque for a in acts], dtype=float)  # N·m, as reported
        return JointState(self.positions_rad(pos), np.radians(vel), t_mono_ns, tau, fault)


def fault_summary(fb: Any, in_fault_state: int) -> str:
    """What the feedback says is wrong ("" when healthy): arm state and the base and actuator fault banks."""
    parts = []
    base = fb.base
    if base.active_state == in_fault_state:
        parts.append("arm state ARMSTATE_IN_FAULT")
    if base.fault_bank_a or base.fault_bank_b:
        parts.append(f"base fault banks a=0x{base.fault_bank_a:08x} b=0x{base.fault_bank_b:08x}")
    for j, a in enumerate(fb.actuators):
        if a.fault_bank_a or a.fault_bank_b:
            parts.append(f"joint {j + 1} fault banks a=0x{a.fault_bank_a:08x} b=0x{a.fault_bank_b:08x}")
    return "; ".join(parts)


def _as_joint_vector(value: Any, name: str) -> np.ndarray:
    v = np.array(value, dtype=float).reshape(-1)
    if v.shape != (N_JOINTS,):
        raise KortexLimitError(f"{name}: expected {N_JOINTS} values, got shape {np.shape(value)}; nothing was sent")
    bad = np.flatnonzero(~np.isfinite(v))
    if bad.size:
        j = int(bad[0])
        raise KortexLimitError(f"{name}: joint {j + 1} (index {j}) is {v[j]}; nothing was sent")
    return v


def _joint(j: int) -> str:
    return f"joint {j + 1} (index {j})"


def check_speed_caps(qd_rad_s: np.ndarray, caps_rad_s: np.ndarray) -> None:
    over = np.flatnonzero(np.abs(qd_rad_s) > caps_rad_s)
    if over.size:
        j = int(over[0])
        raise KortexLimitError(
            f"{_joint(j)} speed {qd_rad_s[j]:+.4f} rad/s ({math.degrees(qd_rad_s[j]):+.1f}°/s) exceeds the cap "
            f"{caps_rad_s[j]:.4f} rad/s ({math.degrees(caps_rad_s[j]):.1f}°/s); nothing was sent"
        )


def check_position_limits(q_rad: np.ndarray, lo: np.ndarray, hi: np.ndarray, what: str = "position") -> None:
    out = np.flatnonzero((q_rad < lo) | (q_rad > hi))
    if out.size:
        j = int(out[0])
        raise KortexLimitError(
            f"{_joint(j)} {what} {q_rad[j]:+.4f} rad ({math.degrees(q_rad[j]):+.1f}°) is outside the limit "
            f"±{hi[j]:.4f} rad (±{math.degrees(hi[j]):.1f}°, margin included); nothing was sent"
        )


def check_position_step(q_rad: np.ndarray, ref_rad: np.ndarray, caps_rad_s: np.ndarray, within_s: float) -> None:
    """Refuse a target the capped setpoint could not reach before the watchdog deadline (a jump)."""
    step = np.abs(q_rad - ref_rad)
    over = np.flatnonzero(step > caps_rad_s * within_s)
    if over.size:
        j = int(over[0])
        raise KortexLimitError(
            f"{_joint(j)} target {q_rad[j]:+.4f} rad is {step[j]:.4f} rad from the setpoint {ref_rad[j]:+.4f} rad: "
            f"more than the cap {caps_rad_s[j]:.4f} rad/s covers in the watchdog deadline {within_s:g} s; "
            "nothing was sent"
        )


def check_velocity_heading(
    q_rad: np.ndarray, qd_rad_s: np.ndarray, horizon_s: float, lo: np.ndarray, hi: np.ndarray
) -> None:
    """Refuse a speed that would carry a joint past its limit before the watchdog could stop it."""
    q_end = q_rad + qd_rad_s * horizon_s
    out = np.flatnonzero(((q_end > hi) & (qd_rad_s > 0)) | ((q_end < lo) & (qd_rad_s < 0)))
    if out.size:
        j = int(out[0])
        raise KortexLimitError(
            f"{_joint(j)} speed {qd_rad_s[j]:+.4f} rad/s from {q_rad[j]:+.4f} rad would pass the limit "
            f"±{hi[j]:.4f} rad within {horizon_s:.3f} s; nothing was sent"
        )

