"""The live view in the CLI: `--live` on `valve run` / `valve resume`, the terminal panel, `valve replay-live`.

    valve run PROTOCOL --sim --live [--live-port 8765] [--live-host 127.0.0.1] [--live-rate 50] ...
    valve replay-live LOG [--speed 1] [--live-port 8765] ...

One feed (runner.live.feed) per command, with up to two sinks: the Foxglove WebSocket server (--live) and
the terminal panel (on a terminal, unless --no-panel). The server and the publisher thread are this
process's, so with a sink the session runs its trials here, one at a time (never in a pool of worker
processes, whose messages would have to cross a process boundary to reach the server).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import typer
from rich.markup import escape

from protocols import record
from protocols.schema import Protocol, Trial
from runner.cli.panel import TerminalPanel, stdout_is_terminal
from runner.cli.ui import console, error
from runner.lab.devices import RigSpec
from runner.lab.operator import GRASP, Answer, Operator
from runner.lab.session import SessionObserver, runs_in_pool
from runner.live.feed import DEFAULT_RATE_HZ, PRIORITY_PUBLISHER, TRIAL_TOPIC, LiveFeed
from runner.live.server import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    FoxgloveProcessSink,
    FoxgloveSink,
    LiveUnavailable,
    is_loopback,
    require_sdk,
)
from runner.trial.phases import FINISHED, TrialResult

EXIT_BAD_INPUT, EXIT_INTERRUPTED = 2, 130

LIVE = typer.Option(False, "--live", help="Serve the run on a Foxglove WebSocket (pip install -e '.[live]').")
LIVE_PORT = typer.Option(DEFAULT_PORT, "--live-port", min=0, max=65535, help="The live server's port (0 = any free).")
LIVE_HOST = typer.Option(DEFAULT_HOST, "--live-host", help="The address the live server listens on (not loopback: "
                         "open to that network).")  # fmt: skip
LIVE_RATE = typer.Option(DEFAULT_RATE_HZ, "--live-rate", min=0.1, help="At most this many messages/s per live channel.")
PANEL = typer.Option(True, "--panel/--no-panel", help="On a terminal, the live panel of the running trial.")


@dataclass(frozen=True)
class LiveOptions:
    live: bool = False
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    rate_hz: float = DEFAULT_RATE_HZ
    panel: bool = True


def _fail(message: str) -> None:
    error(escape(message))
    raise typer.Exit(EXIT_BAD_INPUT)


def check_live(opts: LiveOptions) -> None:
    """Before anything starts: --live needs the extra; a host that is not loopback is said aloud."""
    if not opts.live:
        return
    try:
        require_sdk()
    except LiveUnavailable as exc:
        _fail(str(exc))
    if not is_loopback(opts.host):
        console.print(
            f"[yellow]warning:[/] --live-host {escape(opts.host)}: the live stream is open to that network; "
            f"anyone who can reach {escape(opts.host)}:{opts.port} can watch the trial (no authentication)",
            soft_wrap=True, highlight=False,
        )  # fmt: skip


@dataclass
class View:
    """What `execute` hooks into the session: the trial logs' tee, the observer, the operator, the prompts."""

    feed: LiveFeed | None = None
    server: FoxgloveProcessSink | None = None
    panel: TerminalPanel | None = None
    _total: int = 0
    _count: list[int] = field(default_factory=lambda: [0])

    @property
    def on_log(self) -> Callable[[Any, dict[str, object]], None] | None:
        return self.feed.attach if self.feed is not None else None

    def observer(self, inner: SessionObserver) -> SessionObserver:
        """`inner`'s lines, and each trial's start and end on /events and in the panel."""
        feed, panel = self.feed, self.panel
        if feed is None:
            return inner

        def started(trial: Trial, attempt: int) -> None:
            self._count[0] += 1
            if panel is not None:
                panel.trial_started(trial.trial_id, attempt)
            again = f", attempt {attempt}" if attempt > 1 else ""
            text = f"trial {trial.trial_id} started ({self._count[0]} of {self._total}{again})"
            feed.event(record.EVENT_MESSAGE, text)
            inner.started(trial, attempt)

        def finished(r: TrialResult) -> None:
            if panel is not None:
                panel.trial_finished(r.trial_id)
            kind = record.EVENT_MESSAGE if r.status == FINISHED else record.EVENT_SAFETY
            feed.event(kind, f"trial {r.trial_id} {r.status}" + (f": {r.reason}" if r.reason else ""))
            inner.finished(r)

        def note(text: str) -> None:
            feed.event(record.EVENT_MESSAGE, text)
            inner.note(text)

        return SessionObserver(started, finished, note)

    def operator(self, inner: Operator) -> Operator:
        return inner if self.feed is None else _LiveOperator(inner, self.feed)

    def read_line(self, inner: Callable[[str], str]) -> Callable[[str], str]:
        return inner if self.panel is None else self.panel.wrap_prompt(inner)

    def session_ended(self) -> None:
        """Before the end table: the panel goes (its trials' lines stay above it)."""
        if self.panel is not None:
            self.panel.stop(clear=True)


