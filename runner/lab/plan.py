"""The plan of a session: every trial's commanded poses checked before anything moves, and a duration estimate.

For each trial, from the arm's Home pose (where the simulated arm starts; on hardware the trial plans again
from wherever the arm is, with the same checks, before it moves):
- reach: inverse kinematics converges for the pre-grasp, grasp, aligned and retract poses;
- joint limits: every one of those poses stays `PLAN_MARGIN_RAD` inside the limits;
- safety envelope: the correction the law must make (the initial misalignment) is inside
  safety.max_correction_deg, the gripper's spin (joint 7) is inside the joint-speed caps, and, for the
  dry run's contact model, the peak torque it predicts is inside safety.max_torque_nm;
- the dry run's simulated sensor: a sample period (1 / sim.sensor_rate_hz) longer than
  safety.sensor_stale_s plus a control period trips every trial as stale before its second sample.
A problem is an error (the run is refused) or a warning (shown, the run may go ahead).

The estimated duration adds up the joint-space moves (the trial's own move law: q̇ = gain·(q_goal − q),
capped), the grasp and release settling, and the full correction budget (an early stop shortens it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers import kinematics as kin
from protocols.schema import Protocol, Trial
from runner.trial.phases import (
    GRIPPER_SETTLE_S,
    MOVE_GAIN_PER_S,
    MOVE_TOLERANCE_RAD,
    PLAN_MARGIN_RAD,
    SPEED_MARGIN,
    plan_joint_targets,
    valve_transform,
)

SPIN_HEADROOM = 0.9  # the spin should leave this fraction of the speed cap to the correction itself


@dataclass
class TrialPlan:
    trial: Trial
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    move_s: float = 0.0  # approach + descend + retract
    correct_s: float = 0.0  # at most
    misalignment_deg: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.errors

    @property
    def duration_s(self) -> float:
        return self.move_s + 2 * GRIPPER_SETTLE_S + self.correct_s


@dataclass
class SessionPlan:
    protocol: Protocol
    trials: list[TrialPlan]

    @property
    def ok(self) -> bool:
        return all(t.ok for t in self.trials)

    @property
    def duration_s(self) -> float:
        return sum(t.duration_s for t in self.trials)

    def errors(self) -> list[str]:
        return [f"{t.trial.trial_id}: {e}" for t in self.trials for e in t.errors]

    def valve_changes(self) -> int:
        """Operator prompts to set the valve (one before the first trial, one at each change)."""
        names = [t.trial.valve.name for t in self.trials]
        return sum(1 for i, n in enumerate(names) if i == 0 or n != names[i - 1])


def move_time_s(q_from: np.ndarray, q_to: np.ndarray, cap_rad_s: float) -> float:
    """Time of the trial's joint-space move: saturated at the cap, then exponential to the tolerance."""
    v = cap_rad_s * SPEED_MARGIN
    knee = v / MOVE_GAIN_PER_S  # below this error the gain, not the cap, sets the speed
    worst = 0.0
    for d in np.abs(np.asarray(q_to) - np.asarray(q_from)).tolist():
        if d < MOVE_TOLERANCE_RAD:
            continue
        saturated = max(0.0, d - knee) / v
        tail = math.log(min(d, knee) / MOVE_TOLERANCE_RAD) / MOVE_GAIN_PER_S
        worst = max(worst, saturated + max(0.0, tail))
    return worst


def misalignment_deg(trial: Trial) -> float:
    """Angle between the gripper's axis and the valve's at the start: what the law must correct."""
    n1, n2 = trial.case.n1_0, trial.case.n2_0
    return math.degrees(math.acos(1.0 / math.sqrt(1.0 + n1 * n1 + n2 * n2)))


