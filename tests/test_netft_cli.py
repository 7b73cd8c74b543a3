"""`valve netft stream|bias`, the reader's fault counters in both streaming modes, and the benchmark's
accounting, against the simulated box on 127.0.0.1 only.

Every wait is a bounded poll on a condition; nothing here asserts how fast anything is.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from drivers.netft import CMD_SET_SOFTWARE_BIAS, CMD_STOP, NetFTReader
from drivers.sim.netft_server import SimFaults, SimNetFTServer
from runner.bench.netft import bench_netft
from runner.cli import netft as cli_netft
from tests.test_netft import LOOPBACK, RATE, constant, wait_for  # the same box and helpers


@pytest.fixture
def valve() -> Callable[..., Any]:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """The valve command, as runner/cli/__init__.py builds it."""

    cli_netft.register(app)
    runner = CliRunner()
    return lambda *args, **kw: runner.invoke(app, list(args), **kw)


@pytest.fixture
def box() -> Iterator[SimNetFTServer]:
    with SimNetFTServer(LOOPBACK, 0, rate_hz=RATE, source=constant) as server:
        yield server
        assert server.error is None


def box_args(box: SimNetFTServer) -> list[str]:
    return ["--host", LOOPBACK, "--port", str(box.port), "--http-port", str(box.http_port)]


def assert_stopped(box: SimNetFTServer) -> None:
    """The reader's last word to the box was stop, and no receiver thread is left behind."""
    wait_for(lambda: box.stats.stops >= 1 and not box.streaming, "stop seen by the box")
    assert box.commands[-1][:2] == (CMD_STOP, 0)
    assert not [t.name for t in threading.enumerate() if t.name == "netft-rx"]


def pause_then(action: Callable[[int], None]) -> Callable[[float], None]:
    """A replacement for cli_netft._pause that runs `action(call_number)` before sleeping."""
    calls = [0]

    def pause(seconds: float) -> None:
        calls[0] += 1
        action(calls[0])
        time.sleep(seconds)

    return pause


# The sub-app ---------------------------------------------------------------------------------------
def test_netft_group_has_sim_read_stream_and_bias_and_the_old_spellings_say_where_they_went(valve) -> None:
    help_text = valve("netft", "--help").output
    for name in ("sim", "read", "stream", "bias"):
        assert name in help_text
    for command in (["netft", "stream"], ["netft", "bias"]):
        text = valve(*command, "--help").output
        for option in ("--host", "--port", "--http-port", "--calinfo-port", "--calibration", "--cpf", "--cpt"):
            assert option in text, (command, option)
    assert "--duration" in valve("netft", "stream", "--help").output
    assert "--seconds" in valve("netft", "read", "--help").output
    assert "--rate-hz" in valve("netft", "sim", "--help").output
    top = valve("--help").output
    assert "sim-netft" not in top and "netft-read" not in top  # hidden aliases
    old = valve("sim-netft", "--port", "0", "--http-port", "0", "--calinfo-port", "-1", "--duration", "0.05")
    assert old.exit_code == 0, old.output
    assert "`valve netft sim`" in old.stderr and "`valve netft sim`" not in old.stdout
    assert "`valve netft read`" in valve("netft-read", "--host", "127.0.0.1", "--port", "1", "--seconds", "0").stderr
    assert valve("netft", "stream").exit_code == 2  # --host is required: no address is ever assumed


# stream --------------------------------------------------------------------------------------------
def test_stream_shows_the_wrench_and_the_counters_then_sends_stop(box, valve) -> None:
    box.faults.drop = {10, 20, 21}
    done = valve("netft", "stream", *box_args(box), "--duration", "0.4", "--refresh-hz", "10")
    assert done.exit_code == 0, done.output
    out = done.output
    for value in ("+1.5000", "-2.0000", "+10.0000", "+0.2500", "-0.5000", "+0.1250"):
        assert value in out, value
    assert "lost 3 (" in out and "duplicates 0, out of order 0, malformed 0" in out
    assert "box 2,000 Hz" in out and "health ok" in out
    assert "stopped: stream stopped" in out
    assert_stopped(box)


