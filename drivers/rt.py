"""Real-time scheduling (Linux SCHED_FIFO) for the threads that keep time, and their priority ladder.

Under the default scheduler a 1 kHz loop waits behind any runnable process for hundreds of µs whenever the
machine is busy (docs/performance.md). Under SCHED_FIFO it runs as soon as it is due. But a real-time
thread starves every normal thread of its machine while it computes, so all the time-keeping threads of a
run go real-time together, ordered so that the ones the loop depends on can always preempt it:

  PRIORITY_ARM_STREAM (70)  the Kortex streaming thread: sends the setpoints and stops the arm when the
                            loop's commands stop coming (the host watchdog): it gets the CPU even while
                            the loop computes
  PRIORITY_SENSOR (60)      the Net F/T receiver: wakes for each datagram, takes it off the socket, sleeps
  PRIORITY_LOOP (50)        the trial's control loop

Each of them sleeps most of each period, so none can starve the others; the kernel's RT throttling
(sched_rt_runtime_us, 95 % by default) still leaves the rest of the machine a share if one misbehaves.

The ladder ranks the threads for the CPU, not for the GIL. A thread that wakes while another holds the
GIL waits until that one sleeps, or for the switch interval (runner.trial.loop.wall_clock_loop makes it
0.5 ms). A normal-priority thread of the process that holds the GIL while it is descheduled (a
library's own thread: kortex_api's transport, the in-process simulated box of `--sensor netft-sim`)
holds up the real-time ones until it runs again. That fails safe (feedback loss and a stale sensor both
stop the trial) but can end a trial on a very busy host.
Without the privilege (root or CAP_SYS_NICE) nothing changes and the caller is told so. Linux only.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterator

log = logging.getLogger(__name__)

PRIORITY_LOOP = 50
PRIORITY_SENSOR = 60
PRIORITY_ARM_STREAM = 70


def supported() -> bool:
    """Whether this platform has per-thread scheduling policies (Linux)."""
    return hasattr(os, "sched_setscheduler") and hasattr(os, "SCHED_FIFO")


def make_current_thread_fifo(priority: int) -> bool:
    """Put the calling thread under SCHED_FIFO at `priority` (1–99); False when not permitted or not Linux.
    On Linux, pid 0 names the calling thread, not the whole process. Threads and processes it starts begin
    under the default scheduler (SCHED_RESET_ON_FORK): only the threads that ask run real-time, never a
    log writer, a `git` call or a library's helper thread."""
    if not supported():
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | getattr(os, "SCHED_RESET_ON_FORK", 0), os.sched_param(priority))
    except (PermissionError, OSError):
        return False
    return True


def check_priority(name: str, priority: int | None) -> None:
    """A SCHED_FIFO priority setting: 1–99, or None for the default scheduler; ValueError naming it."""
    if priority is not None and not 1 <= priority <= 99:
        raise ValueError(f"{name} = {priority!r}: 1–99 (SCHED_FIFO) or None")


def enter_fifo(priority: int | None, who: str) -> bool | None:
    """What a driver's own thread calls first: SCHED_FIFO at `priority` for it (None: not asked for, and
    nothing changes). Returns whether it was granted (None when not asked for); a refusal is logged."""
    if priority is None:
        return None
    granted = make_current_thread_fifo(priority)
    if not granted:
        log.warning("%s: SCHED_FIFO %d not permitted; it runs under the default scheduler", who, priority)
    return granted


def thread_policy(native_id: int) -> tuple[int, int]:
    """(policy, priority) of a thread of this process, by its native id (threading.get_native_id());
    the policy without the SCHED_RESET_ON_FORK flag."""
    flag = getattr(os, "SCHED_RESET_ON_FORK", 0)
    return os.sched_getscheduler(native_id) & ~flag, os.sched_getparam(native_id).sched_priority


@contextlib.contextmanager
def fifo_while(priority: int) -> Iterator[bool]:
    """The calling thread under SCHED_FIFO at `priority` while inside; yields whether it was granted.
    Threads and processes started inside, and threads started before, keep the default scheduler."""
    if not supported():
        yield False
        return
    old_policy, old_param = os.sched_getscheduler(0), os.sched_getparam(0)
    if not make_current_thread_fifo(priority):
        yield False
        return
    try:
        yield True
    finally:
        # Back with the reset-on-fork flag kept: a thread granted SCHED_FIFO by an rtprio limit (no
        # CAP_SYS_NICE) may not clear it (EPERM), and for the default scheduler it changes nothing.
        try:
            os.sched_setscheduler(0, old_policy | getattr(os, "SCHED_RESET_ON_FORK", 0), old_param)
        except OSError as exc:
            log.warning("could not give the thread back its scheduling policy %d: %s", old_policy, exc)
