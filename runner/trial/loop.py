"""A fixed-rate loop on a clock, with the timing of every tick as data.

Deadlines are absolute (start + i·period), so errors never accumulate. A tick that starts more
than one period late skips the deadlines it missed instead of bursting to catch up: a controller
must never send a flurry of stale commands.

A tick's compute time is measured with time.perf_counter_ns, unless the clock has a `work_timer_ns()`
of its own: the replay clock (drivers/replay.py) serves the compute times a log recorded, so an overrun
is decided as it was in the logged trial.
"""

from __future__ import annotations

import contextlib
import gc
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from drivers import rt
from drivers.clock import Clock


@dataclass(slots=True)
class Tick:
    index: int
    t_ns: int  # clock time at the start of the tick's work
    t_s: float  # seconds since the loop started, on its clock
    period_s: float  # since the previous tick started
    lateness_s: float  # start time minus the deadline
    _wall_start_ns: int = 0


@dataclass(slots=True)
class TickTiming:
    index: int
    t_s: float
    period_s: float
    compute_s: float
    lateness_s: float
    overrun: bool


@dataclass
class LoopStats:
    """Per-trial timing summary."""

    ticks: int = 0
    overruns: int = 0
    skipped_deadlines: int = 0
    max_overrun_streak: int = 0
    _periods: list[float] = field(default_factory=list)
    _computes: list[float] = field(default_factory=list)

    def summary(self, period_s: float) -> dict[str, float]:
        if not self._periods:
            return {"ticks": 0}
        periods = np.asarray(self._periods)
        computes = np.asarray(self._computes)
        err = np.abs(periods - period_s) / period_s
        return {
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped_deadlines": self.skipped_deadlines,
            "max_overrun_streak": self.max_overrun_streak,
            "period_error_median_frac": float(np.median(err)),
            "period_error_p99_frac": float(np.percentile(err, 99)),
            "period_error_max_frac": float(np.max(err)),
            "compute_median_s": float(np.median(computes)),
            "compute_p99_s": float(np.percentile(computes, 99)),
        }


class FixedRateLoop:
    """`wait()` sleeps to the next deadline and returns the Tick; `done(tick)` times its work."""

    def __init__(self, clock: Clock, rate_hz: float) -> None:
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.clock = clock
        self.rate_hz = float(rate_hz)
        self.period_ns = round(1e9 / rate_hz)
        self.period_s = self.period_ns * 1e-9
        self._start_ns: int | None = None
        self._next = 0
        self._last_start_ns: int | None = None
        self._streak = 0
        self.stats = LoopStats()
        self._work_ns = getattr(clock, "work_timer_ns", time.perf_counter_ns)

    def wait(self) -> Tick:
        clock = self.clock
        if self._start_ns is None:
            self._start_ns = clock.now_ns()
        deadline = self._start_ns + self._next * self.period_ns
        clock.sleep_until_ns(deadline)
        now = clock.now_ns()
        late = now - deadline
        if late >= self.period_ns:  # skip missed deadlines; the next one is in the future
            missed = late // self.period_ns
            self._next += missed
            self.stats.skipped_deadlines += int(missed)
        index = self._next
        self._next += 1
        period = self.period_s if self._last_start_ns is None else (now - self._last_start_ns) * 1e-9
        self._last_start_ns = now
        return Tick(index, now, (now - self._start_ns) * 1e-9, period, late * 1e-9, self._work_ns())

    def done(self, tick: Tick) -> TickTiming:
        compute_s = (self._work_ns() - tick._wall_start_ns) * 1e-9
        # On a simulated clock, time only moves when the loop sleeps: nothing can be late.
        overrun = not self.clock.simulated and (compute_s > self.period_s or tick.lateness_s > self.period_s)
        st = self.stats
        st.ticks += 1
        st._periods.append(tick.period_s)
        st._computes.append(compute_s)
        if overrun:
            st.overruns += 1
            self._streak += 1
            st.max_overrun_streak = max(st.max_overrun_streak, self._streak)
        else:
            self._streak = 0
        return TickTiming(tick.index, tick.t_s, tick.period_s, compute_s, tick.lateness_s, overrun)

    @property
    def overrun_streak(self) -> int:
        return self._streak


GIL_SWITCH_INTERVAL_S = 0.0005  # in a wall-clock trial: a waiting thread gets the GIL within half a 1 kHz frame


@contextlib.contextmanager
def wall_clock_loop(rt_priority: bool) -> Iterator[bool | None]:
    """What a loop on the wall clock runs inside (the trial's, in `valve run` and in `valve bench`).

    - The heap that exists before the loop (modules, numpy, the protocol) is frozen out of the cyclic
      collector (gc.freeze): a full collection over it stalled a 1 kHz tick by 13 ms; with it frozen, a
      collection visits only what the loop itself made.
    - With `rt_priority`, the calling thread under SCHED_FIFO at rt.PRIORITY_LOOP, below the sensor's
      receiver and the arm's streaming thread (drivers/rt.py); without the privilege nothing changes.
    - The GIL's switch interval at GIL_SWITCH_INTERVAL_S: SCHED_FIFO ranks the threads for the CPU, not
      for the GIL. A thread that wakes (the sensor's receiver, the arm's 1 kHz streaming thread) while
      the loop computes waits for the loop to sleep, or at most this long before the loop must hand the
      GIL over (Python's default, 5 ms, is five 1 kHz frames).
    Yields whether SCHED_FIFO was granted, None when it was not asked for.
    """
    gc.collect()
    gc.freeze()
    interval = sys.getswitchinterval()
    sys.setswitchinterval(min(interval, GIL_SWITCH_INTERVAL_S))
    try:
        with rt.fifo_while(rt.PRIORITY_LOOP) if rt_priority else contextlib.nullcontext(None) as granted:
            yield granted
    finally:
        sys.setswitchinterval(interval)
        gc.unfreeze()
