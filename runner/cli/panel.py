"""The terminal panel of `valve run` / `valve resume` on a terminal: the running trial at a glance.

A rich `Live` display redrawn at most REFRESH_HZ times a second (≤ 10), from what the live feed
(runner.live.feed) hands its sinks: the panel is one more sink, and it is drawn by the feed's publisher
thread (`tick`), not by a refresh thread of rich's own, which would hold the GIL at normal priority
beside a real-time loop (drivers/rt.py). Plain ANSI on the normal screen (no alternate screen, no mouse): it works over
SSH and in tmux, and the session's own lines (one per trial start and end) scroll above it. During an
operator prompt the panel stops, so the prompt and the answer are plain lines; it starts again after.
Only on a terminal: when stdout is a pipe or a file there is no panel and the output stays as it is.
"""

from __future__ import annotations

import contextlib
import math
import shutil
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import orjson
from rich.console import Console, Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table
from rich.text import Text

from protocols import record
from runner.live.feed import FeedStats

REFRESH_HZ = 5.0  # redraws per second (the issue allows up to 10)
MAX_REFRESH_HZ = 10.0


def stdout_is_terminal() -> bool:
    return sys.stdout.isatty()


def _fmt(value: Any, spec: str, unit: str = "") -> str:
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        return "—"
    return format(value, spec) + unit


