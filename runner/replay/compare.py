"""Replay a trial log: today's trial code on the log's recorded inputs, its commands compared with the logged ones.

`replay_log` reads the log (runner/log/tape.py), rebuilds its protocol and trial, and runs the unchanged trial
(runner/trial/phases.run_trial) on the replay drivers (drivers/replay.py), which serve the recorded joint states,
wrench samples and tick times on the log's own clock. The trial writes into a `Recorder` instead of a file; every
tick's /robot/joint_command, /controller/state and /loop/timing is then compared with the log's, field by field:
- regression (no overrides): the same inputs must give the same commands. A log *differs* when a field differs
  by more than the tolerance (rad/s for the joint speeds; the same number, in each field's unit, elsewhere), a
  non-numeric field differs (the command mode, the tick index, an overrun), one side has a message the other has
  not, or the trial ends otherwise than the log says;
- what-if (overrides, e.g. controller.beta=0.3): the same measurements through another controller, open loop (the
  arm did not follow the recomputed commands), so differences are the answer, not a failure.

docs/replay.md explains what is compared, the tolerance, and why on every clock the match is exact.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from drivers.replay import ReplayDevices, ReplayEnd, replay_devices
from drivers.wrench import SensorMountFrame
from protocols import record
from protocols.schema import Protocol, Trial
from runner.lab.operator import Answer
from runner.log.tape import LogRefused, RecordedTrial, read_trial_log
from runner.trial.phases import ABORTED, FINISHED, TrialSetup, run_trial, sensor_mount, valve_transform

DEFAULT_TOLERANCE_RAD_S = 1e-9
REGRESSION, WHAT_IF = "regression", "what-if"
COMPARED_TOPICS = (record.JOINT_COMMAND, record.CONTROLLER_STATE, record.LOOP_TIMING)
_EXACT_FIELDS = {record.JOINT_COMMAND: ("mode",), record.LOOP_TIMING: ("tick", "overrun")}

__all__ = ["DEFAULT_TOLERANCE_RAD_S", "Difference", "LogRefused", "Recorder", "Refused", "ReplayReport", "replay_log",
           "replay_logs"]


@dataclass(frozen=True)
class Difference:
    """Where the replay first departs from the log."""

    tick: int
    t_s: float
    phase: str
    topic: str
    field: str  # "qd_rad_s[6]", "mode", or "" when a whole message is missing on one side
    logged: Any
    replayed: Any

    def describe(self) -> str:
        where = f"tick {self.tick} (t {self.t_s:.3f} s, {self.phase or 'no phase'}): {self.topic}"
        if not self.field:
            return f"{where}: logged {self.logged}, replay {self.replayed}"
        gap = ""
        if _is_number(self.logged) and _is_number(self.replayed):
            gap = f" (|Δ| {abs(float(self.logged) - float(self.replayed)):.3g})"
        return f"{where} {self.field}: logged {_show(self.logged)}, replay {_show(self.replayed)}{gap}"


@dataclass
class ReplayReport:
    path: Path
    trial_id: str
    mode: str  # REGRESSION or WHAT_IF
    overrides: tuple[str, ...]
    tolerance_rad_s: float
    ticks_logged: int
    ticks_compared: int  # ticks both the log and the replay reached
    commands_compared: int  # of them, those with a joint command on both sides
    max_command_diff_rad_s: float  # the largest |Δq̇| of any joint over the commands compared
    max_diff: dict[str, float]  # "topic field" -> the largest |Δ| over the ticks compared
    first_difference: Difference | None
    logged_ending: str
    replay_ending: str
    truncated: bool
    notes: list[str]
    wall_s: float  # what the replay took
    recorder: Recorder | None = None  # the recomputed messages (for --out)
    recorded: RecordedTrial | None = None
    written: tuple[Path, ...] = ()  # the files replay_to wrote

    @property
    def differs(self) -> bool:
        """A regression failure (never for a what-if, whose differences are its answer)."""
        return self.mode == REGRESSION and self.first_difference is not None


class Recorder:
    """What the trial writes, kept in memory by tick: the trial log's interface (write, event, flush, finish, abort)."""

    def __init__(self, devices: ReplayDevices, path: Path) -> None:
        self._clock = devices.clock
        self.path = path
        self.by_tick: dict[str, dict[int, dict[str, Any]]] = {t: {} for t in COMPARED_TOPICS}  # topic -> tick -> msg
        self.outcome: dict[str, Any] | None = None

    def write(self, topic: str, log_time_ns: int, msg: dict[str, Any]) -> None:
        k = self._clock.tick
        if topic in self.by_tick:
            self.by_tick[topic][k] = msg

    def event(self, log_time_ns: int, t_s: float, kind: str, phase: str, text: str) -> None:
        pass  # events are not compared (a difference's phase is the log's, from its ticks)

    def flush(self) -> None:
        pass

    def finish(self, outcome: dict[str, Any]) -> Path:
        self.outcome = dict(outcome)
        return self.path

    def abort(self, reason: str) -> Path:
        if self.outcome is None:
            self.outcome = {"status": "failed", "reason": reason}
        return self.path


