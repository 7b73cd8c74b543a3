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
_ZEROS7 = (0.0,) * 7


class JointLimitError(ValueError):
    """A command past a joint position or speed limit; nothing was applied."""


class SimArm:
    """The state is kept as lists of 7 floats and converted to arrays at the `Arm` boundary: seven
    scalars per joint-space operation do not pay for numpy's per-call overhead (this runs every tick)."""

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
        self._cap = self.speed_cap_rad_s.tolist()
        self._stiffness = float(joint_stiffness_nm_per_rad)
        offsets = np.zeros(7) if calibration_offsets_rad is None else np.asarray(calibration_offsets_rad, float)
        self._offsets = offsets.tolist()
        q0 = kin.HOME_Q_RAD if q0_rad is None else np.asarray(q0_rad, float)
        self._q_target: list[float] = q0.tolist()
        self._qd_cmd: list[float] = list(_ZEROS7)
        self._position_goal: list[float] | None = None
        self._t_ns = clock.now_ns()
        self._qd_actual: list[float] = list(_ZEROS7)
        self.gripper_closed_fraction = 0.0
        self._wrench: np.ndarray | None = _ZERO6  # [F; τ] on the tool point (base frame), set by the world
        self._wrench_l: list[float] | None = None  # its values, None when all zero
        self._wrench_version = 0
        self.stopped = False
        self.commands_sent = 0
        self._true_key: tuple[int, int] | None = None
        self._deflection_value: list[float] = list(_ZEROS7)
        self._true_cols: list = [(1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)]
        self._true_p: list[float] = [0.0, 0.0, 0.0]
        self._true_pose: np.ndarray | None = None  # built from the scalars when asked for

    # -- integration --------------------------------------------------------------------------
    def _advance(self) -> None:
        now = self._clock.now_ns()
        dt = (now - self._t_ns) * 1e-9
        self._t_ns = now
        if dt <= 0.0:
            return
        q = self._q_target
        goal = self._position_goal
        if goal is not None:  # move toward the target at most at the speed cap
            q_next, qd = [], []  # one pass: the step, the new target and the rate it implies
            for g, qi, cap in zip(goal, q, self._cap, strict=True):
                lim = cap * dt
                e = g - qi
                step = lim if e > lim else (-lim if e < -lim else e)
                q_next.append(qi + step)
                qd.append(step / dt)
            self._qd_actual = qd
            self._q_target = q_next
        else:
            self._qd_actual = self._qd_cmd
            self._q_target = [qi + v * dt for qi, v in zip(q, self._qd_cmd, strict=True)]

    def _deflection(self) -> list[float]:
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
        q_true = [qt + off + d for qt, off, d in zip(self._q_target, self._offsets, self._deflection_value,
                                                       strict=True)]  # fmt: skip
        axes, origins, cols, p = kin._chain_scalar(q_true, self.tool_offset_m)
        self._true_cols, self._true_p, self._true_pose = cols, p, None
        if self._stiffness != 0.0:
            w = self._wrench_l
            if w is None:
                self._deflection_value = list(_ZEROS7)
            else:
                k = self._stiffness
                w0, w1, w2, w3, w4, w5 = w
                if w0 == w1 == w2 == 0.0:  # a pure torque (the world's): Jᵀw needs only the joint axes
                    self._deflection_value = [(a0 * w3 + a1 * w4 + a2 * w5) / k for a0, a1, a2 in axes]
                else:
                    self._deflection_value = [
                        (c0 * w0 + c1 * w1 + c2 * w2 + c3 * w3 + c4 * w4 + c5 * w5) / k
                        for c0, c1, c2, c3, c4, c5 in kin._jacobian_columns(axes, origins, p)
                    ]  # Jᵀw / K
        self._true_key = key

    @property
    def external_wrench_in_base(self) -> np.ndarray:
        if self._wrench is None:  # set by _set_external_torque: made when asked for
            self._wrench = _ZERO6 if self._wrench_l is None else np.array(self._wrench_l)
        return self._wrench

    @external_wrench_in_base.setter
    def external_wrench_in_base(self, wrench: np.ndarray) -> None:
        self._wrench = wrench
        values = np.asarray(wrench, dtype=float).tolist()
        self._wrench_l = values if any(values) else None
        self._wrench_version += 1

    def _set_external_torque(self, m0: float, m1: float, m2: float) -> None:
        """external_wrench_in_base = [0, 0, 0, m0, m1, m2] without making the array (the world, every tick)."""
        self._wrench = None
        self._wrench_l = [0.0, 0.0, 0.0, m0, m1, m2] if (m0 or m1 or m2) else None
        self._wrench_version += 1

    # -- Arm ----------------------------------------------------------------------------------
    def read_state(self) -> JointState:
        self._advance()
        d = self._deflection()
        q = np.array([qt + di for qt, di in zip(self._q_target, d, strict=True)])
        return JointState(q, np.array(self._qd_actual), self._t_ns)  # q_rad, qd_rad_s, t_mono_ns

    def _check_speed(self, qd: list[float]) -> None:
        for j, (v, cap) in enumerate(zip(qd, self._cap, strict=True)):
            if abs(v) > cap + 1e-12:
                raise JointLimitError(
                    f"joint {j + 1} speed {math.degrees(v):.1f}°/s exceeds the cap "
                    f"{math.degrees(cap):.1f}°/s; command not sent"
                )

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None:
        qd = np.asarray(qd_rad_s, dtype=float)
        values = qd.tolist()
        if qd.shape != (7,) or not math.isfinite(sum(values)):
            raise ValueError(f"joint velocity command must be 7 finite values, got {qd_rad_s!r}")
        self._check_speed(values)
        self._advance()
        self._position_goal = None
        self._qd_cmd = values
        self.stopped = False
        self.commands_sent += 1

    def send_joint_positions(self, q_rad: np.ndarray) -> None:
        q = np.asarray(q_rad, dtype=float)
        values = q.tolist()
        if q.shape != (7,) or not math.isfinite(sum(values)):
            raise ValueError(f"joint position command must be 7 finite values, got {q_rad!r}")
        for j, hi in kin._LIMITED_JOINTS:  # kin.check_joint_limits, on the list already made
            if abs(values[j]) > hi:
                try:
                    kin.check_joint_limits(q)
                except ValueError as exc:
                    raise JointLimitError(f"{exc}; command not sent") from None
        self._advance()
        self._position_goal = values
        self.stopped = False
        self.commands_sent += 1

    def set_gripper(self, closed_fraction: float) -> None:
        if not 0.0 <= closed_fraction <= 1.0:
            raise ValueError(f"gripper closed_fraction must be in [0, 1], got {closed_fraction}")
        self.gripper_closed_fraction = float(closed_fraction)

    def stop(self) -> None:
        self._advance()
        self._qd_cmd = list(_ZEROS7)
        self._position_goal = None
        self._qd_actual = list(_ZEROS7)
        self.stopped = True

    def close(self) -> None:
        self.stop()

    # -- simulation only ----------------------------------------------------------------------
    def true_tool_pose(self) -> np.ndarray:
        """Base → tool transform of the real arm (true joint angles, deflection included)."""
        self._advance()
        self._update_true_kinematics()
        if self._true_pose is None:
            self._true_pose = kin._transform_from_scalars(self._true_cols, self._true_p)
        return self._true_pose

    def _true_tool_pose_scalars(self) -> tuple[list, list[float]]:
        """`true_tool_pose` as the rotation's columns [x, y, z] (3-tuples) and the position (no array)."""
        self._advance()
        self._update_true_kinematics()
        return self._true_cols, self._true_p


