"""The two engines of `valve sweep`: N conditions in lockstep as arrays (`run_batch`), or one dry-run trial
each (`run_trials`, `valve run --sim`'s code). Both return one row per condition (metrics.py).

The batch engine composes the batched twins that live beside their scalar originals (drivers/kinematics.py,
drivers/sim/valve.py, arm.py and world.py, runner/trial/control.py and filters.py) in the order the trial
(runner/trial/phases.py) calls the originals, tick by tick, on the simulated clock:

- plan: the same three IK solves as `plan_joint_targets`, and the joint-limit margins of `planned_targets`;
- approach and descend: the trial's joint-space moves (q̇ = gain·(q_goal − q), capped, in position or velocity
  mode) on the simulated arm, whose gripper is open (no contact, no deflection);
- grasp: the gripper closes, the fingers centre the valve (the grasp point), the arm holds still for
  GRIPPER_SETTLE_S while the contact deflects its compliant joints;
- correct: sense (arm advance, joint compliance Jᵀw/K one tick behind, the calibration offsets on the true
  joints, the valve's contact torque, the seeded sensor: bias, noise, saturation), the safety checks, the stop
  filter, the admittance policy, the law and eq. 20, the command and its limits, the stop rule and the budget.

Every condition runs on its own clock and noise stream: tick i of condition c is at i·period_ns (its own
rate), and it uses row i of `default_rng(trial.seed)`'s σ-scaled normals, as its `SimWrenchSensor` would.
Where a safety check trips, the reason is the scalar check's own message (`SafetyMonitor`, run on that
condition's values), so the two engines' reasons read the same.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers import kinematics as kin
from drivers.base import SensorHealth
from drivers.sim.arm import advance_batch, deflection_batch
from drivers.sim.valve import spin_angle_batch
from drivers.sim.world import (
    STATUS_SATURATED,
    SensorNoiseBatch,
    contact_batch,
    sensor_sample_batch,
    tool_in_valve_batch,
)
from protocols.schema import Protocol, Trial
from runner.trial.control import AdmittanceBatch, StepGeometryBatch, haptic_step_from_geometry_batch
from runner.trial.control import rate_per_beta_batch as _rate_per_beta
from runner.trial.filters import LowPassBatch
from runner.trial.phases import (
    GRIPPER_SETTLE_S,
    MOVE_GAIN_PER_S,
    MOVE_TOLERANCE_RAD,
    PLAN_MARGIN_RAD,
    SPEED_MARGIN,
    STOP_FILTER_CUTOFF_HZ,
    checked_joint_targets,
    grasp_poses,
    sensor_mount,
    valve_transform,
)
from runner.trial.safety import SafetyLimits, SafetyMonitor

from .metrics import condition_metrics

CONVERGED, NOT_CONVERGED, TRIPPED, ERROR = "converged", "not_converged", "tripped", "error"
OUTCOMES = (CONVERGED, NOT_CONVERGED, TRIPPED, ERROR)
NOISE_CHUNK = 256  # ticks of sensor noise drawn per condition at a time
MOVE_SAMPLES_GROUP = 64  # conditions whose moves' samples are checked at once (~2.3 MB for 765 ticks)
# The controller-state fields the batch engine records when asked (the names of the log's /controller/state)
TRACE_FIELDS = ("t_s", "theta_rad", "n1", "n2", "tau_x_nm", "tau_y_nm", "beta", "V", "V_dot",
                "tau_radius_filtered_nm", "correction_rate_rad_s")  # fmt: skip


FAST_HINT = ("the fast extra is not installed: pip install -e '.[fast]' (numba) runs the batch engine's ticks "
             "compiled, several times faster")
KERNEL_ENV = "VALVE_SWEEP_KERNEL"  # "numpy": the numpy ticks even where numba is installed (for comparisons)


def kernel_available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def kernel_name() -> str:
    """The batch engine's ticks here: "numba" (compiled) or "numpy"."""
    if os.environ.get(KERNEL_ENV, "").strip().lower() == "numpy":
        return "numpy"
    return "numba" if kernel_available() else "numpy"


class EngineError(ValueError):
    """A protocol the batch engine does not model (the message says what, and to use --engine trial)."""


@dataclass
class BatchOutput:
    rows: list[dict]
    traces: list[dict[str, np.ndarray]] | None = None  # per condition, when recorded