def replay_log(
    path: str | Path, *, tolerance_rad_s: float = DEFAULT_TOLERANCE_RAD_S, overrides: tuple[str, ...] = ()
) -> ReplayReport:
    """Replay one log (module doc). Raises LogRefused for a log that cannot be replayed, naming what is missing."""
    if not (math.isfinite(tolerance_rad_s) and tolerance_rad_s >= 0):
        raise ValueError(f"tolerance must be a finite number >= 0 rad/s, got {tolerance_rad_s!r}")
    wall0 = time.perf_counter()
    rec = read_trial_log(path)
    logged = rec.protocol()
    protocol, trial = rec.protocol(tuple(overrides)) if overrides else logged
    logged_rate = logged[0].controller.rate_hz
    if protocol.controller.rate_hz != logged_rate:
        raise rec.refuse(f"controller.rate_hz {protocol.controller.rate_hz}: the measurements were taken at "
                         f"{logged_rate} Hz, and a replay keeps the log's ticks")  # fmt: skip
    tape, notes = rec.tape()
    t_valve, mount = _valve_and_mount(rec, logged, protocol, trial, notes)
    devices = replay_devices(tape)
    recorder = Recorder(devices, rec.path)
    yes, note = rec.answer()
    setup = TrialSetup(
        protocol, trial, devices.arm, devices.sensor, devices.clock, recorder, t_valve, mount,
        stop_requested=devices.stop_requested, stop_reason=devices.stop_reason,
        confirm=lambda text: Answer(yes, note),
    )  # fmt: skip
    ending = ""
    try:
        result = run_trial(setup)
        ending = result.status + (f": {result.reason}" if result.reason else "")
    except ReplayEnd as exc:
        ending = f"end of the recorded inputs: {exc}"
    except Exception as exc:  # today's code failed on the recorded inputs: the comparison says where
        ending = f"failed: {type(exc).__name__}: {exc}"
    mode = WHAT_IF if overrides else REGRESSION
    served = devices.clock.tick + 1
    report = _compare(rec, recorder, served, tolerance_rad_s, mode, ending)
    report.overrides = tuple(overrides)
    report.notes = _merged(notes)
    if rec.dropped_ticks:
        report.notes.append(f"{rec.dropped_ticks} incomplete tick(s) at the end left out")
    report.wall_s = time.perf_counter() - wall0
    report.recorder, report.recorded = recorder, rec
    return report


def _merged(notes: list[str]) -> list[str]:
    """The 1.0 log's derivations in one note."""
    old = [n.removeprefix("1.0 log: ") for n in notes if n.startswith("1.0 log: ")]
    rest = [n for n in notes if not n.startswith("1.0 log: ")]
    return ([f"1.0 log: {'; '.join(old)}"] if old else []) + rest


def _valve_and_mount(rec: RecordedTrial, logged: tuple[Protocol, Trial], protocol, trial,
                     notes: list[str]) -> tuple[np.ndarray, SensorMountFrame]:  # fmt: skip
    """The valve pose and the sensor mount the trial used: as /trial/setup logged them, or (1.0) derived.

    Where the log's agree with what today's code derives from the logged protocol, they are derived from the
    protocol replayed (so an override of the valve position or the mount takes effect in a what-if)."""
    logged_pose, logged_mount = rec.valve_and_mount()
    logged_protocol, logged_trial = logged  # rec.protocol(): the protocol as the log recorded it
    derived_pose = valve_transform(logged_trial.valve.position_m, logged_trial.valve.rpy_deg)
    derived_mount = sensor_mount(logged_protocol)
    pose = valve_transform(trial.valve.position_m, trial.valve.rpy_deg)
    mount = sensor_mount(protocol)
    if logged_pose is None:
        notes.append("1.0 log: the valve pose and the sensor mount are derived from its protocol")
        return pose, mount
    if not np.array_equal(logged_pose, derived_pose):
        notes.append("the valve pose is the one the log recorded (today's code derives another from its protocol)")
        pose = logged_pose
    r_s, origin, sign = logged_mount
    same = (np.array_equal(r_s, derived_mount.rotation_sensor_in_valve)
            and np.array_equal(origin, derived_mount.origin_in_valve_m) and sign == derived_mount.sign)  # fmt: skip
    if not same:
        notes.append("the sensor mount is the one the log recorded (today's code derives another from its protocol)")
        mount = SensorMountFrame(r_s, origin, sign)
    return pose, mount


