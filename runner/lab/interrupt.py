"""Clean interruption: the first Ctrl-C (or SIGTERM) asks for a safe stop, a second one stops at once.

`Interrupts` replaces the SIGINT and SIGTERM handlers while a session runs (main thread only):
- the first signal only sets a flag. The trial loop polls it every tick (`TrialSetup.stop_requested`) and
  ends the trial as aborted: arm stopped, log finished, journal updated; the session starts nothing more;
- a second signal raises `ForcedStop` wherever the main thread is, e.g. inside a driver call that hangs.
  It is a KeyboardInterrupt, so `run_trial` still stops the arm and closes the log on its way out, and
  the drivers' context managers close the devices;
- while an operator prompt waits for input (`immediate()`), the first signal raises `PromptInterrupted`
  at once: nothing moves during a prompt, and waiting for Enter is not a safe stop.

The handler only sets attributes and raises: no locks, no I/O, nothing that could deadlock inside it.
Worker processes of the dry run's pool ignore both signals (`ignore_in_worker`); a terminal's Ctrl-C
reaches the whole process group, and only the parent decides what a signal means. Since they ignore
SIGTERM, they must not outlive the parent: `die_with_parent` arms Linux's parent-death signal (SIGKILL)
and, everywhere, a thread that ends the worker once its parent is gone (re-parented, or no longer
running).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class ForcedStop(KeyboardInterrupt):
    """A second interrupt: stop at once (the arm is still stopped by the code unwinding)."""


class PromptInterrupted(KeyboardInterrupt):
    """An interrupt while an operator prompt waited for input."""


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


class Interrupts:
    """Context manager owning SIGINT/SIGTERM; `requested` turns true at the first one."""

    def __init__(self) -> None:
        self.count = 0
        self.signum = 0
        self._immediate = 0
        self._previous: dict[int, Any] = {}

    # -- what the session reads ---------------------------------------------------------------
    @property
    def requested(self) -> bool:
        return self.count > 0

    @property
    def name(self) -> str:
        """ "SIGINT" or "SIGTERM" (the first signal), "" before one."""
        return signal_name(self.signum) if self.signum else ""

    @property
    def exit_code(self) -> int:
        """The shell's convention: 128 + the signal number (130 for SIGINT, 143 for SIGTERM)."""
        return 128 + (self.signum or signal.SIGINT)

    def reason(self) -> str:
        return f"interrupted by the operator ({self.name})" if self.signum else ""

    def __call__(self) -> bool:  # usable as TrialSetup.stop_requested
        return self.count > 0

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        """While the block runs (a prompt waiting for input), the first signal raises PromptInterrupted."""
        self._immediate += 1
        try:
            if self.count:  # already asked to stop: do not wait for an answer
                raise PromptInterrupted()
            yield
        finally:
            self._immediate -= 1

    # -- the handler --------------------------------------------------------------------------
    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self.count == 1:
            self.signum = signum
            if self._immediate:
                raise PromptInterrupted()
            return
        raise ForcedStop()

    def __enter__(self) -> Interrupts:
        if threading.current_thread() is not threading.main_thread():
            return self  # signals are delivered to the main thread only; nothing to own here
        for s in _SIGNALS:
            self._previous[s] = signal.signal(s, self._handle)
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        self._previous.clear()


class NoInterrupts:
    """A stop source that never fires (library callers and tests that do not own the signals)."""

    count = 0
    signum = 0
    requested = False
    name = ""

    def reason(self) -> str:
        return ""

    def __call__(self) -> bool:
        return False

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        yield


def ignore_in_worker() -> None:
    """Pool-worker initializer: the parent handles the signals; a worker must not die mid-write on them."""
    for s in _SIGNALS:
        signal.signal(s, signal.SIG_IGN)


_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def pid_alive(pid: int) -> bool:
    """Whether `pid` is a running process. A zombie is not: it ended, and only its parent may reap it."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: it exists
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return True  # no /proc: kill(pid, 0) said it exists
    return stat[stat.rindex(")") + 2 :][:1] not in ("Z", "X")


def die_with_parent(parent_pid: int, *, poll_s: float = 0.25) -> None:
    """Pool-worker initializer: end this process (SIGKILL) when `parent_pid` ends, even by SIGKILL.

    On Linux the kernel sends the parent-death signal when the thread that forked this process exits
    (the session's, or a fork server's, which ends with the session); `watch_parent` covers the other
    systems, and a parent that died before the signal was armed."""
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):  # no libc or no prctl: the watch still runs
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)
    watch_parent(parent_pid, poll_s=poll_s)


def watch_parent(parent_pid: int, *, poll_s: float = 0.25) -> threading.Thread:
    """A daemon thread that SIGKILLs this process once `parent_pid` has ended: this process was given to
    another parent, or `parent_pid` is no longer running (portable; `parent_pid` need not have forked it)."""
    forked_by = os.getppid()

    def gone() -> bool:
        return os.getppid() != forked_by or not pid_alive(parent_pid)

    def watch() -> None:
        while not gone():
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGKILL)  # as the parent-death signal: no cleanup, the .part log stays

    if gone():  # it died before the watch began
        os.kill(os.getpid(), signal.SIGKILL)
    thread = threading.Thread(target=watch, name="valve-parent-watch", daemon=True)
    thread.start()
    return thread
