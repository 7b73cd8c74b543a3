"""Net F/T reader against the simulated box, on 127.0.0.1 only.

Every wait is a bounded poll on a condition, never an assertion about speed.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from drivers.base import WrenchSensor
from drivers.netft import (
    CMD_START_REALTIME,
    CMD_STOP,
    RECORD,
    STATUS_MONITOR_LATCHED,
    STATUS_SATURATION,
    Calibration,
    NetFTError,
    NetFTReader,
    classify_status,
    force_unit_to_newton,
    pack_request,
    parse_netftapi2,
    torque_unit_to_newton_meter,
)
from drivers.sim.netft_server import SimFaults, SimNetFTServer
from runner.cli.netft import register

LOOPBACK = "127.0.0.1"
RATE = 2000.0
FORCE = (1.5, -2.0, 10.0)
TORQUE = (0.25, -0.5, 0.125)


def constant(t_s: float) -> tuple[tuple[float, ...], tuple[float, ...]]:
    return FORCE, TORQUE


def wait_for(pred: Callable[[], Any], what: str, timeout: float = 3.0) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(0.002)
    raise AssertionError(f"timed out waiting for {what}")


def wait_rdt(reader: NetFTReader, n: int) -> None:
    def reached() -> bool:
        s = reader.latest()
        return s is not None and n <= s.rdt_sequence < n + 100_000

    wait_for(reached, f"rdt_sequence {n}")


def wait_unhealthy(reader: NetFTReader, what: str) -> Any:
    def check() -> Any:
        health = reader.health()
        return None if health.ok else health

    return wait_for(check, what)


def closed_port() -> int:
    """A loopback port nobody listens on (bound, then released)."""
    with socket.socket() as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


@contextmanager
def running(
    faults: SimFaults | None = None, reader_kw: dict[str, Any] | None = None, **server_kw: Any
) -> Iterator[tuple[SimNetFTServer, NetFTReader]]:
    server_kw.setdefault("rate_hz", RATE)
    server_kw.setdefault("source", constant)
    with SimNetFTServer(LOOPBACK, 0, faults=faults, **server_kw) as box:
        kw: dict[str, Any] = {"port": box.port, "http_port": box.http_port, "lease_s": 0}
        kw.update(reader_kw or {})
        with NetFTReader(LOOPBACK, **kw) as reader:
            yield box, reader
        assert box.error is None


def assert_wrench(sample: Any, force: tuple[float, ...], torque: tuple[float, ...]) -> None:
    assert sample.force_n == pytest.approx(force, abs=1e-5)
    assert sample.torque_nm == pytest.approx(torque, abs=1e-5)


# Pure functions ----------------------------------------------------------------------------------
def test_units_converted_or_refused() -> None:
    assert torque_unit_to_newton_meter("Nmm") == 1e-3
    assert torque_unit_to_newton_meter("N-mm") == 1e-3
    assert torque_unit_to_newton_meter("Nm") == torque_unit_to_newton_meter("N-m") == 1.0
    assert force_unit_to_newton("N") == 1.0
    assert force_unit_to_newton("kN") == 1000.0
    with pytest.raises(ValueError, match="'furlong'"):
        force_unit_to_newton("furlong")
    with pytest.raises(ValueError, match="'mNm'"):
        Calibration(1e6, 1e6, "N", "mNm")
    with pytest.raises(ValueError, match="counts_per_force"):
        Calibration(0, 1e6)


def test_request_packing_and_status_classes() -> None:
    assert pack_request(CMD_START_REALTIME, 1000) == bytes.fromhex("12340002000003e8")
    assert pack_request(CMD_STOP) == bytes.fromhex("1234000000000000")
    with pytest.raises(ValueError, match="4294967296"):
        pack_request(CMD_START_REALTIME, 2**32)
    assert classify_status(0) == "ok"
    assert classify_status(STATUS_MONITOR_LATCHED) == "warning"
    assert classify_status(STATUS_SATURATION) == "saturation"
    assert classify_status(0x80000001) == "error"


def test_parse_netftapi2_fields() -> None:
    xml = (
        b'<?xml version="1.0"?><netft xmlns="urn:x"><prodname>Net F/T</prodname>'
        b"<cfgcpf> 1000000 </cfgcpf><cfgcpt>1000</cfgcpt><scfgfu>N</scfgfu><scfgtu>Nmm</scfgtu>"
        b"<comrdtrate>7000</comrdtrate><comrdtbsiz>10</comrdtbsiz><runstat>0</runstat></netft>"
    )
    cal, info = parse_netftapi2(xml)
    assert (cal.counts_per_force, cal.counts_per_torque, cal.source) == (1e6, 1000.0, "http")
    assert cal.newton_meter_per_count == pytest.approx(1e-6)
    assert (info.prodname, info.rdt_rate_hz, info.rdt_buffer_size, info.runstat) == ("Net F/T", 7000.0, 10, 0)


def test_constructor_validation_and_from_config() -> None:
    with pytest.raises(ValueError, match="counts_per_torque"):
        NetFTReader(LOOPBACK, counts_per_force=1e6)
    with pytest.raises(ValueError, match="'http'"):
        NetFTReader(LOOPBACK, counts_per_force=1e6, counts_per_torque=1e6, calibration="http")
    with pytest.raises(ValueError, match="stale_limit"):
        NetFTReader.from_config({"host": LOOPBACK, "stale_limit": 0.1})
    reader = NetFTReader.from_config(
        {"host": LOOPBACK, "port": 1, "calibration": "explicit", "counts_per_force": 2e6,
         "counts_per_torque": 3e6, "stale_after_s": 0.2, "rdt_rate_hz": 1000}
    )  # fmt: skip
    assert (reader.port, reader.stale_after_s, reader.rdt_rate_hz) == (1, 0.2, 1000)
    assert isinstance(reader, WrenchSensor)
    health = reader.health()
    assert not health.ok and "no sample yet" in health.reason
    reader.close()


# Calibration sources -------------------------------------------------------------------------------
def test_http_calibration_scales_counts_including_nmm() -> None:
    with running(counts_per_force=250_000, counts_per_torque=4000, torque_unit="N-mm") as (box, reader):
        assert reader.calibration is not None and reader.calibration.source == "http"
        assert_wrench(reader.latest(), FORCE, TORQUE)
        assert box.stats.http_requests == 1


def test_explicit_counts_are_used_and_box_not_asked() -> None:
    kw = {"counts_per_force": 2e6, "counts_per_torque": 4e6}
    with running(reader_kw=kw) as (box, reader):  # box streams with 1e6 counts per unit
        assert_wrench(reader.latest(), tuple(f / 2 for f in FORCE), tuple(t / 4 for t in TORQUE))
        assert box.stats.http_requests == 0


def test_calinfo_over_tcp_is_the_fallback() -> None:
    server_kw = {"http_port": None, "calinfo_port": 0, "counts_per_torque": 1000, "torque_unit": "Nmm"}
    with SimNetFTServer(LOOPBACK, 0, rate_hz=RATE, source=constant, **server_kw) as box:
        kw = {"port": box.port, "http_port": closed_port(), "calinfo_port": box.calinfo_port, "lease_s": 0}
        with NetFTReader(LOOPBACK, **kw) as reader:
            assert reader.calibration == Calibration(1_000_000, 1000, "N", "N-mm", "tcp")
            assert_wrench(reader.latest(), FORCE, TORQUE)
        assert box.stats.calinfo_requests == 1


def test_unknown_unit_is_refused_naming_it() -> None:
    with SimNetFTServer(LOOPBACK, 0, calinfo_port=0, xml_overrides={"scfgtu": "lbf-furlong"}) as box:
        reader = NetFTReader(LOOPBACK, port=box.port, http_port=box.http_port, calinfo_port=box.calinfo_port)
        with pytest.raises(ValueError, match="lbf-furlong"):
            reader.start()
        assert box.stats.calinfo_requests == 0  # a refused unit is not papered over by another source
        assert box.stats.starts == 0


def test_no_calibration_source_fails_clearly() -> None:
    reader = NetFTReader(LOOPBACK, port=closed_port(), http_port=closed_port(), calinfo_port=closed_port())
    with pytest.raises(NetFTError, match="counts_per_force"):
        reader.start()


def test_start_fails_clearly_without_a_box() -> None:
    kw = {"counts_per_force": 1e6, "counts_per_torque": 1e6, "start_timeout_s": 0.3, "start_retry_s": 0.05}
    reader = NetFTReader(LOOPBACK, port=closed_port(), **kw)
    with pytest.raises(NetFTError, match="no RDT record"):
        reader.start()
    assert reader.stats.start_requests >= 2
    assert not reader._thread.is_alive()


# Sequence accounting -------------------------------------------------------------------------------
def test_drops_counted_exactly() -> None:
    dropped = {10, 20, 21, 50}
    with running(SimFaults(drop=set(dropped))) as (box, reader):
        wait_rdt(reader, 80)
        stats = reader.stats
        got = [s.rdt_sequence for s in reader.drain()]
    assert stats.lost == len(dropped) == box.stats.dropped
    assert dropped.isdisjoint(got) and got[:9] == list(range(1, 10))
    assert stats.out_of_order == stats.duplicates == 0


def test_rdt_wraparound_is_not_counted_as_loss() -> None:
    start = 2**32 - 20
    faults = SimFaults(drop={2**32 - 1, 0, 3})
    with running(faults, rdt_start=start) as (_, reader):
        wait_rdt(reader, 30)
        stats = reader.stats
        got = [s.rdt_sequence for s in reader.drain()]
    assert stats.lost == 3
    assert stats.out_of_order == 0
    assert got[0] == start and 2**32 - 2 in got and 1 in got


def test_duplicates_and_reordering_counted() -> None:
    faults = SimFaults(duplicate={5, 6}, reorder={30})
    with running(faults) as (_, reader):
        wait_rdt(reader, 60)
        stats = reader.stats
        got = [s.rdt_sequence for s in reader.drain()]
    assert stats.duplicates == 2
    assert stats.out_of_order == 1
    assert stats.lost == 1  # the late record 30 is discarded: the consumer never got it
    assert got == sorted(set(got)) and 30 not in got


def test_malformed_datagrams_counted_and_survived() -> None:
    with running(SimFaults(malformed_before={10, 11, 12})) as (box, reader):
        wait_rdt(reader, 40)
        assert reader.stats.malformed == 3 == box.stats.malformed_sent
        assert reader.stats.lost == 0
        assert reader.health().ok


def test_buffered_mode_parses_k_records_per_datagram() -> None:
    with running(buffer_size=8, reader_kw={"mode": "buffered"}) as (box, reader):
        wait_rdt(reader, 80)
        assert box.commands[0][0] == 0x0003  # start buffered streaming
    stats = reader.stats  # final: the receiver has stopped
    assert stats.received >= 80
    assert stats.received == 8 * stats.datagrams
    assert stats.lost == stats.malformed == 0


def test_drain_hands_every_sample_once_oldest_first() -> None:
    with running() as (_, reader):
        wait_rdt(reader, 20)
        first = [s.rdt_sequence for s in reader.drain()]
        wait_rdt(reader, first[-1] + 20)
        second = [s.rdt_sequence for s in reader.drain()]
    assert first == list(range(1, len(first) + 1))
    assert second[0] == first[-1] + 1
    assert second == list(range(second[0], second[0] + len(second)))


# Stream control ------------------------------------------------------------------------------------
def test_start_is_retried_until_the_first_record() -> None:
    with running(SimFaults(ignore_starts=3), reader_kw={"start_retry_s": 0.02}) as (box, reader):
        assert reader.latest() is not None
        assert box.stats.starts_ignored == 3
        assert reader.stats.start_requests >= 4


def test_bias_sends_0x0042_and_restarts_the_stream() -> None:
    with running() as (box, reader):
        assert_wrench(reader.latest(), FORCE, TORQUE)
        reader.bias()
        wait_for(lambda: abs(reader.latest().force_n[2]) < 1e-5, "biased samples")
        assert_wrench(reader.latest(), (0, 0, 0), (0, 0, 0))
        assert box.stats.biases == 1 and box.stats.starts == 2
        assert reader.stats.restarts == 0  # restarted by bias(), not by the silence watchdog
        wait_rdt(reader, 20)
        assert reader.stats.lost == reader.stats.out_of_order == 0  # the restart is not a gap


def test_close_sends_stop_and_releases_everything() -> None:
    with SimNetFTServer(LOOPBACK, 0, rate_hz=RATE) as box:
        with NetFTReader(LOOPBACK, port=box.port, http_port=box.http_port, lease_s=0) as reader:
            assert box.streaming
        assert reader._thread is not None and not reader._thread.is_alive()
        assert reader._sock is not None and reader._sock.fileno() == -1
        wait_for(lambda: box.stats.stops >= 1, "stop seen by the box")
        assert not box.streaming
        assert box.commands[-1][:2] == (CMD_STOP, 0)
        reader.close()  # idempotent


def test_lease_is_renewed_without_loss() -> None:
    with running(reader_kw={"lease_s": 0.05}) as (box, reader):  # 100 records per lease at 2 kHz
        wait_for(lambda: box.stats.starts >= 4, "lease renewals")
        assert (CMD_START_REALTIME, 100) in {c[:2] for c in box.commands}
        stats = reader.stats
    assert stats.lost == stats.out_of_order == stats.resyncs == 0
    assert stats.restart_gap == 0  # a real-time box renews seamlessly


def test_records_a_restart_left_out_are_counted_from_ft_sequence() -> None:
    # rdt_sequence starts again at 1 on every start request, so only ft_sequence (the box's 7000 Hz clock)
    # shows records that neither stream sent: here 1000 Hz (7 ft ticks a record), and a renewal after
    # which the box's first record is 5 records late, 2 of them the new stream's own (rdt 3 comes first).
    reader = NetFTReader(LOOPBACK, counts_per_force=1e6, counts_per_torque=1e6, lease_s=0)
    ft0, t = 1_000_000, 0
    for rdt in range(1, 11):
        reader._on_record(t, (rdt, ft0 + 7 * (rdt - 1), 0, 0, 0, 0, 0, 0, 0))
    reader._restart_pending = True
    reader._on_record(t, (3, ft0 + 7 * 9 + 7 * 6, 0, 0, 0, 0, 0, 0, 0))  # 5 records due in between
    stats = reader.stats
    assert stats.lost == 2  # rdt 1 and 2 of the new stream
    assert stats.restart_gap == 3  # the other 3: never sent by either stream
    assert stats.out_of_order == stats.resyncs == 0
    reader.close()


# Health --------------------------------------------------------------------------------------------
def test_stale_after_the_box_stops() -> None:
    with SimNetFTServer(LOOPBACK, 0, rate_hz=RATE) as box:
        reader = NetFTReader(LOOPBACK, port=box.port, http_port=box.http_port, lease_s=0, stale_after_s=0.05)
        reader.start()
    try:
        health = wait_unhealthy(reader, "stale health")
        assert "stale" in health.reason and health.age_s > 0.05
    finally:
        reader.close()
    assert "closed" in reader.health().reason


def test_saturation_makes_health_not_ok_and_is_sticky() -> None:
    faults = SimFaults()
    with running(faults) as (_, reader):
        assert reader.health().ok
        faults.status = STATUS_SATURATION
        wait_for(lambda: reader.latest().status == STATUS_SATURATION, "saturated records")
        health = reader.health()
        assert not health.ok and health.status == STATUS_SATURATION
        assert "device status 0x80020000 (saturation" in health.reason
        # A short episode between two checks is still reported once.
        faults.status = 0
        wait_for(lambda: reader.latest().status == 0, "healthy records again")
        reader.health()  # may still report the tail of the first episode
        assert reader.health().ok
        before = reader.stats.saturations
        faults.status = STATUS_SATURATION
        wait_for(lambda: reader.stats.saturations > before, "a second episode")
        faults.status = 0
        wait_for(lambda: reader.latest().status == 0, "healthy records again")
        sticky = reader.health()
        assert not sticky.ok and "since the last check" in sticky.reason
        assert reader.health().ok
        assert reader.stats.saturations == reader.stats.status_errors > 0


def test_latched_warning_is_counted_and_reset() -> None:
    faults = SimFaults(status=STATUS_MONITOR_LATCHED)
    with running(faults) as (box, reader):
        assert reader.health().ok and reader.stats.status_warnings > 0
        reader.reset_latch()
        wait_for(lambda: reader.latest().status == 0, "latch reset")
        assert box.stats.latch_resets == 1 and box.stats.starts == 2


def test_stalled_ft_sequence_is_a_fault() -> None:
    with running(SimFaults(stall_ft_from=20), reader_kw={"ft_stall_limit": 5}) as (_, reader):
        health = wait_unhealthy(reader, "stall fault")
        assert "ft_sequence stalled" in health.reason
        assert reader.stats.ft_stalls >= 5


# The simulated box on the wire ---------------------------------------------------------------------
def test_sim_honours_sample_count_and_one_client_at_a_time() -> None:
    with (
        SimNetFTServer(LOOPBACK, 0, rate_hz=RATE, http_port=None) as box,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as a,
        socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as b,
    ):
        a.settimeout(0.3)
        a.connect((LOOPBACK, box.port))
        a.send(b"\x00" * 8)  # bad header: ignored
        a.send(pack_request(CMD_START_REALTIME, 25))
        seqs = []
        with pytest.raises(TimeoutError):
            while len(seqs) < 100:
                seqs.append(RECORD.unpack(a.recv(64))[0])
        assert seqs == list(range(1, 26))
        assert box.stats.bad_commands == 1
        a.send(pack_request(CMD_START_REALTIME, 0))  # until stopped...
        assert RECORD.unpack(a.recv(64))[0] == 1
        b.settimeout(1.0)
        b.connect((LOOPBACK, box.port))
        b.send(pack_request(CMD_START_REALTIME, 5))  # ...or replaced by anyone's command
        assert RECORD.unpack(b.recv(64))[0] == 1
        assert box.client == b.getsockname()
        a.settimeout(0.1)
        with pytest.raises(TimeoutError):  # A's records in flight, then nothing more
            for _ in range(1000):
                a.recv(64)


def test_cli_registers_netft_sim() -> None:
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """valve"""

    register(app)
    runner = CliRunner()
    help_text = runner.invoke(app, ["netft", "sim", "--help"]).output
    for option in ("--port", "--http-port", "--rate-hz", "--host"):
        assert option in help_text
    result = runner.invoke(
        app, ["netft", "sim", "--port", "0", "--http-port", "0", "--calinfo-port", "-1", "--duration", "0.1"]
    )
    assert result.exit_code == 0, result.output
    assert json.loads(result.output.splitlines()[-1])["starts"] == 0
