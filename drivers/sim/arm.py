"""A simulated Gen3 that implements `drivers.base.Arm` on a shared clock.

The arm integrates its commands whenever it is read or commanded, by the clock's elapsed time, so
the same object serves the as-fast-as-possible dry run (SimClock) and --realtime (MonotonicClock).

Two effects of real hardware are modelled because they shape the paper's results:
- joint compliance: a joint-impedance controller with stiffness K holds the commanded target q_t
  against the contact wrench w: q = q_t + Jᵀw / K (quasi-static; w from the previous contact
  evaluation, a lag of one tick);
- kinematic calibration error: the true joint angles are the encoder readings plus fixed offsets,
  so FK of the readings (what the controller computes) differs from the true tool pose.
"""

from __future__ import annotations

import math

import numpy as np

from drivers import kinematics as kin
from drivers.base import JointState
from drivers.clock import Clock

_ZERO7 = np.zeros(7)
_ZERO7.flags.writeable = False
_ZERO6 = np.zeros(6)
_ZERO6.flags.writeable = False


class JointLimitError(ValueError):
    """A command past a joint position or speed limit; nothing was applied."""


class SimArm:
    n_joints = kin.N_JOINTS

    def __init__(
        self,
        clock: Clock,
        *,
        q0_rad: np.ndarray | None = None,
        tool_offset_m: float = kin.ROBOTIQ_2F85_OFFSET_M,
        max_joint_speed_rad_s: float = 0.6,
        joint_stiffness_nm_per_rad: float = 0.0,
        calibration_offsets_rad: np.ndarray | None = None,
    ) -> None:
        if not max_joint_speed_rad_s > 0:
            raise ValueError(f"max_joint_speed_rad_s must be > 0, got {max_joint_speed_rad_s}")
        if joint_stiffness_nm_per_rad < 0:
            raise ValueError(f"joint_stiffness_nm_per_rad must be >= 0, got {joint_stiffness_nm_per_rad}")
        self._clock = clock
        self.tool_offset_m = float(tool_offset_m)
        self.speed_cap_rad_s = np.minimum(kin.JOINT_SPEED_LIMITS_RAD_S, max_joint_speed_rad_s)
        self._stiffness = float(joint_stiffness_nm_per_rad)
        self._offsets = np.zeros(7) if calibration_offsets_rad is None else np.asarray(calibration_offsets_rad, float)
        self._q_target = (kin.HOME_Q_RAD if q0_rad is None else np.asarray(q0_rad, float)).copy()
        self._qd_cmd = np.zeros(7)
        self._position_goal: np.ndarray | None = None
        self._t_ns = clock.now_ns()
        self._qd_actual = np.zeros(7)
        self.gripper_closed_fraction = 0.0
        self._wrench = _ZERO6  # [F; τ] on the tool point (base frame), set by the world
        self._wrench_version = 0
        self.stopped = False
        self.commands_sent = 0
        self._true_key: tuple[int, int] | None = None
        self._deflection_value = _ZERO7
        self._true_pose = np.eye(4)

    # -- integration --------------------------------------------------------------------------
    def _advance(self) -> None:
        now = self._clock.now_ns()
        dt = (now - self._t_ns) * 1e-9
        self._t_ns = now
        if dt <= 0.0:
            return
        if self._position_goal is not None:  # move toward the target at most at the speed cap
            step = np.clip(self._position_goal - self._q_target, -self.speed_cap_rad_s * dt, self.speed_cap_rad_s * dt)
            self._qd_actual = step / dt
        else:
            self._qd_actual = self._qd_cmd
            step = self._qd_cmd * dt
        self._q_target = self._q_target + step

    def _deflection(self) -> np.ndarray:
        self._update_true_kinematics()
        return self._deflection_value

    def _update_true_kinematics(self) -> None:
        """The true tool pose and the joint deflection, once per clock tick and contact update.

        One pass over the chain serves both: the Jacobian for Jᵀw/K and the pose, taken at the
        deflection of the previous update (a one-tick lag, like the contact wrench itself).
        """
        key = (self._t_ns, self._wrench_version)
        if key == self._true_key:
            return
        q_true = self._q_target + self._offsets + self._deflection_value
        if self._stiffness == 0.0:
            self._true_pose = kin.forward_kinematics(q_true, self.tool_offset_m)
        else:
            self._true_pose, jac = kin.kinematics(q_true, self.tool_offset_m)
            w = self._wrench
            self._deflection_value = jac.T @ w / self._stiffness if w.any() else _ZERO7
        self._true_key = key

    @property
    def external_wrench_in_base(self) -> np.ndarray:
        return self._wrench

    @external_wrench_in_base.setter
    def external_wrench_in_base(self, wrench: np.ndarray) -> None:
        self._wrench = wrench
        self._wrench_version += 1

    # -- Arm ----------------------------------------------------------------------------------
    def read_state(self) -> JointState:
        self._advance()
        q = self._q_target + self._deflection()
        return JointState(q_rad=q, qd_rad_s=self._qd_actual.copy(), t_mono_ns=self._t_ns)

    def _check_speed(self, qd: np.ndarray) -> None:
        over = np.flatnonzero(np.abs(qd) > self.speed_cap_rad_s + 1e-12)
        if over.size:
            j = int(over[0])
            raise JointLimitError(
                f"joint {j + 1} speed {math.degrees(qd[j]):.1f}°/s exceeds the cap "
                f"{math.degrees(self.speed_cap_rad_s[j]):.1f}°/s; command not sent"
            )

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None:
        qd = np.asarray(qd_rad_s, dtype=float)
        if qd.shape != (7,) or not math.isfinite(float(qd.sum())):
            raise ValueError(f"joint velocity command must be 7 finite values, got {qd_rad_s!r}")
        self._check_speed(qd)
        self._advance()
        self._position_goal = None
        self._qd_cmd = qd.copy()
        self.stopped = False
        self.commands_sent += 1

    def send_joint_positions(self, q_rad: np.ndarray) -> None:
        q = np.asarray(q_rad, dtype=float)
        if q.shape != (7,) or not math.isfinite(float(q.sum())):
            raise ValueError(f"joint position command must be 7 finite values, got {q_rad!r}")
        try:
            kin.check_joint_limits(q)
        except ValueError as exc:
            raise JointLimitError(f"{exc}; command not sent") from None
        self._advance()
        self._position_goal = q.copy()
        self.stopped = False
        self.commands_sent += 1

    def set_gripper(self, closed_fraction: float) -> None:
        if not 0.0 <= closed_fraction <= 1.0:
            raise ValueError(f"gripper closed_fraction must be in [0, 1], got {closed_fraction}")
        self.gripper_closed_fraction = float(closed_fraction)

    def stop(self) -> None:
        self._advance()
        self._qd_cmd = np.zeros(7)
        self._position_goal = None
        self._qd_actual = np.zeros(7)
        self.stopped = True

    def close(self) -> None:
        self.stop()

    # -- simulation only ----------------------------------------------------------------------
    def true_tool_pose(self) -> np.ndarray:
        """Base → tool transform of the real arm (true joint angles, deflection included)."""
        self._advance()
        self._update_true_kinematics()
        return self._true_pose
