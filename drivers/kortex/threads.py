"""The driver's periodic threads."""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

from drivers import rt

log = logging.getLogger("drivers.kortex")


class _Periodic:
    """Runs `step()` every `period_s` on a daemon thread until stopped or `step()` returns False."""

    def __init__(
        self,
        name: str,
        period_s: float,
        step: Callable[[], bool],
        on_crash: Callable[[BaseException], None],
        rt_priority: int | None = None,
    ) -> None:
        self._period_s = period_s
        self._step = step
        self._on_crash = on_crash
        self._rt_priority = rt_priority
        self.rt_granted: bool | None = None  # None: not asked for (or not started yet)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self.overruns = 0

    def start(self) -> None:
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def is_current(self) -> bool:
        """Whether the caller runs on this thread."""
        return threading.current_thread() is self._thread

    def stop(self, timeout_s: float) -> bool:
        self._stop.set()
        if threading.current_thread() is not self._thread and self._thread.ident is not None:
            self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def _run(self) -> None:
        try:
            self.rt_granted = rt.enter_fifo(self._rt_priority, self._thread.name)
            next_t = time.monotonic()
            while not self._stop.is_set():
                if not self._step():
                    return
                next_t += self._period_s
                delay = next_t - time.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    self.overruns += 1
                    if delay < -10 * self._period_s:  # after a stall, resynchronise rather than burst
                        next_t = time.monotonic()
        except BaseException as exc:
            self._on_crash(exc)



class StreamThread:
    """What the two command streams share: their _Periodic thread, and whether it got SCHED_FIFO."""

    def __init__(self) -> None:
        self._thread: _Periodic | None = None
        self._rt_granted: bool | None = None  # of the last thread, once it ended

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.alive

    @property
    def rt_granted(self) -> bool | None:
        """Whether the stream thread got SCHED_FIFO (None: not asked for, or not started)."""
        return self._rt_granted if self._thread is None else self._thread.rt_granted

    def _end_thread(self, timeout_s: float, what: str) -> None:
        """Stop and join the thread (never from itself)."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        if not thread.stop(timeout_s):
            log.error("the %s thread did not stop in time", what)
        self._rt_granted = thread.rt_granted
