"""Replay drivers: a Clock, an Arm and a WrenchSensor that serve a recorded trial, tick by tick, on its own clock.

As rosbag2's player feeds unchanged subscribers on the bag's clock, these feed the unchanged trial code
(runner/trial/phases.py) on the log's: sleeping to a deadline jumps to the start of the next recorded tick;
in a tick the arm answers with the joint state recorded in that tick, and the sensor's drain hands over the
samples recorded in that tick, in their order. Commands go nowhere (open loop); the trial logs them as it
always does, and runner/replay/compare.py compares them with the recorded ones.

What a trial reads, and where the recording has it (`Tape`, built from a log by runner/log/tape.py; this
module reads no file):
- the clock: each tick's start, and the compute time the loop measured (it decides an overrun, and a
  streak of overruns trips the trial), served through `ReplayClock.work_timer_ns`;
- the arm: one JointState per tick, and the one read before the first tick (`Tape.start_state`);
- the sensor: every sample, in the tick that drained it; its health is recorded by the trial going on
  (a trial that reads an unhealthy sensor stops), so it is healthy except where the recording says the
  trial ended on it;
- the end (`TapeEnd`): what came from outside the trial where it ended — an arm fault, a sensor fault, a
  stop request, or a driver failure — served at the recorded tick.

Asked for more than the recording holds (a tick after the last, a command the recorded trial never got to
send), the drivers raise `ReplayEnd`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from drivers.base import N_JOINTS, JointState, SensorHealth, WrenchSample

# TapeEnd kinds: what ended the recorded trial from outside it, served at its last tick.
END_NONE = ""
END_ARM_FAULT = "arm_fault"  # the arm reported a fault (JointState.fault)
END_SENSOR = "sensor"  # the sensor's health was not ok (SensorHealth.reason)
END_STOP = "stop"  # the operator or the session asked the trial to stop
END_FAILED = "failed"  # a driver or the host failed (the trial ended on an exception)


class ReplayEnd(Exception):
    """The trial asked for an input the recording does not hold (the message says which)."""


@dataclass(frozen=True, slots=True)
class TapeTick:
    """One recorded tick's inputs."""

    t_ns: int  # the tick's start on the trial's clock
    compute_ns: int | None  # the tick's work as the loop timed it; None when the tick did not finish
    state: JointState  # what the arm's read_state returned in the tick
    samples: tuple[WrenchSample, ...]  # what the sensor's drain returned in the tick, oldest first
    commanded: bool  # the recorded trial sent a command in this tick


@dataclass(frozen=True, slots=True)
class TapeEnd:
    kind: str = END_NONE  # END_*
    reason: str = ""  # the health reason, the stop reason or the failure, as the trial recorded it


@dataclass(frozen=True)
class Tape:
    """A recorded trial's inputs, in the clock's units (ns) and SI."""

    simulated: bool  # the trial ran on a simulated clock (no tick can overrun there)
    start_ns: int  # the clock before the first tick (when the loop started)
    start_state: JointState  # the arm's read before the first tick (the trial plans from it)
    pre_samples: tuple[WrenchSample, ...]  # drained before the first tick
    ticks: tuple[TapeTick, ...]
    end: TapeEnd = TapeEnd()

    @property
    def last(self) -> int:
        return len(self.ticks) - 1


class ReplayClock:
    """The recorded trial's clock: time stands still within a tick and jumps to the next tick's start on sleep.

    `tick` is the index of the tick being served (-1 before the first). The loop's work timer
    (`work_timer_ns`) reads, in each tick, the tick's start first and its start plus the recorded compute
    time after that, so the loop measures the compute time the recorded trial did."""

    def __init__(self, tape: Tape) -> None:
        self.simulated = tape.simulated
        self.tape = tape
        self.tick = -1
        self._now = tape.start_ns
        self._work_reads = 0

    def now_ns(self) -> int:
        return self._now

    def sleep_until_ns(self, deadline_ns: int) -> None:
        k = self.tick + 1
        ticks = self.tape.ticks
        if k >= len(ticks):
            raise ReplayEnd(f"the recording ends after tick {k - 1}: it holds no tick {k}")
        t = ticks[k].t_ns
        if t < deadline_ns:
            raise ReplayEnd(
                f"tick {k} started {(deadline_ns - t) * 1e-9:.9f} s before the deadline the loop now sets: "
                "the loop's schedule is not the recorded one"
            )
        self.tick, self._now, self._work_reads = k, t, 0

    def work_timer_ns(self) -> int:
        if self.tick < 0:
            return self._now
        tick = self.tape.ticks[self.tick]
        reads, self._work_reads = self._work_reads, self._work_reads + 1
        if reads == 0 or tick.compute_ns is None:
            return tick.t_ns
        return tick.t_ns + tick.compute_ns