def plan_trial(
    protocol: Protocol, trial: Trial, q_start: np.ndarray, *, contact_model: bool
) -> tuple[TrialPlan, np.ndarray]:
    """The trial's checks and duration; returns the pose the trial ends at (the next one's start)."""
    plan = TrialPlan(trial, misalignment_deg=misalignment_deg(trial))
    cap = min(protocol.arm.max_joint_speed_rad_s, protocol.safety.max_joint_speed_rad_s)
    tool = protocol.arm.tool_offset_m
    try:
        q_pre, q_grasp = plan_joint_targets(protocol, trial, q_start)
        t_v = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
        aligned = kin.inverse_kinematics(t_v @ _yaw(protocol), q_grasp, tool)  # where the correction ends
        back = kin.transform(np.eye(3), [0.0, 0.0, -protocol.arm.approach_offset_m])
        retract = kin.inverse_kinematics(kin.forward_kinematics(aligned, tool) @ back, aligned, tool)
    except ValueError as exc:
        plan.errors.append(f"unreachable: {exc}")
        return plan, q_start
    for name, q in (("pre-grasp", q_pre), ("grasp", q_grasp), ("aligned", aligned), ("retract", retract)):
        try:
            kin.check_joint_limits(q, margin_rad=PLAN_MARGIN_RAD)
        except ValueError as exc:
            plan.errors.append(f"{name} pose: {exc}")
    _check_envelope(protocol, plan, cap, contact_model)
    plan.move_s = (
        move_time_s(q_start, q_pre, cap) + move_time_s(q_pre, q_grasp, cap) + move_time_s(aligned, retract, cap)
    )
    plan.correct_s = protocol.controller.duration_s
    return plan, retract


def _yaw(protocol: Protocol) -> np.ndarray:
    """The aligned gripper: the valve frame turned by the gripper's yaw (grasp_pose with no misalignment)."""
    yaw = math.radians(protocol.arm.gripper_yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    return kin.transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), [0.0, 0.0, 0.0])


def _check_envelope(protocol: Protocol, plan: TrialPlan, cap: float, contact_model: bool) -> None:
    safety, ctrl = protocol.safety, protocol.controller
    if plan.misalignment_deg >= safety.max_correction_deg:
        plan.errors.append(
            f"the correction needs {plan.misalignment_deg:.1f}°, beyond safety.max_correction_deg "
            f"{safety.max_correction_deg:g}°: the trial would trip"
        )
    spin = abs(ctrl.spin_rate_rad_s)
    if spin >= safety.max_joint_speed_rad_s or spin >= cap:
        plan.errors.append(
            f"controller.spin_rate_rad_s {spin:g} rad/s reaches the joint-speed cap {cap:g} rad/s "
            "(min of arm.max_joint_speed_rad_s and safety.max_joint_speed_rad_s): every correction tick would trip"
        )
    elif spin > SPIN_HEADROOM * cap:
        plan.warnings.append(
            f"the spin ({spin:g} rad/s) leaves under {100 * (1 - SPIN_HEADROOM):.0f}% of the speed cap "
            "to the correction itself"
        )
    if contact_model:
        _check_sensor_rate(protocol, plan)
        s = protocol.sim
        peak = 2.0 * s.k_n_per_m * s.r_g_m * s.r_v_m * math.tan(math.radians(plan.misalignment_deg))
        if peak >= safety.max_torque_nm:
            plan.warnings.append(
                f"the contact model predicts a peak torque of {peak:.3f} N·m, beyond safety.max_torque_nm "
                f"{safety.max_torque_nm:g}: the dry run would trip"
            )


def _check_sensor_rate(protocol: Protocol, plan: TrialPlan) -> None:
    """The simulated sensor's samples against the staleness check, which runs every control tick."""
    rate = protocol.sim.sensor_rate_hz
    if rate <= 0:  # one sample per tick: never stale
        return
    period, stale, tick = 1.0 / rate, protocol.safety.sensor_stale_s, 1.0 / protocol.controller.rate_hz
    what = (f"sim.sensor_rate_hz {rate:g} gives a sample every {period * 1e3:.0f} ms, longer than "
            f"safety.sensor_stale_s ({stale * 1e3:g} ms)")  # fmt: skip
    if period > stale + tick:  # some tick between two samples finds the newest one older than the limit
        plan.errors.append(f"{what} plus a control tick: every trial would trip as stale at its start")
    elif period > stale:
        plan.warnings.append(f"{what}: a tick that falls late between two samples trips the trial")


def plan_session(protocol: Protocol, trials: list[Trial], *, hardware: bool = False) -> SessionPlan:
    """Plan every trial. The simulated arm starts each trial at Home; the real one where the last ended."""
    plans: list[TrialPlan] = []
    q = kin.HOME_Q_RAD.copy()
    for trial in trials:
        plan, q_end = plan_trial(protocol, trial, q if hardware else kin.HOME_Q_RAD.copy(), contact_model=not hardware)
        plans.append(plan)
        q = q_end if plan.ok else q
    return SessionPlan(protocol, plans)
