"""One trial: approach → descend → grasp → correct → release → retract, on any Arm and WrenchSensor.

Every phase runs on the same fixed-rate loop and logs the same topics, so the dry run and the
hardware run differ only in the drivers and the clock. The arm is stopped on every way out of
`run_trial`: a normal end, a safety trip, an operator interrupt, or an exception.

Python logging records raised while the trial runs (from any thread: drivers log from their own) are
queued and written to the log's /events by the loop's thread, which alone owns the writer. The log is
flushed every FLUSH_EVERY_S of trial time and before an operator prompt, so a killed process loses at
most that much of the trial (`valve recover` salvages the rest).

Every input the controller reads is in the log (protocols/record.py): the arm is read in ticks only, and
once before the first tick (/trial/setup); the torque comes from the newest sample the trial logged. So
`valve replay` can run this code, unchanged, on a log's inputs (drivers/replay.py).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from analysis.convergence import convergence_rule, convergence_time
from drivers import kinematics as kin
from drivers.base import Arm, JointState, WrenchSample, WrenchSensor
from drivers.clock import Clock
from drivers.sim.valve import _spin_angle_scalars
from drivers.wrench import SensorMountFrame, sensor_to_valve
from protocols import record
from protocols.schema import Protocol, Trial
from runner.lab.operator import Answer
from runner.log.writer import ProcessTrialLog, TrialLog
from runner.trial.control import haptic_step, make_admittance
from runner.trial.filters import LowPass
from runner.trial.loop import FixedRateLoop, Tick
from runner.trial.safety import SafetyLimits, SafetyMonitor

STOP_FILTER_CUTOFF_HZ = 2.0  # low-pass on τ_xy for the stop criterion (the torque loops are ~2ω^G/2π)
GRIPPER_SETTLE_S = 0.5  # time the grasp and the release are given before the next phase
MOVE_GAIN_PER_S = 4.0  # joint-space moves: q̇ = gain·(q_goal − q), capped
MOVE_TOLERANCE_RAD = 2e-3
SPEED_MARGIN = 0.9  # moves use this fraction of the arm's speed cap
FLUSH_EVERY_S = 1.0  # the crash-loss window of a trial log (a flush closes an MCAP chunk)
PLAN_MARGIN_RAD = math.radians(2.0)  # planned poses stay this far inside the joint limits (as the Gen3 driver)

# Trial outcomes (journal and log "outcome" status).
FINISHED, ABORTED, FAILED = "finished", "aborted", "failed"


class TrialAbort(Exception):
    """A safety trip or an operator interrupt: the trial ends as aborted with this reason."""


class TrialInterrupted(TrialAbort):
    """The operator's or the session's stop request (from outside the trial): the outcome says "interrupted"."""


@dataclass
class TrialResult:
    trial_id: str
    status: str
    reason: str = ""
    ticks: int = 0
    duration_s: float = 0.0
    final_n: float = float("nan")
    final_tilt_x_deg: float = float("nan")
    final_tilt_y_deg: float = float("nan")
    final_tau_radius_nm: float = float("nan")
    convergence_time_s: float | None = None  # analysis.convergence's definition; None: not converged
    convergence_rule: str = ""  # the threshold and hold it was judged by
    overruns: int = 0
    interrupted: bool = False  # a stop request ended it (TrialInterrupted)
    path: str = ""
    timing: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0


@dataclass
class TrialSetup:
    protocol: Protocol
    trial: Trial
    arm: Arm
    sensor: WrenchSensor
    clock: Clock
    log: TrialLog | ProcessTrialLog
    t_valve_in_base: np.ndarray
    mount: SensorMountFrame
    stop_requested: Callable[[], bool] = lambda: False
    stop_reason: Callable[[], str] | None = None  # the abort reason when stop_requested() turns true
    confirm: Callable[[str], Answer] | None = None  # operator prompt; None answers yes (dry run)
    on_tick: Callable[[], None] | None = None  # at the start of every tick, before the sensor is read
    preamble: tuple[tuple[str, str], ...] = ()  # (kind, text) events from before the log opened


def valve_transform(position_m, rpy_deg) -> np.ndarray:
    r = kin.rotation_from_rpy(*(math.radians(a) for a in rpy_deg))
    return kin.transform(r, position_m)


def sensor_mount(protocol: Protocol) -> SensorMountFrame:
    s = protocol.sensor
    r = kin.rotation_from_rpy(*(math.radians(a) for a in s.rpy_deg))
    return SensorMountFrame(r, np.asarray(s.origin_in_valve_m, dtype=float), float(s.sign))


def grasp_pose(protocol: Protocol, trial: Trial, t_valve_in_base: np.ndarray, *, standoff_m: float = 0.0):
    """The tool pose in the base with the trial's initial misalignment, `standoff_m` back along z_G."""
    return grasp_poses(protocol, trial, t_valve_in_base, (standoff_m,))[0]