def check_batchable(protocol: Protocol) -> None:
    """Raise EngineError for what the batch engine does not model."""
    if protocol.sim.sensor_rate_hz != 0.0:
        raise EngineError(f"sim.sensor_rate_hz = {protocol.sim.sensor_rate_hz:g}: the batch engine draws one sensor "
                          "sample per control tick (sim.sensor_rate_hz = 0); use --engine trial")  # fmt: skip
    if not sensor_mount(protocol).is_identity:
        raise EngineError("sensor: the batch engine models a sensor at the valve frame (identity mount); "
                          "use --engine trial")  # fmt: skip


def outcome_of(status: str, reason: str, converged: bool) -> str:
    """A trial's status (finished / aborted / failed) and convergence as a sweep outcome."""
    if status == "failed" or reason.startswith("planning:"):
        return ERROR
    if status == "aborted":
        return TRIPPED
    return CONVERGED if converged else NOT_CONVERGED


def _row(protocol: Protocol, status: str, reason: str, t_s, radius, n_norm, theta, peak_tau, peak_rate) -> dict:
    m = condition_metrics(protocol, t_s, radius, n_norm, theta, peak_tau, peak_rate)
    outcome = outcome_of(status, reason, math.isfinite(m["convergence_time_s"]))
    if outcome != CONVERGED:
        m["convergence_time_s"] = math.nan
    if outcome == NOT_CONVERGED and not reason:
        reason = "‖τ_xy‖ did not stay below the threshold for the hold"
    return {"outcome": outcome, "reason": "" if outcome == CONVERGED else reason, **m}


# -- the trial engine ----------------------------------------------------------------------------------


def run_trials(items: Sequence[tuple[Protocol, Trial]], *, log_dir: Path | None = None) -> BatchOutput:
    """Each condition through the per-trial dry run (`valve run --sim`'s code), its row from its log. The logs
    go to `log_dir` when given (one `<trial_id>.mcap` each), else to a temporary directory."""
    from analysis.load import load_log
    from analysis.metrics import correction_phase
    from protocols import record
    from runner.lab.session import run_sim_trial

    rows, traces = [], []
    with tempfile.TemporaryDirectory(prefix="valve-sweep-") as tmp:
        out = Path(log_dir) if log_dir is not None else Path(tmp)
        for protocol, trial in items:
            result = run_sim_trial(protocol, trial, str(out))
            log = load_log(Path(result.path), topics=(record.CONTROLLER_STATE, record.EVENTS))
            state, _ = correction_phase(log.frame(record.CONTROLLER_STATE), log.frame(record.EVENTS))
            trace = {f: state[f].to_numpy(dtype=float) if f in state.columns else np.zeros(0) for f in TRACE_FIELDS}
            empty = len(trace["t_s"]) == 0
            peaks = (math.nan, math.nan) if empty else (np.max(np.hypot(trace["tau_x_nm"], trace["tau_y_nm"])),
                                                        np.max(trace["correction_rate_rad_s"]))  # fmt: skip
            rows.append(_row(protocol, result.status, result.reason, trace["t_s"], trace["tau_radius_filtered_nm"],
                             np.hypot(trace["n1"], trace["n2"]), trace["theta_rad"], *peaks))  # fmt: skip
            traces.append(trace)
    return BatchOutput(rows, traces)


# -- the batch engine ----------------------------------------------------------------------------------


def _col(values) -> np.ndarray:
    return np.asarray(values, dtype=float)


