"""Net F/T commands, `valve netft sim|read|stream|bias`: a simulated box on this machine, a quick read of a box
(JSON), the sensor live, and a software bias.

runner/cli/__init__.py wires these in with `netft.register(app)`. Output goes through runner/cli/ui.py's console.
Every command that opens a reader closes it on every exit path (Ctrl-C and SIGTERM included), which sends
stop (0x0000) to the box.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict
from typing import TYPE_CHECKING, Any

import numpy as np
import typer
from rich.console import Group
from rich.live import Live
from rich.markup import escape
from rich.table import Table

from drivers.netft import NetFTError
from runner.cli.ui import console, error, moved

if TYPE_CHECKING:
    from drivers.base import WrenchSample
    from drivers.netft import NetFTReader, NetFTStats


def _sine_source(t_s: float) -> tuple[Sequence[float], Sequence[float]]:
    """A slow, recognisable wrench for watching the stream by eye."""
    s = math.sin(2 * math.pi * 0.5 * t_s)
    return (0.5 * s, 0.0, 5.0 + s), (0.0, 0.0, 0.2 * s)


def _zero_source(t_s: float) -> tuple[Sequence[float], Sequence[float]]:
    return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)


def sim_netft(
    port: int = typer.Option(49152, help="UDP RDT port (0 = pick a free one)."),
    http_port: int = typer.Option(8080, help="HTTP port serving /netftapi2.xml (the real box uses 80)."),
    calinfo_port: int = typer.Option(49151, help="TCP READCALINFO port; -1 disables it."),
    rate_hz: float = typer.Option(7000.0, help="RDT rate (at most 7000 Hz)."),
    host: str = typer.Option("127.0.0.1", help="Address to bind (keep loopback unless you mean it)."),
    buffer_size: int = typer.Option(1, help="Records per datagram in buffered mode (comrdtbsiz, 1..40)."),
    signal_kind: str = typer.Option("sine", "--signal", help="Streamed wrench: 'sine' or 'zero'."),
    cpf: float = typer.Option(1_000_000, help="Counts per force unit (cfgcpf)."),
    cpt: float = typer.Option(1_000_000, help="Counts per torque unit (cfgcpt)."),
    force_unit: str = typer.Option("N", help="Force unit (scfgfu)."),
    torque_unit: str = typer.Option("Nm", help="Torque unit (scfgtu), e.g. Nm or Nmm."),
    noise_n: float = typer.Option(0.0, help="Gaussian force noise σ in N."),
    noise_nm: float = typer.Option(0.0, help="Gaussian torque noise σ in N·m."),
    drop_prob: float = typer.Option(0.0, help="Fault: probability a record is not sent."),
    dup_prob: float = typer.Option(0.0, help="Fault: probability a record is sent twice."),
    reorder_prob: float = typer.Option(0.0, help="Fault: probability a record swaps with the next."),
    malformed_prob: float = typer.Option(0.0, help="Fault: probability of a bad-length datagram."),
    status: str = typer.Option("0", help="Fault: status word in every record, e.g. 0x80020000."),
    seed: int = typer.Option(0, help="Seed of the fault and noise generator."),
    duration_s: float = typer.Option(0.0, "--duration", help="Stop after this many seconds (0 = Ctrl-C)."),
) -> None:
    """Run a simulated ATI Net F/T box (RDT over UDP, netftapi2.xml over HTTP, READCALINFO)."""
    from drivers.sim.netft_server import SimFaults, SimNetFTServer

    if signal_kind not in ("sine", "zero"):
        raise typer.BadParameter(f"--signal must be 'sine' or 'zero', got {signal_kind!r}")
    faults = SimFaults(
        drop_prob=drop_prob,
        duplicate_prob=dup_prob,
        reorder_prob=reorder_prob,
        malformed_prob=malformed_prob,
        status=int(status, 0),
        seed=seed,
    )
    server = SimNetFTServer(
        host,
        port,
        http_port=http_port,
        calinfo_port=None if calinfo_port < 0 else calinfo_port,
        rate_hz=rate_hz,
        buffer_size=buffer_size,
        source=_sine_source if signal_kind == "sine" else _zero_source,
        counts_per_force=cpf,
        counts_per_torque=cpt,
        force_unit=force_unit,
        torque_unit=torque_unit,
        noise_force_n=noise_n,
        noise_torque_nm=noise_nm,
        faults=faults,
    )
    with server:
        typer.echo(
            f"simulated Net F/T on {host}: RDT udp/{server.port}, http/{server.http_port}/netftapi2.xml"
            + (f", calinfo tcp/{server.calinfo_port}" if server.calinfo_port else "")
            + f", {rate_hz:g} Hz"
        )
        _wait(duration_s, lambda: server.error is not None)
    typer.echo(json.dumps(asdict(server.stats)))
    if server.error is not None:
        raise typer.Exit(1)


def _wait(duration_s: float, failed: Callable[[], bool]) -> None:
    """Until the duration ends, Ctrl-C or SIGTERM, or `failed()`."""
    done = threading.Event()
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        previous = signal.signal(signal.SIGTERM, lambda *_: done.set())
    deadline = time.monotonic() + duration_s if duration_s > 0 else math.inf
    try:
        while not done.is_set() and not failed() and time.monotonic() < deadline:
            done.wait(min(0.2, max(0.0, deadline - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def netft_read(
    host: str = typer.Option(..., help="Net F/T box address (the lab box is usually 192.168.1.1)."),
    port: int = typer.Option(49152, help="UDP RDT port."),
    http_port: int = typer.Option(80, help="HTTP port of netftapi2.xml."),
    calinfo_port: int = typer.Option(49151, help="TCP READCALINFO port."),
    calibration: str = typer.Option("auto", help="auto, http, tcp or explicit."),
    cpf: float | None = typer.Option(None, help="Counts per N (explicit calibration)."),
    cpt: float | None = typer.Option(None, help="Counts per N·m (explicit calibration)."),
    mode: str = typer.Option("realtime", help="realtime or buffered."),
    seconds: float = typer.Option(2.0, help="How long to read."),
    bias: bool = typer.Option(False, help="Send a software bias first."),
) -> None:
    """Read a Net F/T box for a while; print the newest sample, the counters and the health."""
    from drivers.netft import NetFTReader

    if mode not in ("realtime", "buffered"):
        raise typer.BadParameter(f"--mode must be realtime or buffered, got {mode!r}")
    if calibration not in ("auto", "http", "tcp", "explicit"):
        raise typer.BadParameter(f"--calibration must be auto, http, tcp or explicit, got {calibration!r}")
    reader = NetFTReader(
        host,
        port=port,
        http_port=http_port,
        calinfo_port=calinfo_port,
        calibration=calibration,  # type: ignore[arg-type]
        counts_per_force=cpf,
        counts_per_torque=cpt,
        mode=mode,  # type: ignore[arg-type]
    )
    with reader:
        if bias:
            reader.bias()
        reader.drain()
        t_end = time.monotonic() + seconds
        drained = 0
        while time.monotonic() < t_end:
            time.sleep(0.01)
            drained += len(reader.drain())  # as the logger would
        stats, health, sample = reader.stats, reader.health(), reader.latest()
    out = {
        "calibration": None if reader.calibration is None else asdict(reader.calibration),
        "rdt_rate_hz": reader.rdt_rate_hz,
        "drained": drained,
        "latest": None if sample is None else {"force_n": sample.force_n, "torque_nm": sample.torque_nm},
        "stats": asdict(stats),
        "health": {"ok": health.ok, "reason": health.reason},
    }
    typer.echo(json.dumps(out, indent=2, default=str))


# ---- `valve netft stream|bias` (the lab sub-app) ------------------------------------------------

_HOST = typer.Option(..., "--host", metavar="HOST", help="Net F/T box address (the lab box is usually 192.168.1.1).")
_PORT = typer.Option(49152, "--port", help="UDP RDT port.")
_HTTP_PORT = typer.Option(80, "--http-port", help="HTTP port of netftapi2.xml.")
_CALINFO_PORT = typer.Option(49151, "--calinfo-port", help="TCP READCALINFO port.")
_CALIBRATION = typer.Option("auto", "--calibration", help="auto, http, tcp or explicit.")
_CPF = typer.Option(None, "--cpf", help="Counts per N (explicit calibration).")
_CPT = typer.Option(None, "--cpt", help="Counts per N·m (explicit calibration).")
_MODE = typer.Option("realtime", "--mode", help="realtime or buffered.")
_START_TIMEOUT = typer.Option(
    2.0, "--start-timeout", min=0.05, max=60.0, help="Longest wait for the stream to (re)start (s)."
)

_CHANNELS = ("Fx", "Fy", "Fz", "Tx", "Ty", "Tz")
_UNITS = ("N", "N", "N", "N·m", "N·m", "N·m")


def _pause(seconds: float) -> None:
    """The live loops' only sleep (the tests replace it to interrupt a loop at a known point)."""
    time.sleep(seconds)