class ReplayArm:
    """The recorded joint states, on the replay clock; commands are counted, not sent anywhere."""

    n_joints = N_JOINTS

    def __init__(self, tape: Tape, clock: ReplayClock) -> None:
        self.tape = tape
        self.clock = clock
        self.commands_sent = 0
        self.gripper_closed_fraction = 0.0
        self.stopped = False

    def read_state(self) -> JointState:
        k = self.clock.tick
        if k < 0:
            return self.tape.start_state
        state = self.tape.ticks[k].state
        if k == self.tape.last and self.tape.end.kind == END_ARM_FAULT:
            return dataclasses.replace(state, fault=True)
        return state

    def _command(self, what: str, value: np.ndarray) -> None:
        if len(value) != N_JOINTS:  # (the trial checked the values before sending)
            raise ValueError(f"joint {what} command must be {N_JOINTS} values, got {value!r}")
        k, tape = self.clock.tick, self.tape
        if 0 <= k == tape.last and tape.end.kind == END_FAILED and not tape.ticks[k].commanded:
            raise ReplayEnd(f"the recorded trial failed in tick {k} before its command: {tape.end.reason}")
        self.commands_sent += 1
        self.stopped = False

    def send_joint_velocities(self, qd_rad_s: np.ndarray) -> None:
        self._command("velocity", qd_rad_s)

    def send_joint_positions(self, q_rad: np.ndarray) -> None:
        self._command("position", q_rad)

    def set_gripper(self, closed_fraction: float) -> None:
        if not 0.0 <= closed_fraction <= 1.0:
            raise ValueError(f"gripper closed_fraction must be in [0, 1], got {closed_fraction}")
        self.gripper_closed_fraction = float(closed_fraction)

    def stop(self) -> None:
        self.stopped = True

    def close(self) -> None:
        self.stop()


class ReplaySensor:
    """The recorded wrench samples: each tick's drain returns the samples recorded in that tick."""

    def __init__(self, tape: Tape, clock: ReplayClock) -> None:
        self.tape = tape
        self.clock = clock
        self._drained = -2  # the last tick drained (-1: the samples from before the first tick)
        self._newest: WrenchSample | None = None
        self.received = 0

    def _group(self, k: int) -> tuple[WrenchSample, ...]:
        return self.tape.pre_samples if k < 0 else self.tape.ticks[k].samples

    def drain(self) -> list[WrenchSample]:
        k = self.clock.tick
        out: list[WrenchSample] = []
        for j in range(self._drained + 1, k + 1):  # every group up to this tick, once
            out.extend(self._group(j))
        self._drained = max(self._drained, k)
        if out:
            self._newest = out[-1]
            self.received += len(out)
        return out

    def latest(self) -> WrenchSample | None:
        """The newest sample recorded up to the current tick (drained or not)."""
        for j in range(self.clock.tick, self._drained, -1):
            group = self._group(j)
            if group:
                return group[-1]
        return self._newest

    def health(self) -> SensorHealth:
        newest = self.latest()
        age_s = math.inf if newest is None else (self.clock.now_ns() - newest.t_mono_ns) * 1e-9
        status = 0 if newest is None else newest.status
        counters = {"received": self.received}
        tape = self.tape
        if self.clock.tick == tape.last >= 0 and tape.end.kind == END_SENSOR:
            return SensorHealth(False, age_s, status, tape.end.reason, counters)
        return SensorHealth(True, age_s, status, "", counters)

    def close(self) -> None:
        pass


@dataclass
class ReplayDevices:
    clock: ReplayClock
    arm: ReplayArm
    sensor: ReplaySensor

    def stop_requested(self) -> bool:
        """The recorded stop request, at the tick it ended the trial."""
        tape = self.clock.tape
        return tape.end.kind == END_STOP and self.clock.tick == tape.last >= 0

    def stop_reason(self) -> str:
        return self.clock.tape.end.reason


def replay_devices(tape: Tape) -> ReplayDevices:
    """A clock, an arm and a sensor serving `tape`, each on the same clock."""
    clock = ReplayClock(tape)
    return ReplayDevices(clock, ReplayArm(tape, clock), ReplaySensor(tape, clock))