class _Params:
    """Every per-condition number the trial reads from its protocol and trial, as arrays (batch last)."""

    def __init__(self, items: Sequence[tuple[Protocol, Trial]]) -> None:
        ps = [p for p, _ in items]
        self.protocols = ps
        self.trials = [t for _, t in items]
        self.n = len(ps)
        c = [p.controller for p in ps]
        self.period_ns = np.array([round(1e9 / x.rate_hz) for x in c], dtype=np.int64)
        self.dt = self.period_ns * 1e-9  # FixedRateLoop.period_s
        self.rate_hz = _col([x.rate_hz for x in c])
        self.duration_s = _col([x.duration_s for x in c])
        self.stop_radius = _col([x.stop.torque_radius_nm for x in c])
        self.stop_hold = _col([x.stop.hold_s for x in c])
        self.stop_min = _col([x.stop.min_duration_s for x in c])
        self.beta = _col([x.beta for x in c])
        self.beta_max = _col([x.beta_max for x in c])
        self.rate_limited = np.array([x.admittance == "rate-limited" for x in c])
        self.spin = _col([x.spin_rate_rad_s for x in c])
        self.max_rate = np.radians(_col([p.safety.max_correction_rate_deg_s for p in ps]))
        self.tool = _col([p.arm.tool_offset_m for p in ps])
        self.position_mode = np.array([p.arm.command_mode == "position" for p in ps])
        self.move_cap = _col([min(p.arm.max_joint_speed_rad_s, p.safety.max_joint_speed_rad_s) for p in ps])
        # SimArm.speed_cap_rad_s per joint: (7, N)
        arm_speed = _col([p.arm.max_joint_speed_rad_s for p in ps])
        self.arm_cap = np.minimum(kin.JOINT_SPEED_LIMITS_RAD_S[:, None], arm_speed)
        self.max_torque = _col([p.safety.max_torque_nm for p in ps])
        self.max_correction_deg = _col([p.safety.max_correction_deg for p in ps])
        self.max_joint_speed = _col([p.safety.max_joint_speed_rad_s for p in ps])
        s = [p.sim for p in ps]
        self.contact = {"k_n_per_m": _col([x.k_n_per_m for x in s]), "r_g_m": _col([x.r_g_m for x in s]),
                        "r_v_m": _col([x.r_v_m for x in s]), "capture_radius_m": np.full(self.n, 0.03)}  # fmt: skip
        self.stiffness = _col([x.joint_stiffness_nm_per_rad for x in s])
        self.offsets = np.radians(_col([x.calibration_offsets_deg for x in s])).T  # (7, N)
        self.sigma = _col([[x.force_noise_n] * 3 + [x.torque_noise_nm] * 3 for x in s])  # (N, 6)
        self.bias = _col([[*x.force_bias_n, *x.torque_bias_nm] for x in s]).T  # (6, N)
        self.limit = _col([[x.saturation_force_n] * 3 + [x.saturation_torque_nm] * 3 for x in s]).T
        self.t_valve = np.stack([valve_transform(t.valve.position_m, t.valve.rpy_deg) for t in self.trials], axis=-1)
        self.valve_rows = np.ascontiguousarray(self.t_valve[:3])  # (3, 4, N)
        self.seeds = [t.seed for t in self.trials]

    def limits(self, i: int) -> SafetyLimits:
        sf = self.protocols[i].safety
        return SafetyLimits(max_torque_nm=sf.max_torque_nm, max_correction_deg=sf.max_correction_deg,
                            max_joint_speed_rad_s=sf.max_joint_speed_rad_s, max_overrun_streak=sf.max_overrun_streak,
                            joint_margin_rad=PLAN_MARGIN_RAD)  # fmt: skip


class _Ends:
    """How each condition ended: status ("" while it runs), reason, at which step."""

    def __init__(self, n: int) -> None:
        self.status = [""] * n
        self.reason = [""] * n
        self.done = np.zeros(n, dtype=bool)

    def end(self, i: int, status: str, reason: str) -> None:
        if not self.done[i]:
            self.status[i], self.reason[i] = status, reason
            self.done[i] = True


def _plan(prm: _Params, ends: _Ends) -> tuple[np.ndarray, np.ndarray]:
    """`plan_joint_targets` and `planned_targets`' margins for every condition: (q_pre, q_grasp) (7, N)."""
    home = np.repeat(kin.HOME_Q_RAD[:, None], prm.n, axis=1)
    each = list(zip(prm.protocols, prm.trials, prm.t_valve.transpose(2, 0, 1), strict=True))
    down = np.stack([t @ kin.transform(np.eye(3), [0, 0, -p.arm.approach_offset_m]) for p, _, t in each], axis=-1)
    poses = [grasp_poses(p, tr, t, (0.0, p.arm.approach_offset_m)) for p, tr, t in each]
    grasp, pre = (np.stack([pose[k] for pose in poses], axis=-1) for k in (0, 1))
    aligned, ok1 = kin.inverse_kinematics_batch(down, home, prm.tool)
    q_grasp, ok2 = kin.inverse_kinematics_batch(grasp, aligned, prm.tool)
    q_pre, ok3 = kin.inverse_kinematics_batch(pre, q_grasp, prm.tool)
    ok = ok1 & ok2 & ok3
    ok &= kin.joint_limit_violations_batch(q_pre, margin_rad=PLAN_MARGIN_RAD) < 0
    ok &= kin.joint_limit_violations_batch(q_grasp, margin_rad=PLAN_MARGIN_RAD) < 0
    for i in np.flatnonzero(~ok):  # the scalar planner says why, in the trial's own words
        p, t = prm.protocols[i], prm.trials[i]
        try:
            q_p, q_g = checked_joint_targets(p, t, kin.HOME_Q_RAD)
        except ValueError as exc:
            ends.end(int(i), "aborted", f"planning: {exc}")
        else:  # the batch solver disagrees with the scalar one (not seen): take the scalar's answer
            q_pre[:, i], q_grasp[:, i] = q_p, q_g
    return q_pre, q_grasp