def test_stream_explicit_calibration_scales_the_counts(box, valve) -> None:
    done = valve("netft", "stream", *box_args(box), "--cpf", "2e6", "--cpt", "4e6", "--duration", "0.2")
    assert done.exit_code == 0, done.output
    assert "+5.0000" in done.output and "+0.0312" in done.output  # Fz 10/2, Tz 0.125/4
    assert box.stats.http_requests == 0
    assert_stopped(box)


def test_stream_ctrl_c_exits_cleanly_and_sends_stop(box, valve, monkeypatch) -> None:
    def interrupt(call: int) -> None:
        if call == 3:
            raise KeyboardInterrupt

    monkeypatch.setattr(cli_netft, "_pause", pause_then(interrupt))
    done = valve("netft", "stream", *box_args(box), "--refresh-hz", "20")  # no --duration: only Ctrl-C ends it
    assert done.exit_code == 0, done.output
    assert "interrupted" in done.output and "Traceback" not in done.output and "Aborted" not in done.output
    assert "+10.0000" in done.output
    assert_stopped(box)


def test_stream_sigterm_ends_it_like_ctrl_c(box, valve, monkeypatch) -> None:
    before = signal.getsignal(signal.SIGTERM)

    def terminate(call: int) -> None:
        if call == 2:
            assert signal.getsignal(signal.SIGTERM) is not before  # or this would end pytest
            signal.raise_signal(signal.SIGTERM)

    monkeypatch.setattr(cli_netft, "_pause", pause_then(terminate))
    done = valve("netft", "stream", *box_args(box), "--refresh-hz", "20")
    assert done.exit_code == 0, done.output
    assert "stopped: stream stopped" in done.output
    assert signal.getsignal(signal.SIGTERM) is before  # handed back
    assert_stopped(box)


def test_stream_without_a_box_fails_clearly(valve) -> None:
    with SimNetFTServer(LOOPBACK, 0, http_port=None) as silent:
        silent.faults.ignore_starts = 10**6  # a box that never answers
        args = ["--host", LOOPBACK, "--port", str(silent.port), "--cpf", "1e6", "--cpt", "1e6"]
        done = valve("netft", "stream", *args, "--start-timeout", "0.2")
        assert done.exit_code == 1
        assert "no RDT record" in done.output and "Traceback" not in done.output
        wait_for(lambda: silent.stats.stops >= 1, "stop after the failed start")


# bias ----------------------------------------------------------------------------------------------
def test_bias_shows_before_and_after_and_confirms_the_restart(box, valve) -> None:
    done = valve("netft", "bias", *box_args(box), "--seconds", "0.1")
    assert done.exit_code == 0, done.output
    rows = {line.split("│")[1].strip(): line for line in done.output.splitlines() if line.count("│") >= 6}
    assert "+10.0000" in rows["Fz"] and "+0.0000" in rows["Fz"]
    assert "-0.5000" in rows["Ty"] and "+0.0000" in rows["Ty"]
    assert "stream restarted" in done.output and "health ok" in done.output
    assert box.stats.biases == 1 and box.stats.starts == 2
    commands = [c[0] for c in box.commands]
    assert commands.index(CMD_SET_SOFTWARE_BIAS) < len(commands) - 1
    assert_stopped(box)


def test_bias_fails_clearly_when_the_stream_does_not_restart(box, valve, monkeypatch) -> None:
    def box_goes_deaf(call: int) -> None:
        box.faults.ignore_starts = 10**6  # from now on every start request is "lost"

    monkeypatch.setattr(cli_netft, "_pause", pause_then(box_goes_deaf))
    done = valve("netft", "bias", *box_args(box), "--seconds", "0.05", "--start-timeout", "0.2")
    assert done.exit_code == 1
    assert "no RDT record" in done.output and "stop was sent" in done.output and "Traceback" not in done.output
    assert box.stats.biases == 1
    wait_for(lambda: box.commands[-1][:2] == (CMD_STOP, 0), "stop after the failed restart")