class _LiveOperator:
    """Prompts between trials on /events as they are asked and answered (the grasp prompt is the trial's
    own: its log writes it, and the tee brings it)."""

    def __init__(self, inner: Operator, feed: LiveFeed) -> None:
        self.inner, self.feed = inner, feed

    def ask(self, trial_id: str, kind: str, text: str) -> Answer:
        if kind == GRASP:
            return self.inner.ask(trial_id, kind, text)
        self.feed.event(record.EVENT_PROMPT, text)
        answer = self.inner.ask(trial_id, kind, text)
        self.feed.event(record.EVENT_PROMPT, f"answer: {answer.note}")
        return answer


def plan_estimates(plan: Any) -> dict[str, float]:
    """trial id -> the plan's estimated duration (runner.lab.plan.SessionPlan), for the panel's time left."""
    return {tp.trial.trial_id: tp.duration_s for tp in plan.trials}


@contextlib.contextmanager
def open_view(
    opts: LiveOptions, protocol: Protocol, trials: list[Trial], estimates_s: dict[str, float], *, spec: RigSpec,
    jobs: int, unattended: bool,
) -> Iterator[View]:
    """The feed with its sinks for a session of `trials` (none when there is nothing to show). The panel
    needs the trials in this process: an unattended dry run that would use a pool keeps its pool (and its
    lines) unless --live asks for the live view. The publisher runs just below the loop when the loop may
    run real-time (spec.rt_priority)."""
    pooled = runs_in_pool(spec, jobs, len(trials), unattended=unattended)
    panel_on = opts.panel and stdout_is_terminal() and (opts.live or not pooled)
    if not (opts.live or panel_on):
        yield View()
        return
    server = None
    if opts.live:
        try:
            server = FoxgloveProcessSink(host=opts.host, port=opts.port)  # the loop's process never runs it
        except LiveUnavailable as exc:
            _fail(str(exc))
        console.print(f"live: {server.url} (Foxglove or Lichtblick: open a connection, Foxglove WebSocket; "
                      "docs/live.md)", highlight=False, soft_wrap=True)  # fmt: skip
    feed = LiveFeed([], rate_hz=opts.rate_hz, rt_priority=PRIORITY_PUBLISHER if spec.rt_priority else None)
    panel = None
    if panel_on:
        url = (lambda: f"{server.url} ({server.clients} client(s))") if server is not None else None
        panel = TerminalPanel(feed.stats, total=len(trials), estimates_s=estimates_s,
                              threshold_nm=protocol.controller.stop.torque_radius_nm, title=protocol.name,
                              live_url=url, console=console)  # fmt: skip
        feed.sinks.append(panel)
    if server is not None:
        feed.sinks.append(server)
    view = View(feed, server, panel, _total=len(trials))
    if panel is not None:
        panel.start()
    try:
        yield view
    finally:
        if panel is not None:
            panel.stop(clear=True)
        feed.close()


# valve replay-live --------------------------------------------------------------------------------