def _sensor_reason(i: int, prm: _Params, monitor: SafetyMonitor, saturated: bool, torque: np.ndarray) -> str | None:
    """`SafetyMonitor.check_sensor`'s answer for condition i's sample (a saturated sample's status is not ok)."""
    if saturated:
        return f"wrench sensor: sensor status 0x{STATUS_SATURATED:08x} (saturation)"
    return monitor.check_sensor(SensorHealth(True, 0.0), tuple(torque.tolist()))


def _sensor_trips(v: np.ndarray, saturated: np.ndarray, prm: _Params) -> np.ndarray:
    """Where `check_sensor` trips, for samples v (6, N): saturation, a non-finite or too large torque."""
    t = v[3:]
    bad = saturated | ~np.isfinite(t).all(axis=0)
    return bad | (np.abs(t).max(axis=0) > prm.max_torque)


def _moves(prm: _Params, ends: _Ends, noise: SensorNoiseBatch, q_pre, q_grasp, kernel: str = "numpy"):
    """Approach and descend (runner.trial.phases._TrialRun.move) for every condition, on the simulated clock,
    with the sensor's checks on its samples (bias and noise alone: the gripper is open). Returns the arm's
    joints, the commanded joints and the first tick after the moves, per condition. `kernel`: "numba" moves
    through kernel.move_loop (the same numbers), "numpy" through `_move_loop`."""
    if kernel == "numba":
        from .kernel import move_loop
    else:
        move_loop = _move_loop
    q_t, q_cmd, qd_cmd, end_tick, trip_tick = move_loop(prm, ends, q_pre, q_grasp)
    _move_samples(prm, ends, noise, end_tick, trip_tick)
    return q_t, q_cmd, qd_cmd, end_tick + 1


def _move_loop(prm: _Params, ends: _Ends, q_pre, q_grasp):
    """The moves' ticks for every condition in lockstep; ends the conditions that trip. Returns the arm's
    joints, the command and its velocity, and each condition's last move tick and the tick it tripped at."""
    n = prm.n
    q_t = np.repeat(kin.HOME_Q_RAD[:, None], n, axis=1)
    q_cmd = q_t.copy()
    qd_cmd = np.zeros((7, n))
    has_goal = np.zeros(n, dtype=bool)  # position goal set (after the first command)
    phase = np.where(ends.done, 2, 0)
    goals = (q_pre, q_grasp)
    goal = q_pre.copy()
    limit = prm.move_cap * SPEED_MARGIN
    timeout = np.full(n, np.inf)
    start_t = np.full(n, np.nan)
    end_tick = np.zeros(n, dtype=np.int64)
    trip_tick = np.full(n, np.iinfo(np.int64).max)
    names = ("approach", "descend")
    g = 0
    while (phase < 2).any():
        act = phase < 2
        t_s = (g * prm.period_ns) * 1e-9
        dt = prm.dt if g > 0 else np.zeros(n)
        moved = advance_batch(q_t, dt, goal=q_cmd, qd_cmd=qd_cmd, cap_rad_s=prm.arm_cap,
                              position_mode=prm.position_mode & has_goal)  # fmt: skip
        q_t = np.where(act, moved, q_t)
        err = goal - q_t
        first = act & np.isnan(start_t)  # a move's first tick: its timeout from this measurement, as the trial's
        start_t = np.where(first, t_s, start_t)
        timeout = np.where(first, 3.0 * np.abs(err).max(axis=0) / limit + 3.0, timeout)
        conv = np.abs(err).max(axis=0) < MOVE_TOLERANCE_RAD
        late = act & ~conv & (t_s - start_t > timeout)
        for i in np.flatnonzero(late):
            trip_tick[i] = min(trip_tick[i], g)
            ends.end(int(i), "aborted", f"{names[phase[i]]}: the arm did not reach its target in {timeout[i]:.1f} s")
        act &= ~late
        qd = np.where(conv, 0.0, np.minimum(np.maximum(MOVE_GAIN_PER_S * err, -limit), limit))
        q_next = q_cmd + qd * prm.dt
        beyond = act & (kin.joint_limit_violations_batch(q_next, margin_rad=PLAN_MARGIN_RAD) >= 0)
        for i in np.flatnonzero(beyond):
            trip_tick[i] = min(trip_tick[i], g)
            ends.end(int(i), "aborted", SafetyMonitor(prm.limits(int(i))).check_position(q_next[:, i]) or "")
        act &= ~beyond
        q_cmd = np.where(act, q_next, q_cmd)
        qd_cmd = np.where(act, qd, qd_cmd)
        has_goal |= act
        finished = act & conv
        for i in np.flatnonzero(finished):
            phase[i] += 1
            if phase[i] == 1:  # descend, from the next tick
                goal[:, i] = goals[1][:, i]
                start_t[i] = np.nan
            else:
                end_tick[i] = g
        phase = np.where(ends.done, 2, phase)
        g += 1
    return q_t, q_cmd, qd_cmd, end_tick, trip_tick