# Fault counters in both streaming modes ----------------------------------------------------------------
DROP, DUPLICATE, REORDER, MALFORMED = {10, 40, 41}, {20, 55}, {30, 62}, {15, 50}


@pytest.mark.parametrize("mode", ["realtime", "buffered"])
def test_every_counter_equals_what_was_injected(mode) -> None:
    faults = SimFaults(drop=set(DROP), duplicate=set(DUPLICATE), reorder=set(REORDER),
                       malformed_before=set(MALFORMED))  # fmt: skip
    buffer_size = 8 if mode == "buffered" else 1
    with SimNetFTServer(LOOPBACK, 0, rate_hz=RATE, source=constant, faults=faults, buffer_size=buffer_size) as box:
        kw = {"port": box.port, "http_port": box.http_port, "mode": mode, "lease_s": 0}
        with NetFTReader(LOOPBACK, **kw) as reader:
            wait_for(lambda: reader.latest() is not None and reader.latest().rdt_sequence >= 100, "record 100")
            stats = reader.stats
            got = [s.rdt_sequence for s in reader.drain()]
    assert box.stats.dropped == len(DROP) and box.stats.duplicated == len(DUPLICATE)
    assert box.stats.reordered == len(REORDER) and box.stats.malformed_sent == len(MALFORMED)
    assert stats.lost == len(DROP) + len(REORDER)  # a late record is discarded: it stays lost
    assert stats.duplicates == len(DUPLICATE)
    assert stats.out_of_order == len(REORDER)
    assert stats.malformed == len(MALFORMED)
    assert stats.resyncs == stats.restarts == stats.buffer_overflows == 0
    assert got == [n for n in range(1, got[-1] + 1) if n not in DROP | REORDER]  # each delivered once, in order
    if mode == "buffered":
        assert stats.datagrams - stats.malformed < stats.received  # several records per datagram


# The benchmark's accounting ------------------------------------------------------------------------
@pytest.mark.parametrize(("mode", "box_in_process"), [("realtime", True), ("buffered", True), ("realtime", False)])
def test_bench_accounts_for_every_injected_fault(mode, box_in_process) -> None:
    faults = SimFaults(drop=set(DROP), duplicate=set(DUPLICATE), reorder=set(REORDER),
                       malformed_before=set(MALFORMED))  # fmt: skip
    r = bench_netft(0.3, 1000, mode, 100, faults=faults, lease_s=0, box_in_process=box_in_process)
    box = r["box_stats"]
    assert r["box_error"] is None and box["late_skipped"] == 0
    assert (box["dropped"], box["duplicated"], box["reordered"], box["malformed_sent"]) == (3, 2, 2, 2)
    assert r["lost"] == box["dropped"] + box["reordered"]
    assert r["duplicates"] == box["duplicated"] and r["out_of_order"] == box["reordered"]
    assert r["malformed"] == box["malformed_sent"]
    # ft_sequence tells the same story as rdt_sequence: every record not delivered was one of those
    assert r["missing"] == r["expected"] - r["delivered"] == r["lost"]
    assert r["delivered"] == r["received"] - r["duplicates"] - r["out_of_order"]
    assert not r["zero_loss"]
    assert r["loop_ticks"] + r["loop_skipped_deadlines"] == 30 and r["stop_seen"]


def test_bench_quick_option_and_argument_checks() -> None:
    with pytest.raises(ValueError, match="mode"):
        bench_netft(mode="multi")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="duration_s"):
        bench_netft(duration_s=0)
    r = bench_netft(rate_hz=500, quick=True, box_in_process=True, log_to_mcap=False, noise=False)
    assert r["duration_s"] == 3.0 and r["nominal"] == 1500
    assert r["loop_ticks"] + r["loop_skipped_deadlines"] == 300
    assert r["expected"] >= r["delivered"] > 0 and r["stop_seen"]