def _clock(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "—"
    seconds = max(0.0, seconds)
    m, s = divmod(round(seconds), 60)
    return f"{m}:{s:02d}" if m < 60 else f"{m // 60}:{m % 60:02d}:{s:02d}"


class TerminalPanel:
    """A feed sink that keeps the latest of what matters, and the rich Live display that shows it."""

    def __init__(
        self,
        stats: FeedStats,
        *,
        total: int,
        estimates_s: dict[str, float],
        threshold_nm: float,
        title: str,
        live_url: Callable[[], str] | None = None,
        refresh_hz: float = REFRESH_HZ,
        console: Console | None = None,
    ) -> None:
        self.stats = stats
        self.total = total
        self.estimates_s = dict(estimates_s)
        self.threshold_nm = threshold_nm
        self.title = title
        self.live_url = live_url
        self.t0 = time.monotonic()
        self.index = 0
        self.trial_id = ""
        self.attempt = 1
        self.done: list[str] = []
        self.phase = ""
        self.last_event = ""
        self._state: bytes | None = None  # the newest /controller/state, decoded when drawn
        self._lock = threading.Lock()
        # The CLI's own console: what the session prints through it goes above the panel (rich positions
        # it); a second Console would write past the panel and break its redraws.
        self.console = console or Console()
        self._width: int | None = None
        self._refresh_ns = round(1e9 / min(refresh_hz, MAX_REFRESH_HZ))
        self._drawn_ns = 0
        self._live: Live | None = None

    # -- the session's side (main thread) -----------------------------------------------------
    def trial_started(self, trial_id: str, attempt: int) -> None:
        with self._lock:
            self.index += 1
            self.trial_id, self.attempt = trial_id, attempt
            self.phase, self._state = "", None

    def trial_finished(self, trial_id: str) -> None:
        with self._lock:
            self.done.append(trial_id)

    def start(self) -> None:
        # At the terminal's real width while the panel shows (ui.console is at least 120 wide, for pipes):
        # a line wider than the terminal wraps, and the redraw would no longer know the panel's height.
        if self._live is not None:
            return
        self._width = self.console.width
        self.console.width = shutil.get_terminal_size((self._width, 24)).columns
        # A new Live each time: a restarted one would move up by its last frame's height, over the prompt.
        self._live = Live(console=self.console, get_renderable=self.render, transient=False, auto_refresh=False,
                          redirect_stdout=True, redirect_stderr=True)  # fmt: skip
        self._live.start(refresh=True)

    def stop(self, *, clear: bool = False) -> None:
        """Stop redrawing; the last frame stays on the screen, or is erased with `clear`."""
        if self._live is None:
            return
        self._live.transient = clear
        self._live.stop()
        self._live = None
        if self._width is not None:
            self.console.width, self._width = self._width, None

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """No redraws while an operator prompt waits for its line (the panel's last frame stays above it)."""
        running = self._live is not None
        self.stop()
        try:
            yield
        finally:
            if running:
                self.start()

    def wrap_prompt(self, read_line: Callable[[str], str]) -> Callable[[str], str]:
        def read(prompt: str) -> str:
            with self.paused():
                return read_line(prompt)

        return read

    # -- the feed's side (publisher thread) ---------------------------------------------------
    def publish(self, topic: str, log_time_ns: int, data: bytes) -> None:
        if topic == record.CONTROLLER_STATE:
            self._state = data
        elif topic == record.EVENTS:
            ev = orjson.loads(data)
            if ev.get("kind") == record.EVENT_PHASE:
                self.phase = ev.get("text", "")
            self.last_event = f"[{ev.get('kind', '')}] {ev.get('text', '')}"

    def tick(self) -> None:
        """A redraw, at most every 1/refresh_hz (the feed calls this every wake)."""
        live, now = self._live, time.monotonic_ns()
        if live is not None and now - self._drawn_ns >= self._refresh_ns:
            self._drawn_ns = now
            live.refresh()  # under the Live's lock: a stop() from the main thread waits for it

    def close(self) -> None:
        self.stop(clear=True)

    # -- drawing (rich's refresh thread) ------------------------------------------------------
    def remaining_s(self, elapsed_trial_s: float) -> tuple[float, float]:
        """(this trial, the session) estimated seconds left on the trial clock, from the plan."""
        est = self.estimates_s
        current = max(0.0, est.get(self.trial_id, math.nan) - elapsed_trial_s)
        later = [s for tid, s in est.items() if tid != self.trial_id and tid not in self.done]
        return current, (current if math.isfinite(current) else 0.0) + sum(later)

    def render(self) -> Group:
        st = self.stats
        state = orjson.loads(self._state) if self._state else {}
        elapsed = st.last_t_s
        left_trial, left_session = self.remaining_s(elapsed)
        again = f", attempt {self.attempt}" if self.attempt > 1 else ""
        head = Text.from_markup(
            f"[bold]{escape(self.title)}[/]  trial [bold]{escape(self.trial_id or '—')}[/] "
            f"({self.index} of {self.total}{again})  phase [bold cyan]{escape(self.phase or '—')}[/]"
        )
        grid = Table.grid(padding=(0, 2))
        for _ in range(4):
            grid.add_column()
        grid.add_row("trial", f"{_clock(elapsed)} elapsed", f"≈ {_clock(left_trial)} left", "(trial clock)")
        grid.add_row("session", f"{_clock(time.monotonic() - self.t0)} elapsed", f"≈ {_clock(left_session)} left",
                     f"{len(self.done)} of {self.total} done")  # fmt: skip
        radius = state.get("tau_radius_filtered_nm")
        thr = self.threshold_nm
        below = isinstance(radius, float) and thr > 0 and radius < thr
        mark = "[green]below[/]" if below else ("[yellow]above[/]" if thr > 0 and radius is not None else "")
        versus = f"vs {thr:g} {mark}" if thr > 0 else "(no stop threshold)"
        grid.add_row(
            "θx / θy", f"{_fmt(state.get('tilt_x_deg'), '+.3f', '°')} / {_fmt(state.get('tilt_y_deg'), '+.3f', '°')}",
            Text.from_markup(f"‖τ_xy‖ {_fmt(radius, '.4f')} N·m {versus}"),
            f"β {_fmt(state.get('beta'), '.4g')} rad/(N·m·s)",
        )  # fmt: skip
        grid.add_row(
            "loop", f"{st.overruns} overrun(s) in {st.ticks} ticks",
            f"sensor {_fmt(st.wrench_rate_hz, '.0f', ' Hz')}", f"lost {st.wrench_lost} of {st.wrench + st.wrench_lost}",
        )  # fmt: skip
        dropped = f", {st.dropped} dropped by the live queue" if st.dropped else ""
        grid.add_row("live", escape(self.live_url() if self.live_url else "off"), "", dropped)
        last = Text("last event ", style="dim") + Text(self.last_event or "—")
        return Group(head, grid, last)
