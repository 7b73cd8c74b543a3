"""Clocks for the fixed-rate loop and the drivers that must agree with it on what time it is.

`SimClock` makes a run deterministic and as fast as the host allows: time moves only when the
loop sleeps. `MonotonicClock` is the wall clock (time.monotonic_ns) for hardware and --realtime.
"""

from __future__ import annotations

import time
from typing import Protocol

# Sleep this close to a deadline, then spin: OS sleeps overshoot by 50–100 µs, a 1 kHz tick can't.
_SPIN_NS = 200_000


class Clock(Protocol):
    simulated: bool

    def now_ns(self) -> int: ...

    def sleep_until_ns(self, deadline_ns: int) -> None: ...


class SimClock:
    """Simulated time in ns; sleeping jumps to the deadline."""

    simulated = True

    def __init__(self, start_ns: int = 0) -> None:
        self._now = int(start_ns)

    def now_ns(self) -> int:
        return self._now

    def sleep_until_ns(self, deadline_ns: int) -> None:
        self._now = max(self._now, int(deadline_ns))


class MonotonicClock:
    """The host's monotonic clock; sleeps to a deadline with a short final spin."""

    simulated = False

    def now_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until_ns(self, deadline_ns: int) -> None:
        while True:
            remaining = deadline_ns - time.monotonic_ns()
            if remaining <= 0:
                return
            if remaining > _SPIN_NS:
                time.sleep((remaining - _SPIN_NS) / 1e9)