def _move_samples(prm: _Params, ends: _Ends, noise: SensorNoiseBatch, end_tick, trip_tick) -> None:
    """The sensor's samples of the moves (one per tick, ticks 0..end, the gripper open: bias and noise alone);
    a trip there comes first (sense runs before a tick's command). `SimWrenchSensor`'s samples and
    `check_sensor`'s tests, for MOVE_SAMPLES_GROUP conditions at a time."""
    never = np.iinfo(np.int64).max
    ran = ~(ends.done & (trip_tick == never))  # where the plan failed nothing ran
    counts = np.where(ran, np.minimum(end_tick, trip_tick) + 1, 0)
    for g0 in range(0, prm.n, MOVE_SAMPLES_GROUP):
        cols = np.arange(g0, min(prm.n, g0 + MOVE_SAMPLES_GROUP))
        lim = prm.limit[:, cols].T[:, None, :]  # (conditions, 1, 6)
        v = (0.0 + prm.bias[:, cols].T[:, None, :]) + noise.rows_padded(cols, counts[cols])  # zeros past the counts
        # Which conditions may trip, over all their samples at once (a sample that trips is saturated, not finite
        # or has a torque past the limit, so it is caught here); then sample by sample for those alone
        a = np.abs(v)
        maybe = (a >= lim).any(axis=(1, 2)) | ~np.isfinite(v).all(axis=(1, 2))
        maybe |= a[..., 3:].max(axis=(1, 2), initial=0.0) > prm.max_torque[cols]
        for j in np.flatnonzero(maybe).tolist():
            i, vi, li = int(cols[j]), v[j, : counts[cols[j]]], lim[j]
            sat = (np.abs(vi) >= li).any(axis=1)
            t = np.clip(vi, -li, li)[:, 3:]
            hits = np.flatnonzero(sat | ~np.isfinite(t).all(axis=1) | (np.abs(t).max(axis=1) > prm.max_torque[i]))
            if hits.size:
                k = int(hits[0])
                ends.done[i] = False  # this trip comes before (or instead of) the one recorded
                ends.end(i, "aborted", _sensor_reason(i, prm, SafetyMonitor(prm.limits(i)), bool(sat[k]), t[k]) or "")


class NoiseBlocks:
    """Every condition's sensor noise for the grasp and correction ticks, drawn NOISE_CHUNK ticks at a time."""

    def __init__(self, noise: SensorNoiseBatch, n: int) -> None:
        self._noise, self._columns = noise, np.arange(n)
        self._buf, self._at = np.empty((0, 6, n)), 0

    def at(self, s: int) -> np.ndarray:
        """Tick s's rows (6, N); s counts up from 0, one tick at a time."""
        return self.chunk(s)[0][s - self._at]

    def chunk(self, s: int) -> tuple[np.ndarray, int]:
        """The chunk holding tick s, (ticks, 6, N), and its first tick; s counts up from 0 (a chunk at a time
        or a tick at a time: the same draws)."""
        if s - self._at >= self._buf.shape[0]:
            self._buf, self._at = self._noise.block(NOISE_CHUNK, self._columns), s
        return self._buf, self._at


