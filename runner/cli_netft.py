"""`valve sim-netft` (a simulated Net F/T box on this machine) and `valve netft-read` (check a box).

runner/cli.py wires these in with `cli_netft.register(app)`.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict

import typer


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


def register(app: typer.Typer) -> None:
    """Add `sim-netft` and `netft-read` to the `valve` app."""
    app.command("sim-netft")(sim_netft)
    app.command("netft-read")(netft_read)