# Comparing ----------------------------------------------------------------------------------------------


def _compare(rec: RecordedTrial, recorder: Recorder, served: int, tol: float, mode: str, ending: str) -> ReplayReport:
    ticks = rec.ticks
    outcome = rec.outcome or {}
    if rec.truncated or not outcome:
        logged_ending = "truncated"
    else:
        logged_ending = outcome.get("status", "?") + (f": {outcome['reason']}" if outcome.get("reason") else "")
    failed_partial = outcome.get("status") == "failed" and ticks and not ticks[-1].complete
    candidates: list[Difference] = []
    max_diff: dict[str, float] = {}
    commands = 0

    def at(k: int, topic: str, field_: str, logged: Any, replayed: Any) -> Difference:
        return Difference(k, _tick_t_s(rec, k), ticks[k].phase, topic, field_, logged, replayed)

    compared = min(served, len(ticks))
    for topic in COMPARED_TOPICS:
        logged_by_tick = {t.index: t.outputs[topic] for t in ticks[:compared] if topic in t.outputs}
        replayed_by_tick = {k: m for k, m in recorder.by_tick[topic].items() if 0 <= k < compared}
        for k in sorted(set(logged_by_tick) ^ set(replayed_by_tick)):
            if k == len(ticks) - 1 and failed_partial and k not in logged_by_tick:
                continue  # the log's trial failed inside this tick: what it did not write is not compared
            here = k in logged_by_tick
            candidates.append(at(k, topic, "", "a message" if here else "none",
                                 "none" + _ended(recorder, ending) if here else "a message"))  # fmt: skip
            break
        both = sorted(set(logged_by_tick) & set(replayed_by_tick))
        if topic == record.JOINT_COMMAND:
            commands = len(both)
        first = _first_field_difference(topic, both, logged_by_tick, replayed_by_tick, tol, max_diff)
        if first is not None:
            candidates.append(at(*first))
    if served < len(ticks):  # the replay's trial ended before the log's
        k = served
        candidates.append(at(k, record.JOINT_STATE, "", f"tick {k} (and {len(ticks) - k - 1} more)",
                             "none" + _ended(recorder, ending)))  # fmt: skip
    ending_diff = _ending_difference(rec, recorder, ending, compared)
    if ending_diff is not None:
        candidates.append(ending_diff)
    first = min(candidates, key=lambda d: (d.tick, COMPARED_TOPICS.index(d.topic) if d.topic in COMPARED_TOPICS
                                           else len(COMPARED_TOPICS)), default=None)  # fmt: skip
    return ReplayReport(
        path=rec.path, trial_id=rec.trial_meta.get("trial_id", rec.stem), mode=mode, overrides=(),
        tolerance_rad_s=tol, ticks_logged=len(ticks), ticks_compared=compared, commands_compared=commands,
        max_command_diff_rad_s=max_diff.get(f"{record.JOINT_COMMAND} qd_rad_s", 0.0), max_diff=max_diff,
        first_difference=first, logged_ending=logged_ending, replay_ending=ending, truncated=rec.truncated,
        notes=[], wall_s=0.0,
    )  # fmt: skip


def _tick_t_s(rec: RecordedTrial, k: int) -> float:
    """Tick k's t_s on the loop's clock (from its log time where its /loop/timing is missing)."""
    ticks = rec.ticks
    if not 0 <= k < len(ticks):
        return float("nan")
    lt = ticks[k].outputs.get(record.LOOP_TIMING)
    if lt is not None:
        return float(lt["t_s"])
    lt0 = ticks[0].outputs.get(record.LOOP_TIMING)
    t0 = float(lt0["t_s"]) if lt0 is not None else 0.0
    return t0 + (ticks[k].log_time_ns - ticks[0].log_time_ns) * 1e-9


def _ended(recorder: Recorder, ending: str) -> str:
    return f" (the replay's trial ended: {ending})" if ending else ""


def _ending_difference(rec: RecordedTrial, recorder: Recorder, ending: str, compared: int) -> Difference | None:
    """A finished or aborted log's trial must end the same way, at the same tick, on replay."""
    outcome = rec.outcome
    if rec.truncated or outcome is None or "recovered_from" in outcome:
        return None
    status, reason = outcome.get("status", ""), outcome.get("reason", "")
    if status not in (FINISHED, ABORTED):
        return None  # failed: something outside the trial ended it where the inputs end
    got = recorder.outcome or {}
    if got.get("status") == status and got.get("reason", "") == reason:
        return None
    k = max(compared - 1, 0)
    phase = rec.ticks[k].phase if rec.ticks else ""
    logged = status + (f": {reason}" if reason else "")
    return Difference(k, _tick_t_s(rec, k), phase, "outcome", "status", logged, ending or str(got.get("status")))