def _read_log(path: Path) -> tuple[dict[str, str], list[tuple[str, int, bytes]]]:
    """The log's "trial" metadata and its messages (topic, log time, bytes) in log-time order."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
            messages = [(ch.topic, m.log_time, bytes(m.data)) for _, ch, m in reader.iter_messages(log_time_order=True)]
    except OSError as exc:
        _fail(f"{path}: {exc.strerror or exc}")
    except Exception as exc:  # a .part or a file that is not MCAP
        _fail(f"{path}: not a readable MCAP log ({type(exc).__name__}: {exc}); a killed run's .part needs "
              "`valve recover` first")  # fmt: skip
    unknown = sorted({t for t, _, _ in messages} - set(record.TOPICS))
    if record.META_TRIAL not in meta or unknown:
        why = f"topics {unknown} are not the record format's" if unknown else "it has no \"trial\" metadata"
        _fail(f"{path}: not a valve trial log ({why})")
    return meta[record.META_TRIAL], messages


def replay_live(
    log: Path = typer.Argument(..., metavar="LOG", help="A trial log (.mcap) written by valve run."),
    speed: float = typer.Option(1.0, "--speed", min=0.0, help="X times the log's pace (0 = as fast as possible)."),
    live_port: int = LIVE_PORT,
    live_host: str = LIVE_HOST,
    live_rate: float = LIVE_RATE,
    wait: bool = typer.Option(True, "--wait/--no-wait", help="Start when the first client subscribes."),
    hold_s: float = typer.Option(1.0, "--hold", min=0.0, help="Seconds the server stays up after the last message."),
) -> None:
    """Stream LOG through the live server at --speed × its pace, as `valve run --live` streams a trial."""
    opts = LiveOptions(live=True, host=live_host, port=live_port, rate_hz=live_rate, panel=False)
    check_live(opts)
    meta, messages = _read_log(log)
    if not messages:
        _fail(f"{log}: the log has no messages")
    try:
        server = FoxgloveSink(host=opts.host, port=opts.port)
    except LiveUnavailable as exc:
        _fail(str(exc))
    feed = LiveFeed([server], rate_hz=opts.rate_hz, clock="log")
    console.print(f"live: {server.url} — replaying {escape(str(log))} (trial {escape(meta.get('trial_id', '?'))}, "
                  f"{len(messages)} messages) at {'full speed' if speed == 0 else f'{speed:g}×'}",
                  highlight=False, soft_wrap=True)  # fmt: skip
    code = 0
    try:
        if wait:
            console.print("waiting for a client to subscribe (--no-wait starts at once)", highlight=False)
            while server.clients == 0:
                time.sleep(0.05)
        t_first = messages[0][1]
        feed.offer(TRIAL_TOPIC, t_first, _meta_bytes(meta))
        _pace(feed, messages, speed)
        while feed.pending:
            time.sleep(0.01)
        time.sleep(hold_s)
    except KeyboardInterrupt:
        code = EXIT_INTERRUPTED
    finally:
        feed.close()
    sent = feed.stats.sent
    console.print(f"{'stopped' if code else 'done'}: {sum(sent.values())} message(s) sent ("
                  + ", ".join(f"{n} {t}" for t, n in sorted(sent.items())) + f"), {feed.stats.decimated} decimated",
                  highlight=False, soft_wrap=True)  # fmt: skip
    raise typer.Exit(code)


def _meta_bytes(meta: dict[str, str]) -> bytes:
    import orjson

    return orjson.dumps(meta)


def _pace(feed: LiveFeed, messages: list[tuple[str, int, bytes]], speed: float) -> None:
    """Offer the messages at `speed` × the pace of their log times (0: at once). Replay is no control loop:
    it waits for the feed rather than have it drop."""
    t0, first = time.monotonic(), messages[0][1]
    room = feed.queue_size // 2
    for topic, log_time_ns, data in messages:
        if speed > 0:
            delay = t0 + (log_time_ns - first) * 1e-9 / speed - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        while feed.pending >= room:
            time.sleep(0.001)
        feed.offer(topic, log_time_ns, data)


def register(app: typer.Typer) -> None:
    app.command(name="replay-live")(replay_live)