# -- batched twins: N simulated arms as (7, N) arrays (tests/test_sweep_twins.py holds them to SimArm) ------


def advance_batch(q_target: np.ndarray, dt: np.ndarray, *, goal: np.ndarray, qd_cmd: np.ndarray,
                  cap_rad_s: np.ndarray, position_mode: np.ndarray) -> np.ndarray:  # fmt: skip
    """`SimArm._advance` for N arms by dt (N,) (0 where no time passed): toward the position goal at most at
    the speed cap (7, N) where `position_mode`, by the commanded velocity elsewhere."""
    lim = cap_rad_s * dt
    e = goal - q_target
    step = np.where(e > lim, lim, np.where(e < -lim, -lim, e))
    moved = np.where(position_mode, q_target + step, q_target + qd_cmd * dt)
    return np.where(dt > 0.0, moved, q_target)


def deflection_batch(axes: np.ndarray, torque_in_base_nm: np.ndarray, stiffness_nm_per_rad: np.ndarray) -> np.ndarray:
    """Jᵀw / K (`SimArm._update_true_kinematics`) for a pure torque w (3, N) on N arms with joint axes (7, 3, N):
    only the axes matter for a torque. Rigid arms (K = 0) do not deflect."""
    m0, m1, m2 = torque_in_base_nm
    k = np.where(stiffness_nm_per_rad != 0.0, stiffness_nm_per_rad, 1.0)
    d = (axes[:, 0] * m0 + axes[:, 1] * m1 + axes[:, 2] * m2) / k
    return np.where(stiffness_nm_per_rad != 0.0, d, 0.0)