def _make_reader(
    host: str,
    port: int,
    http_port: int,
    calinfo_port: int,
    calibration: str,
    cpf: float | None,
    cpt: float | None,
    mode: str,
    start_timeout_s: float,
) -> NetFTReader:
    from drivers.netft import NetFTReader

    if mode not in ("realtime", "buffered"):
        raise typer.BadParameter(f"--mode must be realtime or buffered, got {mode!r}")
    if calibration not in ("auto", "http", "tcp", "explicit"):
        raise typer.BadParameter(f"--calibration must be auto, http, tcp or explicit, got {calibration!r}")
    try:
        return NetFTReader(
            host,
            port=port,
            http_port=http_port,
            calinfo_port=calinfo_port,
            calibration=calibration,  # type: ignore[arg-type]
            counts_per_force=cpf,
            counts_per_torque=cpt,
            mode=mode,  # type: ignore[arg-type]
            start_timeout_s=start_timeout_s,
        )
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None


@contextlib.contextmanager
def _sigterm_sets(event: threading.Event) -> Iterator[None]:
    """While inside, SIGTERM sets `event` (so a `kill` ends a live loop like Ctrl-C, through the same exit)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, lambda *_: event.set())
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _values(samples: Sequence[WrenchSample]) -> np.ndarray:
    """(n, 6) array: Fx Fy Fz (N), Tx Ty Tz (N·m)."""
    if not samples:
        return np.empty((0, 6))
    return np.array([(*s.force_n, *s.torque_nm) for s in samples], dtype=float)


def _fmt(value: float, spec: str = "+.4f") -> str:
    return "—" if not math.isfinite(value) else format(value, spec)


def _delivered(stats: NetFTStats) -> int:
    return stats.received - stats.duplicates - stats.out_of_order


def _loss_text(stats: NetFTStats) -> str:
    total = _delivered(stats) + stats.lost
    pct = 100.0 * stats.lost / total if total else 0.0
    return f"{stats.lost} ({pct:.3f} %)"


class _StreamView:
    """What `valve netft stream` shows, updated from one drained batch at a time."""

    def __init__(self, reader: NetFTReader) -> None:
        self.reader = reader
        self.t0 = time.monotonic()
        self.t_last = self.t0
        self.window = np.empty((0, 6))
        self.window_rate_hz = 0.0
        self.delivered = 0

    def update(self, samples: list[WrenchSample]) -> None:
        now = time.monotonic()
        dt = now - self.t_last
        self.t_last = now
        self.delivered += len(samples)
        self.window = _values(samples)
        self.window_rate_hz = len(samples) / dt if dt > 0 else 0.0

    def render(self, note: str = "") -> Group:
        reader, stats = self.reader, self.reader.stats
        health = reader.health()
        latest = reader.latest()
        cal = reader.calibration
        newest = (*latest.force_n, *latest.torque_nm) if latest is not None else (math.nan,) * 6
        w = self.window
        title = f"[bold]Net F/T {escape(reader.host)}:{reader.port}[/] ({reader.mode}" + (
            f", calibration {cal.source}: {cal.counts_per_force:g} counts/{escape(cal.force_unit)}, "
            f"{cal.counts_per_torque:g} counts/{escape(cal.torque_unit)})"
            if cal is not None
            else ")"
        )
        values = Table()
        values.add_column("")
        values.add_column("unit")
        values.add_column("newest", justify="right")
        for name in ("mean", "σ", "min", "max"):
            values.add_column(name, justify="right")
        for i, (name, unit) in enumerate(zip(_CHANNELS, _UNITS, strict=True)):
            mean, sigma, low, high = (
                (w[:, i].mean(), w[:, i].std(), w[:, i].min(), w[:, i].max()) if len(w) else ((math.nan,) * 4)
            )
            values.add_row(name, unit, _fmt(newest[i]), _fmt(mean), _fmt(sigma, ".4f"), _fmt(low), _fmt(high))
        verdict = "[green]ok[/]" if health.ok else f"[red]NOT OK[/]: {escape(health.reason)}"
        counters = Table.grid(padding=(0, 2))
        counters.add_row(
            f"elapsed {time.monotonic() - self.t0:.1f} s",
            f"rate {self.window_rate_hz:,.0f} Hz received, box {stats.rate_hz:,.0f} Hz",
            f"newest {1e3 * stats.newest_age_s:.1f} ms old" if math.isfinite(stats.newest_age_s) else "no sample yet",
        )
        counters.add_row(
            f"received {stats.received:,}",
            f"lost {_loss_text(stats)}",
            f"duplicates {stats.duplicates}, out of order {stats.out_of_order}, malformed {stats.malformed}",
        )
        counters.add_row(
            f"status 0x{health.status:08X}",
            f"warnings {stats.status_warnings}, errors {stats.status_errors}, restarts {stats.restarts}",
            f"health {verdict}",
        )
        parts: list[Any] = [title, values, counters]
        if note:
            parts.append(note)
        return Group(*parts)


def stream(
    host: str = _HOST,
    port: int = _PORT,
    http_port: int = _HTTP_PORT,
    calinfo_port: int = _CALINFO_PORT,
    calibration: str = _CALIBRATION,
    cpf: float | None = _CPF,
    cpt: float | None = _CPT,
    mode: str = _MODE,
    duration_s: float = typer.Option(0.0, "--duration", min=0.0, help="Stop after this many seconds (0 = Ctrl-C)."),
    refresh_hz: float = typer.Option(4.0, "--refresh-hz", min=0.5, max=30.0, help="Display refreshes per second."),
    start_timeout_s: float = _START_TIMEOUT,
) -> None:
    """Watch a Net F/T box live: the wrench, the receive rate and the loss counters, until Ctrl-C or --duration."""
    reader = _make_reader(host, port, http_port, calinfo_port, calibration, cpf, cpt, mode, start_timeout_s)
    stop = threading.Event()
    view: _StreamView | None = None
    interrupted = False
    period = 1.0 / refresh_hz
    deadline = time.monotonic() + duration_s if duration_s > 0 else math.inf
    try:
        with _sigterm_sets(stop), reader:
            reader.drain()  # what arrived while starting
            view = _StreamView(reader)
            with Live(view.render(), console=console, auto_refresh=False, transient=False) as live:
                try:
                    while not stop.is_set() and time.monotonic() < deadline:
                        _pause(max(0.0, min(period, deadline - time.monotonic())))
                        view.update(reader.drain())
                        live.update(view.render(), refresh=True)
                except KeyboardInterrupt:
                    interrupted = True
                    live.update(view.render("interrupted (Ctrl-C): stopping the stream"), refresh=True)
            if not console.is_terminal:  # Live leaves its last line open when it only renders once, at the end
                console.line()
    except KeyboardInterrupt:  # while connecting or closing
        interrupted = True
    except (NetFTError, OSError, ValueError) as exc:
        error(escape(str(exc)))
        raise typer.Exit(1) from None
    stats = reader.stats
    why = "interrupted" if interrupted else "stopped"
    console.print(
        f"{why}: stream stopped (stop sent to {escape(host)}); received {stats.received:,}, delivered "
        f"{_delivered(stats):,}, lost {_loss_text(stats)}, duplicates {stats.duplicates}, "
        f"out of order {stats.out_of_order}, malformed {stats.malformed}",
        soft_wrap=True,
        highlight=False,
    )


def _collect(reader: NetFTReader, seconds: float) -> np.ndarray:
    """Every sample for `seconds` (at least one), as an (n, 6) array."""
    reader.drain()
    end = time.monotonic() + seconds
    samples: list[WrenchSample] = []
    while True:
        _pause(min(0.02, max(0.0, end - time.monotonic())))
        samples += reader.drain()
        if time.monotonic() >= end and samples:
            return _values(samples)
        if time.monotonic() >= end + 1.0:  # a stream that stopped: the reader's health says why
            raise NetFTError(f"no samples from {reader.host} in {seconds + 1.0:g} s ({reader.health().reason})")


def bias(
    host: str = _HOST,
    port: int = _PORT,
    http_port: int = _HTTP_PORT,
    calinfo_port: int = _CALINFO_PORT,
    calibration: str = _CALIBRATION,
    cpf: float | None = _CPF,
    cpt: float | None = _CPT,
    mode: str = _MODE,
    seconds: float = typer.Option(0.5, "--seconds", min=0.01, max=60.0, help="Averaging window before and after (s)."),
    start_timeout_s: float = _START_TIMEOUT,
) -> None:
    """Send the software bias (0x0042), confirm the stream restarts, show the mean wrench before and after.

    Unload the sensor first: the bias makes the current load read as zero (until the next bias or a power cycle).
    """
    reader = _make_reader(host, port, http_port, calinfo_port, calibration, cpf, cpt, mode, start_timeout_s)
    try:
        with reader:
            before = _collect(reader, seconds)
            starts = reader.stats.start_requests
            t_sent = time.monotonic_ns()
            reader.bias()  # returns once the first record of the new stream arrived, else raises
            restart_ms = (time.monotonic_ns() - t_sent) / 1e6
            latest = reader.latest()
            restarted = latest is not None and latest.t_mono_ns >= t_sent
            start_requests = reader.stats.start_requests - starts
            after = _collect(reader, seconds)
            health = reader.health()
    except KeyboardInterrupt:
        console.print("interrupted (Ctrl-C): stream stopped, bias state unknown")
        raise typer.Exit(130) from None
    except (NetFTError, OSError, ValueError) as exc:
        error(escape(str(exc)) + " (stop was sent)")
        raise typer.Exit(1) from None
    if not restarted:  # bias() returned, so this should not happen: say so rather than claim success
        error("bias sent but no sample of a restarted stream arrived")
        raise typer.Exit(1)
    table = Table(title=f"software bias on {escape(host)}", title_justify="left")
    table.add_column("")
    table.add_column("unit")
    table.add_column(f"before (mean of {len(before)})", justify="right")
    table.add_column(f"after (mean of {len(after)})", justify="right")
    table.add_column("after σ", justify="right")
    for i, (name, unit) in enumerate(zip(_CHANNELS, _UNITS, strict=True)):
        table.add_row(name, unit, _fmt(before[:, i].mean()), _fmt(after[:, i].mean()), _fmt(after[:, i].std(), ".4f"))
    console.print(table)
    console.print(
        f"[green]bias sent[/]; the stream restarted within {restart_ms:.1f} ms ({start_requests} start "
        f"request(s)); health " + ("[green]ok[/]" if health.ok else f"[red]NOT OK[/]: {escape(health.reason)}"),
        soft_wrap=True,
        highlight=False,
    )


def register(app: typer.Typer) -> None:
    """Add the `netft` group (sim, read, stream, bias) and the old top-level spellings as hidden aliases."""
    netft_app = typer.Typer(
        name="netft",
        help="ATI Net F/T: sim (a simulated box), read, stream (watch it live), bias.",
        no_args_is_help=True,
    )
    netft_app.command(name="sim")(sim_netft)
    netft_app.command(name="read")(netft_read)
    netft_app.command(name="stream")(stream)
    netft_app.command(name="bias")(bias)
    app.add_typer(netft_app, name="netft")
    app.command("sim-netft", hidden=True)(moved("sim-netft", "netft sim", sim_netft))
    app.command("netft-read", hidden=True)(moved("netft-read", "netft read", netft_read))