def _first_field_difference(
    topic: str, ticks: list[int], logged: dict[int, dict], replayed: dict[int, dict], tol: float,
    max_diff: dict[str, float],
) -> tuple[int, str, str, Any, Any] | None:  # fmt: skip
    """(tick, topic, field, logged, replayed) of the first field beyond `tol`; fills max_diff per field."""
    if not ticks:
        return None
    fields = record.TOPICS[topic].fields
    exact = _EXACT_FIELDS.get(topic, ())
    best: tuple[int, int, str, Any, Any] | None = None  # (tick, field order, field, logged, replayed)
    for order, (name, schema) in enumerate(fields.items()):
        present = [k for k in ticks if name in logged[k]]
        if not present:
            continue  # an older log without this field
        if name in exact or schema.get("type") not in ("number", "array"):
            for k in present:
                a, b = logged[k][name], replayed[k].get(name)
                if a != b:
                    if best is None or (k, order) < best[:2]:
                        best = (k, order, name, a, b)
                    break
            continue
        a = _numbers([logged[k][name] for k in present])
        b = _numbers([replayed[k].get(name) for k in present])
        if a.shape != b.shape:  # a field of another length (a changed record format)
            k = present[0]
            if best is None or (k, order) < best[:2]:
                best = (k, order, name, f"shape {a.shape[1:]}", f"shape {b.shape[1:]}")
            continue
        gap = np.abs(a - b)
        gap[np.isnan(a) & np.isnan(b)] = 0.0  # NaN on both sides (null in the JSON) is the same value
        gap[np.isnan(gap)] = np.inf  # NaN on one side only
        max_diff[f"{topic} {name}"] = float(np.max(gap)) if gap.size else 0.0
        over = np.argwhere(gap > tol)
        if over.size:
            row = int(over[0][0])
            col = int(over[0][1]) if over.ndim == 2 and a.ndim == 2 else None
            k = present[row]
            label = name if col is None else f"{name}[{col}]"
            la = a[row] if col is None else a[row, col]
            lb = b[row] if col is None else b[row, col]
            if best is None or (k, order) < best[:2]:
                best = (k, order, label, float(la), float(lb))
    if best is None:
        return None
    k, _, name, a, b = best
    return k, topic, name, a, b


def _numbers(values: list[Any]) -> np.ndarray:
    try:
        return np.array(values, dtype=float)  # the common case: no null (a NaN in the JSON) anywhere
    except (TypeError, ValueError):
        pass

    def clean(v: Any) -> Any:
        if v is None:
            return np.nan
        if isinstance(v, list | tuple | np.ndarray):
            return [np.nan if x is None else x for x in v]
        return v

    return np.array([clean(v) for v in values], dtype=float)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _show(v: Any) -> str:
    return repr(float(v)) if _is_number(v) else repr(v)


# Many logs -------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Refused:
    """A log `replay_logs` could not replay, and why (picklable, unlike the exception)."""

    path: Path
    reason: str


def replay_to(
    path: Path, tolerance_rad_s: float, overrides: tuple[str, ...], out_dir: Path | None
) -> ReplayReport | Refused:
    """One log replayed, its files written to `out_dir` when given; the report without the messages (light)."""
    try:
        report = replay_log(path, tolerance_rad_s=tolerance_rad_s, overrides=overrides)
    except LogRefused as exc:
        return Refused(exc.path, exc.reason)
    if out_dir is not None:
        from runner.replay.files import write_outputs

        report.written = write_outputs(report, out_dir)
    report.recorder = report.recorded = None
    return report


def replay_logs(
    paths: list[Path], *, tolerance_rad_s: float = DEFAULT_TOLERANCE_RAD_S, overrides: tuple[str, ...] = (),
    out_dir: Path | None = None, jobs: int = 1,
) -> Iterator[ReplayReport | Refused]:  # fmt: skip
    """`replay_to` for each path, `jobs` at a time in worker processes (1: in this one); in the order given."""
    args = [(Path(p), tolerance_rad_s, tuple(overrides), out_dir) for p in paths]
    if jobs <= 1 or len(args) <= 1:
        for a in args:
            yield replay_to(*a)
        return
    with ProcessPoolExecutor(max_workers=min(jobs, len(args)), mp_context=mp.get_context()) as pool:
        yield from pool.map(replay_to, *zip(*args, strict=True))