def run_batch(items: Sequence[tuple[Protocol, Trial]], *, record: bool = False,
              kernel: str | None = None) -> BatchOutput:  # fmt: skip
    """Simulate the conditions `items` (protocol, trial) in lockstep; one row each (and traces, if `record`).
    `kernel`: "numba" (kernel.py, the `fast` extra) or "numpy" for the grasp and correction ticks; default:
    numba where it is installed (`kernel_name`)."""
    for p, _ in items:
        check_batchable(p)
    prm = _Params(items)
    n = prm.n
    ends = _Ends(n)
    noise = SensorNoiseBatch(prm.seeds, prm.sigma)
    q_pre, q_grasp = _plan(prm, ends)
    kernel = kernel or kernel_name()
    q_t, q_cmd, qd_cmd, first_tick = _moves(prm, ends, noise, q_pre, q_grasp, kernel)
    if kernel == "numba":
        from .kernel import grasp_and_correct

        return grasp_and_correct(prm, ends, noise, q_t, q_cmd, qd_cmd, first_tick, record)
    return _grasp_and_correct(prm, ends, noise, q_t, q_cmd, qd_cmd, first_tick, record)


def _pick(mask: np.ndarray, full: bool, new: np.ndarray, old: np.ndarray) -> np.ndarray:
    """new where mask, old elsewhere (`full`: the mask is all true, new as it is)."""
    return new if full else np.where(mask, new, old)


