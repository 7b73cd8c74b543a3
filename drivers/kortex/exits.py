"""Every way out of the process closes the arm: `close()` at interpreter exit, SIGTERM turned into SystemExit
while an arm is connected, and Ctrl-C / SIGTERM deferred while an arm shuts down (a second one forces)."""

from __future__ import annotations

import atexit
import contextlib
import logging
import signal
import threading
import weakref
from collections.abc import Iterator
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivers.kortex.arm import KortexArm

log = logging.getLogger("drivers.kortex")


def _sigterm_to_exit(signum: int, frame: FrameType | None) -> None:
    raise SystemExit(128 + signum)  # unwinds `with` blocks and finally clauses, so close() runs


class _ExitGuard:
    """Close every connected arm at interpreter exit; turn SIGTERM into SystemExit while one is connected."""

    def __init__(self) -> None:
        self._arms: weakref.WeakSet[KortexArm] = weakref.WeakSet()
        self._lock = threading.Lock()
        self._atexit_registered = False
        self._sigterm_installed = False

    def watch(self, arm: KortexArm) -> None:
        with self._lock:
            self._arms.add(arm)
            if not self._atexit_registered:
                atexit.register(self._close_all)
                self._atexit_registered = True
            if _in_main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL:
                signal.signal(signal.SIGTERM, _sigterm_to_exit)
                self._sigterm_installed = True
            elif not self._sigterm_installed:
                log.debug("SIGTERM already handled by the application: it must close the arm")

    def forget(self, arm: KortexArm) -> None:
        with self._lock:
            self._arms.discard(arm)
            if self._arms or not self._sigterm_installed or not _in_main_thread():
                return
            if signal.getsignal(signal.SIGTERM) is _sigterm_to_exit:
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
            self._sigterm_installed = False

    def _close_all(self) -> None:
        for arm in list(self._arms):
            try:
                arm.close()
            except Exception:
                log.exception("closing %r at exit", arm)


_EXIT_GUARD = _ExitGuard()


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _deferred_signals() -> Iterator[None]:
    """Hold SIGINT/SIGTERM until the block is done (a second one forces), so a shutdown is not cut short."""
    if not _in_main_thread():
        yield
        return
    pending: list[int] = []

    def defer(signum: int, frame: FrameType | None) -> None:
        if pending:
            raise KeyboardInterrupt if signum == signal.SIGINT else SystemExit(128 + signum)
        pending.append(signum)
        log.warning("signal %d during the arm's shutdown: finishing it first (send again to force)", signum)

    previous = {s: signal.signal(s, defer) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    if pending:
        raise KeyboardInterrupt if pending[0] == signal.SIGINT else SystemExit(128 + pending[0])