def grasp_poses(protocol: Protocol, trial: Trial, t_valve_in_base: np.ndarray,
                standoffs_m: Sequence[float]) -> list[np.ndarray]:  # fmt: skip
    """`grasp_pose` at each of `standoffs_m` (the gripper's frame worked out once)."""
    from runner.trial.control import gripper_frame

    yaw = math.radians(protocol.arm.gripper_yaw_deg)
    c, s = math.cos(yaw), math.sin(yaw)
    r_gv = gripper_frame((trial.case.n1_0, trial.case.n2_0)) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return [t_valve_in_base @ kin.transform(r_gv, -standoff * r_gv[:, 2]) for standoff in standoffs_m]


def plan_joint_targets(protocol: Protocol, trial: Trial, q_seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(q_pregrasp, q_grasp) by IK; raises ValueError naming the trial when a pose is unreachable."""
    t_v = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
    tool = protocol.arm.tool_offset_m
    try:
        aligned = kin.inverse_kinematics(
            t_v @ kin.transform(np.eye(3), [0, 0, -protocol.arm.approach_offset_m]), q_seed, tool
        )
        grasp, pre = grasp_poses(protocol, trial, t_v, (0.0, protocol.arm.approach_offset_m))
        q_grasp = kin.inverse_kinematics(grasp, aligned, tool)
        q_pre = kin.inverse_kinematics(pre, q_grasp, tool)
    except ValueError as exc:
        raise ValueError(f"trial {trial.trial_id} (valve {trial.valve.name}): {exc}") from None
    return q_pre, q_grasp


def checked_joint_targets(protocol: Protocol, trial: Trial, q_seed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`plan_joint_targets`, each pose checked PLAN_MARGIN_RAD inside the joint limits (ValueError saying which)."""
    q_pre, q_grasp = plan_joint_targets(protocol, trial, q_seed)
    for name, q in (("pre-grasp", q_pre), ("grasp", q_grasp)):
        try:
            kin.check_joint_limits(q, margin_rad=PLAN_MARGIN_RAD)
        except ValueError as exc:
            raise ValueError(f"{name} pose: {exc}") from None
    return q_pre, q_grasp


class _TrialRun:
    def __init__(self, setup: TrialSetup) -> None:
        self.s = setup
        p = setup.protocol
        self.protocol = p
        self.loop = FixedRateLoop(setup.clock, p.controller.rate_hz)
        self.dt = self.loop.period_s
        self.mode = p.arm.command_mode
        self.cap = min(p.arm.max_joint_speed_rad_s, p.safety.max_joint_speed_rad_s)
        self.safety = SafetyMonitor(
            SafetyLimits(
                max_torque_nm=p.safety.max_torque_nm,
                max_correction_deg=p.safety.max_correction_deg,
                max_joint_speed_rad_s=p.safety.max_joint_speed_rad_s,
                max_overrun_streak=p.safety.max_overrun_streak,
                joint_margin_rad=PLAN_MARGIN_RAD,
            )
        )
        self.wall_t0_ns = time.time_ns()
        self.clock_t0_ns = setup.clock.now_ns()
        self.phase = ""
        self.q_cmd: np.ndarray | None = None
        self.result = TrialResult(setup.trial.trial_id, FAILED)
        self.state: JointState | None = None
        self.torque_v: np.ndarray | tuple[float, float, float] | None = None  # the torque on the valve, in {V}
        self.newest: WrenchSample | None = None  # the newest wrench sample logged: the one the torque comes from
        self.capture = LogCapture()
        self._next_flush_s = FLUSH_EVERY_S
        # The correction phase's (time since its start, filtered ‖τ_xy‖), judged by analysis.convergence at the end.
        self.trace_t_s: list[float] = []
        self.trace_radius_nm: list[float] = []

    # -- logging ------------------------------------------------------------------------------
    def _log_time(self, t_clock_ns: int) -> int:
        return self.wall_t0_ns + (t_clock_ns - self.clock_t0_ns)

    def _t_s(self, t_clock_ns: int) -> float:
        return (t_clock_ns - self.clock_t0_ns) * 1e-9

    def event(self, kind: str, text: str) -> None:
        now = self.s.clock.now_ns()
        self.s.log.event(self._log_time(now), self._t_s(now), kind, self.phase, text)

    def set_phase(self, phase: str) -> None:
        self.phase = phase
        self.event(record.EVENT_PHASE, phase)

    def write_captured(self) -> None:
        """The logging records queued since the last tick, as /events (this thread owns the writer)."""
        while self.capture.records:
            self.event(record.EVENT_LOG, self.capture.records.popleft())

    def flush(self) -> None:
        self.write_captured()
        self.s.log.flush()
        self._next_flush_s = self._t_s(self.s.clock.now_ns()) + FLUSH_EVERY_S

    # -- one tick's I/O -----------------------------------------------------------------------
    def log_wrenches(self) -> None:
        """Every wrench sample since the last drain, to /ft/wrench; the newest becomes `self.newest`."""
        log = self.s.log
        samples = self.s.sensor.drain()
        if samples:
            self.newest = samples[-1]
        for w in samples:
            f, t = w.force_n, w.torque_nm
            log.write(record.FT_WRENCH, self._log_time(w.t_mono_ns), {
                "t_s": self._t_s(w.t_mono_ns), "fx_n": f[0], "fy_n": f[1], "fz_n": f[2],
                "tx_nm": t[0], "ty_nm": t[1], "tz_nm": t[2],
                "rdt_sequence": w.rdt_sequence, "ft_sequence": w.ft_sequence, "status": w.status,
            })  # fmt: skip

    def sense(self, tick: Tick) -> None:
        s, log = self.s, self.s.log
        if s.on_tick is not None:
            s.on_tick()
        self.state = state = s.arm.read_state()
        log.write(record.JOINT_STATE, self._log_time(tick.t_ns), {
            "t_s": self._t_s(state.t_mono_ns), "q_rad": state.q_rad, "qd_rad_s": state.qd_rad_s,
        })  # fmt: skip
        self.log_wrenches()
        # The newest sample logged, not sensor.latest(): one that arrived since the drain is logged (and used)
        # next tick, so the torque a tick used is always in its log (replay reads it there).
        latest = self.newest
        self.torque_v = None
        if latest is not None:
            if s.mount.is_identity:  # sensor_to_valve's identity case, without its two arrays
                self.torque_v = tuple(latest.torque_nm)
            else:
                _, self.torque_v = sensor_to_valve(np.array(latest.force_n), np.array(latest.torque_nm), s.mount)
        reason = (
            self.safety.check_arm(state)
            or self.safety.check_sensor(s.sensor.health(), self.torque_v)
            or self.safety.check_timing(self.loop.overrun_streak)
        )
        if reason:
            raise TrialAbort(reason)
        if s.stop_requested():
            raise TrialInterrupted((s.stop_reason() if s.stop_reason else "") or "interrupted by the operator")

    def command(self, tick: Tick, qd: np.ndarray) -> None:
        reason = self.safety.check_command(qd)
        if reason:
            raise TrialAbort(reason)
        assert self.state is not None
        if self.q_cmd is None:  # the first command of the trial starts from the measured joints
            self.q_cmd = self.state.q_rad.copy()
        q_next = self.q_cmd + qd * self.dt
        reason = self.safety.check_position(q_next)  # where the command leads, before it is sent
        if reason:
            raise TrialAbort(reason)
        self.q_cmd = q_next
        if self.mode == "velocity":
            self.s.arm.send_joint_velocities(qd)
        else:
            self.s.arm.send_joint_positions(self.q_cmd)
        self.s.log.write(record.JOINT_COMMAND, self._log_time(tick.t_ns), {
            "t_s": tick.t_s, "mode": self.mode, "qd_rad_s": qd, "q_rad": self.q_cmd,
        })  # fmt: skip

    def close_tick(self, tick: Tick) -> None:
        timing = self.loop.done(tick)
        self.s.log.write(record.LOOP_TIMING, self._log_time(tick.t_ns), {
            "t_s": timing.t_s, "tick": timing.index, "period_s": timing.period_s,
            "compute_s": timing.compute_s, "lateness_s": timing.lateness_s, "overrun": timing.overrun,
        })  # fmt: skip
        if self.capture.records:
            self.write_captured()
        if timing.t_s >= self._next_flush_s:
            self.flush()

    # -- phases -------------------------------------------------------------------------------
    def move(self, phase: str, q_goal: np.ndarray) -> None:
        self.set_phase(phase)
        start = timeout_s = None
        while True:
            tick = self.loop.wait()
            self.sense(tick)
            err = q_goal - self.state.q_rad
            if start is None:  # the timeout from the move's first measurement (the arm is read in ticks only)
                start = tick.t_s
                timeout_s = 3.0 * float(np.max(np.abs(err))) / (self.cap * SPEED_MARGIN) + 3.0
            if float(np.max(np.abs(err))) < MOVE_TOLERANCE_RAD:
                self.command(tick, np.zeros(7))
                self.close_tick(tick)
                return
            if tick.t_s - start > timeout_s:
                raise TrialAbort(f"{phase}: the arm did not reach its target in {timeout_s:.1f} s")
            limit = self.cap * SPEED_MARGIN
            self.command(tick, np.minimum(np.maximum(MOVE_GAIN_PER_S * err, -limit), limit))  # np.clip, cheaper
            self.close_tick(tick)

    def hold(self, phase: str, seconds: float, action: Callable[[], None]) -> None:
        self.set_phase(phase)
        action()
        end = None
        while True:
            tick = self.loop.wait()
            end = tick.t_s + seconds if end is None else end
            self.sense(tick)
            self.command(tick, np.zeros(7))
            self.close_tick(tick)
            if tick.t_s >= end:
                return

    def correct(self) -> None:
        p, s, r = self.protocol, self.s, self.result
        ctrl, stop = p.controller, p.controller.stop
        self.set_phase("correct")
        lowpass = LowPass(STOP_FILTER_CUTOFF_HZ, ctrl.rate_hz)
        admittance = make_admittance(
            ctrl.admittance,
            beta=ctrl.beta,
            beta_max=ctrl.beta_max,
            max_rate_rad_s=math.radians(p.safety.max_correction_rate_deg_s),
        )
        t_valve = s.t_valve_in_base
        tool = p.arm.tool_offset_m
        spin = ctrl.spin_rate_rad_s
        below_since: float | None = None
        t_start: float | None = None
        theta_unwrapped: float | None = None
        while True:
            tick = self.loop.wait()
            t_start = tick.t_s if t_start is None else t_start
            t_c = tick.t_s - t_start
            self.sense(tick)
            tau_v = self.torque_v
            if tau_v is None:
                raise TrialAbort("no wrench sample to correct with")
            tx, ty = float(tau_v[0]), float(tau_v[1])  # eq. 30 keeps these two
            fx, fy = lowpass([tx, ty])
            radius = math.hypot(fx, fy)
            beta = admittance.beta(math.hypot(tx, ty), radius)  # docs/admittance.md
            step = haptic_step(self.state.q_rad, tau_v, t_valve, beta=beta, spin_rate=spin, tool_offset_m=tool)
            # ‖τ × z_G‖ = correction_rate(n, τ, 1.0); n and τ do not depend on β, so a recomputed step has
            # the same, and the logged rate below is exactly correction_rate(n, τ, β)
            rate_per_beta = step.rate_per_beta()
            limited = admittance.limit(beta, rate_per_beta)
            if limited < beta:  # the exact rate bound binds (rare): the step is linear in β only in part
                beta = limited
                step = haptic_step(self.state.q_rad, tau_v, t_valve, beta=beta, spin_rate=spin, tool_offset_m=tool)
            n1, n2 = step.n
            if t_c == 0.0:
                self.safety.set_reference_axis(step.n)
            reason = self.safety.check_correction(step.n)
            if reason:
                raise TrialAbort(reason)
            self.command(tick, step.qd_rad_s)
            (gx0, _, gz0, _), (gx1, _, gz1, _), (gx2, _, gz2, _) = step.gv_rows  # T_G^V's x and z columns
            _, _, theta = _spin_angle_scalars(gx0, gx1, gx2, gz0, gz1, gz2)  # spin_angle(T_G^V[:3, :3])
            if theta_unwrapped is None:
                theta_unwrapped = theta
            else:
                theta_unwrapped += math.remainder(theta - theta_unwrapped, 2.0 * math.pi)
            tilt_x, tilt_y = kin.tilt_from_n(n1, n2)
            tilt_x_deg, tilt_y_deg = math.degrees(tilt_x), math.degrees(tilt_y)
            s.log.write(record.CONTROLLER_STATE, self._log_time(tick.t_ns), {
                "t_s": tick.t_s, "theta_rad": theta_unwrapped, "n1": n1, "n2": n2,
                "tilt_x_deg": tilt_x_deg, "tilt_y_deg": tilt_y_deg,
                "tau_x_nm": tx, "tau_y_nm": ty, "V": step.v, "V_dot": step.v_dot, "beta": beta,
                "omega_base_rad_s": list(step.omega_xyz),
                "tau_radius_filtered_nm": radius,
                "correction_rate_rad_s": beta * rate_per_beta,
            })  # fmt: skip
            self.trace_t_s.append(t_c)  # as logged just above
            self.trace_radius_nm.append(radius)
            self.close_tick(tick)
            r.final_n = math.hypot(n1, n2)
            r.final_tilt_x_deg, r.final_tilt_y_deg = tilt_x_deg, tilt_y_deg
            r.final_tau_radius_nm = radius
            if stop.torque_radius_nm > 0.0:
                below = radius < stop.torque_radius_nm
                below_since = (t_c if below_since is None else below_since) if below else None
                if below_since is not None and t_c - below_since >= stop.hold_s and t_c >= stop.min_duration_s:
                    self.event(record.EVENT_MESSAGE, f"stop criterion met: ‖τ_xy‖ < {stop.torque_radius_nm} N·m")
                    return
            if t_c + self.dt > ctrl.duration_s + 1e-9:
                return

    def judge_convergence(self) -> None:
        """The run's verdict, by the one definition `valve analyze` and the sweep use (analysis.convergence)."""
        rule = convergence_rule(self.protocol)
        tc = convergence_time(np.asarray(self.trace_t_s), np.asarray(self.trace_radius_nm), rule.threshold_nm,
                              rule.hold_s)  # fmt: skip
        self.result.convergence_time_s = tc if math.isfinite(tc) else None
        self.result.convergence_rule = rule.describe()

    def log_setup(self, start: JointState) -> None:
        """/trial/setup: what the trial runs with beyond the protocol, and the arm's state it plans from."""
        s, m = self.s, self.s.mount
        now = s.clock.now_ns()
        s.log.write(record.TRIAL_SETUP, self._log_time(now), {
            "t_s": self._t_s(now), "clock": record.CLOCK_SIMULATED if s.clock.simulated else record.CLOCK_WALL,
            "t_valve_in_base": np.ravel(s.t_valve_in_base),
            "sensor_rotation_in_valve": np.ravel(m.rotation_sensor_in_valve),
            "sensor_origin_in_valve_m": m.origin_in_valve_m, "sensor_sign": m.sign,
            "q_start_rad": start.q_rad, "qd_start_rad_s": start.qd_rad_s, "start_t_s": self._t_s(start.t_mono_ns),
        })  # fmt: skip

    def planned_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """IK from where the arm is, checked against the joint limits before anything moves."""
        start = self.s.arm.read_state()  # the trial's one read of the arm outside a tick: logged
        self.log_setup(start)
        try:
            return checked_joint_targets(self.protocol, self.s.trial, start.q_rad)
        except ValueError as exc:
            raise TrialAbort(f"planning: {exc}") from None

    def confirm(self, text: str) -> None:
        """The operator's grasp check; the arm holds still while the prompt waits."""
        if self.s.confirm is None:
            return
        self.event(record.EVENT_PROMPT, text)
        self.flush()  # a prompt may wait for minutes: what came before it is on disk
        answer = self.s.confirm(text)
        self.event(record.EVENT_PROMPT, f"answer: {answer.note}")
        if not answer.yes:
            raise TrialAbort(f"the operator did not confirm the grasp ({answer.note})")

    def retract_target(self) -> np.ndarray:
        q = self.state.q_rad  # the last tick's measurement (logged), taken while the arm held still
        tool = kin.forward_kinematics(q, self.protocol.arm.tool_offset_m)
        back = tool @ kin.transform(np.eye(3), [0.0, 0.0, -self.protocol.arm.approach_offset_m])
        return kin.inverse_kinematics(back, q, self.protocol.arm.tool_offset_m)

    def run(self) -> TrialResult:
        s, r = self.s, self.result
        for kind, text in s.preamble:
            self.event(kind, text)
        # What a streaming sensor sent while the log was opened (a 7 kHz box: ~1000 samples), logged now
        # rather than by the first tick, which would overrun.
        self.log_wrenches()
        q_pre, q_grasp = self.planned_targets()
        self.move("approach", q_pre)
        self.move("descend", q_grasp)
        self.hold("grasp", GRIPPER_SETTLE_S, lambda: s.arm.set_gripper(1.0))
        self.confirm(f"Trial {s.trial.trial_id}: does the gripper hold the valve?")
        self.correct()
        self.hold("release", GRIPPER_SETTLE_S, lambda: s.arm.set_gripper(0.0))
        self.move("retract", self.retract_target())
        r.status = FINISHED
        return r


def run_trial(setup: TrialSetup) -> TrialResult:
    """Run one trial to its end and close its log; the arm is stopped on every exit path.

    A safety trip or an operator interrupt (TrialAbort) ends the trial as aborted and returns; anything
    else (a driver error, KeyboardInterrupt) ends it as failed, and is re-raised once the arm is stopped
    and the log closed."""
    run = _TrialRun(setup)
    r = run.result
    wall0 = time.perf_counter()
    root = logging.getLogger()
    root.addHandler(run.capture)
    try:
        run.run()
    except TrialAbort as exc:
        r.status, r.reason, r.interrupted = ABORTED, str(exc), isinstance(exc, TrialInterrupted)
    except BaseException as exc:  # KeyboardInterrupt included: stop, record, re-raise
        r.status, r.reason = FAILED, f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        raise
    finally:
        stop_error = _safe_stop(setup.arm)
        root.removeHandler(run.capture)
        with contextlib.suppress(Exception):  # the record of the stop must not mask the original error
            if r.status != FINISHED:
                run.event(record.EVENT_SAFETY if r.status == ABORTED else record.EVENT_MESSAGE, r.reason)
            run.event(record.EVENT_MESSAGE, f"arm stop failed: {stop_error}" if stop_error else "arm stopped")
        _close_log(run, r)
        r.wall_s = time.perf_counter() - wall0
    return r


def _safe_stop(arm: Arm) -> str:
    """Stop the arm; "" or what went wrong. The stop must not mask the original error."""
    try:
        arm.stop()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return ""


def _close_log(run: _TrialRun, r: TrialResult) -> None:
    if run.s.log is None or getattr(run, "_log_closed", False):
        return
    run._log_closed = True
    with contextlib.suppress(Exception):  # the records raised while stopping; never mask the real error
        run.write_captured()
    run.judge_convergence()
    r.ticks = run.loop.stats.ticks
    r.duration_s = run._t_s(run.s.clock.now_ns())
    r.overruns = run.loop.stats.overruns
    r.timing = run.loop.stats.summary(run.loop.period_s)
    outcome: dict[str, Any] = {
        "status": r.status,
        "reason": r.reason,
        "ticks": r.ticks,
        "duration_s": f"{r.duration_s:.6f}",
        "overruns": r.overruns,
        record.OUTCOME_INTERRUPTED: r.interrupted,
        "final_n": r.final_n,
        "final_tau_radius_nm": r.final_tau_radius_nm,
        "convergence_time_s": "" if r.convergence_time_s is None else r.convergence_time_s,
        "sensor_counters": _sensor_counters(run.s.sensor),
        **{f"timing_{k}": v for k, v in r.timing.items()},
    }
    if r.status == FAILED:
        r.path = str(run.s.log.abort(r.reason))
    else:
        r.path = str(run.s.log.finish(outcome))


def _sensor_counters(sensor: WrenchSensor) -> str:
    """The sensor's counters (received, lost, ...) at the end, as JSON: the log's loss accounting."""
    try:
        return json.dumps(sensor.health().counters, sort_keys=True)
    except Exception:  # a dead sensor must not stop the log from closing
        return "{}"


class LogCapture(logging.Handler):
    """Queues formatted logging records from any thread; the trial loop writes them to /events."""

    def __init__(self, level: int = logging.INFO, maxlen: int = 10_000) -> None:
        super().__init__(level)
        self.records: deque[str] = deque(maxlen=maxlen)  # a flood drops the oldest, never blocks a driver
        self.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))

    def emit(self, rec: logging.LogRecord) -> None:
        try:
            self.records.append(self.format(rec))
        except Exception:
            self.handleError(rec)