def _grasp_and_correct(prm, ends, noise, q_t, q_cmd, qd_cmd, first_tick, record):
    n = prm.n
    rows_v = prm.valve_rows
    grasp_steps = math.ceil(GRIPPER_SETTLE_S / float(prm.dt.min())) + 2
    correct_steps = int(np.max(np.floor((prm.duration_s + 1e-9) / prm.dt))) + 2
    steps = grasp_steps + correct_steps
    t_end_grasp = ((first_tick * prm.period_ns) * 1e-9) + GRIPPER_SETTLE_S
    in_grasp = ~ends.done
    in_correct = np.zeros(n, dtype=bool)
    alive = ~ends.done
    d = np.zeros((7, n))  # the joints' deflection
    m = np.zeros((3, n))  # the torque the arm takes from the contact (base frame), from the last evaluation
    grasp_point = np.zeros((3, n))
    lowpass = LowPassBatch(STOP_FILTER_CUTOFF_HZ, prm.rate_hz)
    adm = AdmittanceBatch(prm.rate_limited, prm.beta, prm.beta_max, prm.max_rate)
    solver = kin.DlsSolverBatch()
    z_ref = np.zeros((3, n))
    n_ref = np.zeros((2, n))
    t_start = np.full(n, np.nan)
    below_since = np.full(n, np.nan)
    theta_u = np.full(n, np.nan)
    first_logged = np.full(n, -1, dtype=np.int64)
    last_logged = np.full(n, -1, dtype=np.int64)
    # What the rows need, per tick (the peaks are kept as they go, the times are the ticks'); `record`: every
    # field of the log's /controller/state, for comparisons
    fields = (*TRACE_FIELDS, "n_norm") if record else ("theta_rad", "tau_radius_filtered_nm", "n_norm")
    trace = {f: np.full((steps, n), np.nan) for f in fields}
    peak_tau = np.full(n, -np.inf)
    peak_rate = np.full(n, -np.inf)
    blocks = NoiseBlocks(noise, n)
    monitors: dict[int, SafetyMonitor] = {}
    cos_limit = np.cos(np.radians(prm.max_correction_deg))
    zeros = np.zeros(n)
    stop_enabled = prm.stop_radius > 0.0
    any_velocity = not prm.position_mode.all()
    nobody = np.zeros(n, dtype=bool)
    for s in range(steps):
        if not alive.any():
            break
        g = first_tick + s
        t_s = (g * prm.period_ns) * 1e-9
        act = alive
        full = bool(act.all())
        # sense: the arm moves toward its goal, its true joints deflect under the last contact torque
        q_t = _pick(act, full, advance_batch(q_t, prm.dt, goal=q_cmd, qd_cmd=qd_cmd, cap_rad_s=prm.arm_cap,
                                             position_mode=prm.position_mode), q_t)  # fmt: skip
        axes, _, cols, p = kin.chain_batch((q_t + prm.offsets) + d, prm.tool)
        d_new = deflection_batch(axes, m, prm.stiffness)
        q_meas = q_t + d_new
        if s == 0:  # the fingers close on the first grasp tick: they centre the valve where the tool is
            grasp_point = tool_in_valve_batch(cols, p, rows_v)[2]
        force, tau, m_new, _, _ = contact_batch(cols, p, rows_v, grasp_point, prm.contact)
        v, sat = sensor_sample_batch(np.concatenate([force, tau]), prm.bias, blocks.at(s), prm.limit)
        torque = v[3:]
        q_bad = ~np.isfinite(q_meas).all(axis=0)
        tripped = act & (q_bad | _sensor_trips(v, sat, prm))
        if tripped.any():
            for i in np.flatnonzero(tripped):
                mon = monitors.setdefault(int(i), SafetyMonitor(prm.limits(int(i))))
                reason = ("arm reports non-finite joint positions" if q_bad[i]
                          else _sensor_reason(int(i), prm, mon, bool(sat[i]), torque[:, i]))  # fmt: skip
                ends.end(int(i), "aborted", reason or "")
            act = act & ~tripped
            full = False
        d = _pick(act, full, d_new, d)
        m = _pick(act, full, m_new, m)
        grasping = act & in_grasp
        cor = act & in_correct
        if cor.any():
            cfull = full and bool(in_correct.all())
            first = cor & np.isnan(t_start)
            any_first = bool(first.any())
            if any_first:
                t_start = np.where(first, t_s, t_start)
            t_c = t_s - t_start
            tx, ty = torque[0], torque[1]
            fxy = lowpass(np.stack([tx, ty]), cor)
            radius = np.hypot(fxy[0], fxy[1])
            tau_xy = np.hypot(tx, ty)
            beta = adm.beta(tau_xy, radius, cor)
            geo = StepGeometryBatch(q_meas, rows_v, prm.tool)
            if not geo.facing.all():
                for i in np.flatnonzero(cor & ~geo.facing):
                    ends.end(int(i), "failed", f"ValueError: tool axis has z_V component {geo.gv[2, 2, i]:.3g}: "
                             "the gripper does not face the valve")  # fmt: skip
                cor &= geo.facing
                cfull = False
            rpb = _rate_per_beta(geo.n1, geo.n2, tx, ty, zeros)
            beta = adm.limit(beta, rpb, cor)
            _, qd, v_lyap, v_dot = haptic_step_from_geometry_batch(geo, tx, ty, rows_v, beta=beta, spin_rate=prm.spin,
                                                                   solver=solver)  # fmt: skip
            sq = np.sqrt(geo.n1 * geo.n1 + geo.n2 * geo.n2 + 1.0)
            axis = np.stack([geo.n1 / sq, geo.n2 / sq, 1.0 / sq])  # safety._axis
            if any_first:
                z_ref = np.where(first, axis, z_ref)
                n_ref = np.where(first, np.stack([geo.n1, geo.n2]), n_ref)
            cos = axis[0] * z_ref[0] + axis[1] * z_ref[1] + axis[2] * z_ref[2]
            # check_correction, check_command, check_position: cheap tests that let every safe condition
            # through; the scalar checks decide the rest (and word the reasons)
            suspect = cor & ~(cos > cos_limit + 1e-12)
            speed = np.abs(qd).max(axis=0)
            fast = cor & ~(speed <= prm.max_joint_speed)
            q_next = q_cmd + qd * prm.dt
            beyond = cor & (kin.joint_limit_violations_batch(q_next, margin_rad=PLAN_MARGIN_RAD) >= 0)
            over_cap = (cor & ~prm.position_mode & (np.abs(qd) > prm.arm_cap + 1e-12).any(axis=0) if any_velocity
                        else nobody)  # velocity mode: SimArm refuses a speed past its cap  # fmt: skip
            trips = np.zeros(n, dtype=bool)
            if (suspect | fast | beyond | over_cap).any():
                for i in np.flatnonzero(suspect | fast | beyond | over_cap).tolist():
                    reason, status = _command_checks(i, prm, monitors, n_ref[:, i], (geo.n1[i], geo.n2[i]), qd[:, i],
                                                     q_next[:, i])  # fmt: skip
                    if reason:
                        ends.end(i, status, reason)
                        trips[i] = True
                cfull = cfull and not trips.any()
            ok = cor & ~trips
            q_cmd = _pick(ok, cfull, q_next, q_cmd)
            qd_cmd = _pick(ok, cfull, qd, qd_cmd)
            # what the log's /controller/state gets for this tick
            gv = geo.gv
            _, _, theta = spin_angle_batch(gv[0, 0], gv[1, 0], gv[2, 0], gv[0, 2], gv[1, 2],
                                           np.where(geo.facing, gv[2, 2], 1.0))  # fmt: skip
            theta_u = theta_u + _remainder_2pi(theta - theta_u)
            if any_first:
                theta_u = np.where(first, theta, theta_u)
            rate = beta * rpb
            values = {"t_s": t_s, "theta_rad": theta_u, "n1": geo.n1, "n2": geo.n2, "tau_x_nm": tx, "tau_y_nm": ty,
                      "beta": beta, "V": v_lyap, "V_dot": v_dot, "tau_radius_filtered_nm": radius,
                      "correction_rate_rad_s": rate, "n_norm": np.hypot(geo.n1, geo.n2)}  # fmt: skip
            for f in fields:
                trace[f][s] = values[f] if cfull else np.where(ok, values[f], np.nan)
            peak_tau = _pick(ok, cfull, np.maximum(peak_tau, tau_xy), peak_tau)
            peak_rate = _pick(ok, cfull, np.maximum(peak_rate, rate), peak_rate)
            if any_first:
                first_logged = np.where(ok & (first_logged < 0), s, first_logged)
            last_logged = _pick(ok, cfull, np.full(n, s), last_logged)
            # the stop rule, then the correction budget
            ended = ok & (t_c + prm.dt > prm.duration_s + 1e-9)
            if stop_enabled.any():
                below = radius < prm.stop_radius
                since = np.where(below, np.where(np.isnan(below_since), t_c, below_since), np.nan)
                below_since = _pick(ok, cfull, since, below_since)
                ended |= ok & stop_enabled & ~np.isnan(below_since) & (t_c - below_since >= prm.stop_hold) & (
                    t_c >= prm.stop_min)
            if ended.any():
                for i in np.flatnonzero(ended):
                    ends.end(int(i), "finished", "")
        # the grasp ends after the tick at which its time is up; the correction starts on the next tick
        if grasping.any():
            settled = grasping & (t_s >= t_end_grasp)
            in_grasp &= ~settled
            in_correct |= settled
        alive = ~ends.done
    return _rows(prm, ends, trace, fields, first_logged, last_logged, first_tick, peak_tau, peak_rate, record)


def _rows(prm, ends, trace, fields, first_logged, last_logged, first_tick, peak_tau, peak_rate, record):
    """Each condition's row (and its trace, if `record`) from the loop's per-tick trace (steps, N) per field."""
    rows, traces = [], []
    for i in range(prm.n):
        a, b = first_logged[i], last_logged[i]
        sel = slice(a, b + 1) if a >= 0 else slice(0, 0)
        tr = {f: trace[f][sel, i] for f in fields}
        t_i = ((first_tick[i] + np.arange(a, b + 1)) * prm.period_ns[i]) * 1e-9 if a >= 0 else np.zeros(0)
        status = ends.status[i] or "failed"
        peaks = (peak_tau[i], peak_rate[i]) if a >= 0 else (math.nan, math.nan)
        rows.append(_row(prm.protocols[i], status, ends.reason[i], t_i, tr["tau_radius_filtered_nm"], tr["n_norm"],
                         tr["theta_rad"], *peaks))  # fmt: skip
        if record:
            traces.append(tr)
    return BatchOutput(rows, traces if record else None)


def _command_checks(i: int, prm: _Params, monitors: dict, n_ref, n, qd: np.ndarray, q_next: np.ndarray):
    """The trial's checks after the law, in its order, for condition i: (reason, status) or ("", "")."""
    mon = monitors.setdefault(i, SafetyMonitor(prm.limits(i)))
    mon.set_reference_axis((float(n_ref[0]), float(n_ref[1])))
    reason = mon.check_correction((float(n[0]), float(n[1]))) or mon.check_command(qd) or mon.check_position(q_next)
    if reason:
        return reason, "aborted"
    if not prm.position_mode[i]:  # SimArm.send_joint_velocities refuses a speed past its cap: the trial fails
        over = np.abs(qd) > prm.arm_cap[:, i] + 1e-12
        if over.any():
            j = int(np.argmax(over))
            return (f"JointLimitError: joint {j + 1} speed {math.degrees(qd[j]):.1f}°/s exceeds the cap "
                    f"{math.degrees(prm.arm_cap[j, i]):.1f}°/s; command not sent"), "failed"  # fmt: skip
    return "", ""


_TWO_PI = 2.0 * math.pi


def _remainder_2pi(x: np.ndarray) -> np.ndarray:
    """math.remainder(x, 2π) on arrays, exactly: fmod is exact, and so is the one subtraction (Sterbenz)."""
    r = np.fmod(x, _TWO_PI)
    return np.where(r > math.pi, r - _TWO_PI, np.where(r < -math.pi, r + _TWO_PI, r))
