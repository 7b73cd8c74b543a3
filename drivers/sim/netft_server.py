"""A simulated ATI Net F/T box that speaks the real protocol, for tests and the dry run.

UDP RDT (real-time and buffered streaming, sample_count, stop, bias, reset latch; one client at a
time, replies to the sender of the latest command), HTTP GET /netftapi2.xml, and optionally TCP
READCALINFO. The wrench comes from `source(t_s) -> (force_n[3], torque_nm[3])`, t_s being seconds
on the box's own schedule since the server started. Faults (`SimFaults`) can be injected.

Records are scheduled on absolute monotonic deadlines: a late wake-up sends the overdue records
in a burst, so the average rate does not drift.
"""

from __future__ import annotations

import logging
import math
import random
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit
from xml.sax.saxutils import escape

from drivers.netft import (
    CALINFO_REPLY,
    CALINFO_REQUEST,
    CMD_RESET_THRESHOLD_LATCH,
    CMD_SET_SOFTWARE_BIAS,
    CMD_START_BUFFERED,
    CMD_START_REALTIME,
    CMD_STOP,
    FORCE_UNIT_CODES,
    INTERNAL_RATE_HZ,
    MAX_RECORDS_PER_DATAGRAM,
    RDT_HEADER,
    READCALINFO,
    RECORD,
    REQUEST,
    SEQ_MASK,
    STATUS_MONITOR_LATCHED,
    STATUS_SATURATION,
    TORQUE_UNIT_CODES,
    _normalise_unit,
    force_unit_to_newton,
    torque_unit_to_newton_meter,
)

log = logging.getLogger(__name__)

Vec3 = Sequence[float]
WrenchSource = Callable[[float], tuple[Vec3, Vec3]]
_INT32_MAX = 2**31 - 1
_INT32_MIN = -(2**31)


def zero_source(t_s: float) -> tuple[Vec3, Vec3]:
    return (0.0, 0.0, 0.0), (0.0, 0.0, 0.0)


@dataclass
class SimFaults:
    """Faults to inject. Sets are keyed by rdt_sequence and apply to every stream (each start
    request restarts rdt_sequence). Fields may be changed while the server runs."""

    drop: set[int] = field(default_factory=set)  # records never sent
    duplicate: set[int] = field(default_factory=set)  # records sent twice
    reorder: set[int] = field(default_factory=set)  # record n sent after record n+1
    malformed_before: set[int] = field(default_factory=set)  # a bad-length datagram before record n
    drop_prob: float = 0.0
    duplicate_prob: float = 0.0
    reorder_prob: float = 0.0
    malformed_prob: float = 0.0
    stall_ft_from: int | None = None  # ft_sequence frozen from this rdt_sequence on
    status: int = 0  # status word of every record: 0x80020000 saturation, 0x80010000 latched warning
    ignore_starts: int = 0  # the first n start requests are "lost" (the reader must retry)
    seed: int = 0


@dataclass
class SimStats:
    """What the box saw and did; written by the server thread only."""

    starts: int = 0
    starts_ignored: int = 0
    stops: int = 0
    biases: int = 0
    latch_resets: int = 0
    bad_commands: int = 0
    records_sent: int = 0  # records put on the wire (duplicates included)
    datagrams_sent: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    malformed_sent: int = 0
    late_skipped: int = 0  # records never produced because the server was far behind schedule
    discarded: int = 0  # buffered records dropped unsent because a new start request replaced the stream
    http_requests: int = 0
    calinfo_requests: int = 0


class SimNetFTServer:
    """A Net F/T box on loopback. Context manager; port=0 (and http_port=0) pick free ports."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 0,
        *,
        http_port: int | None = 0,
        calinfo_port: int | None = None,
        rate_hz: float = INTERNAL_RATE_HZ,
        buffer_size: int = 1,
        source: WrenchSource | None = None,
        counts_per_force: float = 1_000_000,
        counts_per_torque: float = 1_000_000,
        force_unit: str = "N",
        torque_unit: str = "Nm",
        ranges: Sequence[float] | None = None,
        noise_force_n: float = 0.0,
        noise_torque_nm: float = 0.0,
        faults: SimFaults | None = None,
        rdt_start: int = 1,
        ft_sequence_start: int = 1_000_000,
        prodname: str = "Simulated Net F/T",
        xml_overrides: dict[str, str] | None = None,
        max_burst_s: float = 0.1,
    ) -> None:
        if not 0 < rate_hz <= INTERNAL_RATE_HZ:
            raise ValueError(f"rate_hz must be in (0, {INTERNAL_RATE_HZ:g}], got {rate_hz}")
        if not 1 <= buffer_size <= MAX_RECORDS_PER_DATAGRAM:
            raise ValueError(f"buffer_size must be 1..{MAX_RECORDS_PER_DATAGRAM}, got {buffer_size}")
        if ranges is not None and len(ranges) != 6:
            raise ValueError(f"ranges needs 6 values (Fx Fy Fz N, Tx Ty Tz N·m), got {len(ranges)}")
        self.host = host
        self.rate_hz = float(rate_hz)
        self.buffer_size = buffer_size
        self.source: WrenchSource = source or zero_source
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        self.force_unit = force_unit
        self.torque_unit = torque_unit
        self._force_counts = counts_per_force / force_unit_to_newton(force_unit)  # counts per N
        self._torque_counts = counts_per_torque / torque_unit_to_newton_meter(torque_unit)
        self.ranges = tuple(ranges) if ranges is not None else None
        self.noise = (noise_force_n, noise_torque_nm)
        self.faults = faults or SimFaults()
        self.rdt_start = rdt_start & SEQ_MASK
        self.ft_sequence_start = ft_sequence_start
        self.prodname = prodname
        self.xml_overrides = dict(xml_overrides or {})
        self.stats = SimStats()
        self.commands: deque[tuple[int, int, tuple[str, int]]] = deque(maxlen=1000)
        self.error: BaseException | None = None

        self._requested = (port, http_port, calinfo_port)
        self._max_burst = max(1, round(max_burst_s * self.rate_hz))
        self._rng = random.Random(self.faults.seed)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._udp: socket.socket | None = None
        self._http: ThreadingHTTPServer | None = None
        self._tcp: socket.socket | None = None
        self.port = 0
        self.http_port: int | None = None
        self.calinfo_port: int | None = None
        # Stream state (server thread only).
        self.client: tuple[str, int] | None = None
        self.streaming = False
        self._buffered = False
        self._remaining: int | None = None
        self._rdt = self.rdt_start
        self._bias = (0,) * 6
        self._last_ft = 0
        self._held: bytes | None = None
        self._pending: list[bytes] = []
        self._t0_ns = 0

    # Lifecycle ---------------------------------------------------------------------------------
    def __enter__(self) -> SimNetFTServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        port, http_port, calinfo_port = self._requested
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        udp.bind((self.host, port))
        udp.setblocking(False)
        self._udp = udp
        self.port = udp.getsockname()[1]
        if http_port is not None:
            self._http = ThreadingHTTPServer((self.host, http_port), self._http_handler())
            self._http.daemon_threads = True
            self.http_port = self._http.server_address[1]
            self._spawn("netft-sim-http", lambda: self._http.serve_forever(poll_interval=0.05))
        if calinfo_port is not None:
            tcp = socket.create_server((self.host, calinfo_port))
            tcp.settimeout(0.05)
            self._tcp = tcp
            self.calinfo_port = tcp.getsockname()[1]
            self._spawn("netft-sim-calinfo", self._serve_calinfo)
        self._t0_ns = time.monotonic_ns()
        self._spawn("netft-sim-rdt", self._serve_rdt)

    def stop(self) -> None:
        """Stop every thread and close every socket. Idempotent."""
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
            self._http = None
        for thread in self._threads:
            thread.join(timeout=2.0)
        self._threads.clear()
        for sock in (self._udp, self._tcp):
            if sock is not None:
                sock.close()
        self._udp = self._tcp = None
        self.streaming = False

    def _spawn(self, name: str, target: Callable[[], None]) -> None:
        thread = threading.Thread(target=self._guard(target), name=name, daemon=True)
        self._threads.append(thread)
        thread.start()

    def _guard(self, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except BaseException as exc:
                if not self._stop.is_set():
                    self.error = exc
                    log.exception("simulated Net F/T thread failed")

        return run

    # RDT over UDP ------------------------------------------------------------------------------
    def _serve_rdt(self) -> None:
        udp = self._udp
        assert udp is not None
        period_ns = 1e9 / self.rate_hz
        next_tick = 0
        while not self._stop.is_set():
            now = time.monotonic_ns()
            due = int((now - self._t0_ns) / period_ns)  # ticks 0..due have passed
            if self.streaming:
                backlog = due + 1 - next_tick
                if backlog > self._max_burst:  # far behind (e.g. paused): skip, do not flood
                    self.stats.late_skipped += backlog - self._max_burst
                    next_tick = due + 1 - self._max_burst
                while next_tick <= due and self.streaming:
                    self._emit_tick(next_tick)
                    next_tick += 1
            next_tick = max(next_tick, due + 1)  # ticks pass unsent while not streaming
            wait_ns = self._t0_ns + next_tick * period_ns - time.monotonic_ns()
            timeout = max(0.0, wait_ns / 1e9) if self.streaming else 0.05
            readable, _, _ = select.select([udp], [], [], timeout)
            if readable:
                self._read_commands(udp)

    def _read_commands(self, udp: socket.socket) -> None:
        while True:
            try:
                data, addr = udp.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:  # ICMP from a client that went away
                continue
            self._on_command(data, addr)

    def _on_command(self, data: bytes, addr: tuple[str, int]) -> None:
        if len(data) != REQUEST.size:
            self.stats.bad_commands += 1
            return
        header, command, count = REQUEST.unpack(data)
        if header != RDT_HEADER:
            self.stats.bad_commands += 1
            return
        self.commands.append((command, count, addr))
        if command in (CMD_START_REALTIME, CMD_START_BUFFERED):
            self._start_stream(command == CMD_START_BUFFERED, count, addr)
            return
        # Any other command ends the running stream (as on the box).
        self._end_stream(flush=False)
        self.client = addr
        if command == CMD_STOP:
            self.stats.stops += 1
        elif command == CMD_SET_SOFTWARE_BIAS:
            self.stats.biases += 1
            self._bias = tuple(self._raw_counts(self._wrench_si(self._now_s())))
        elif command == CMD_RESET_THRESHOLD_LATCH:
            self.stats.latch_resets += 1
            if self.faults.status == STATUS_MONITOR_LATCHED:
                self.faults.status = 0
        else:
            self.stats.bad_commands += 1
            log.warning("simulated Net F/T: unsupported command 0x%04X", command)

    def _start_stream(self, buffered: bool, count: int, addr: tuple[str, int]) -> None:
        if self.stats.starts_ignored < self.faults.ignore_starts:
            self.stats.starts_ignored += 1
            return
        self._end_stream(flush=False)
        self.stats.starts += 1
        self.client = addr
        self._buffered = buffered
        self._remaining = count or None
        self._rdt = self.rdt_start
        self.streaming = True

    def _end_stream(self, flush: bool) -> None:
        if flush:
            self._flush_held()
            self._flush_pending()
        self.stats.discarded += len(self._pending)  # a half-filled datagram the new stream replaces
        self._held = None
        self._pending.clear()
        self.streaming = False

    def _now_s(self) -> float:
        return (time.monotonic_ns() - self._t0_ns) / 1e9

    def _wrench_si(self, t_s: float) -> list[float]:
        """Fx Fy Fz (N) Tx Ty Tz (N·m) from the source, plus noise."""
        force, torque = self.source(t_s)
        values = [float(v) for v in force] + [float(v) for v in torque]
        if len(values) != 6 or not all(math.isfinite(v) for v in values):
            raise ValueError(f"wrench source returned {force!r}, {torque!r}: need 3 + 3 finite values")
        fn, tn = self.noise
        if fn or tn:
            gauss = self._rng.gauss
            values = [v + gauss(0.0, fn if i < 3 else tn) for i, v in enumerate(values)]
        return values

    def _raw_counts(self, values: list[float]) -> list[int]:
        fc, tc = self._force_counts, self._torque_counts
        return [round(v * (fc if i < 3 else tc)) for i, v in enumerate(values)]

    def _emit_tick(self, tick: int) -> None:
        t_s = tick / self.rate_hz
        rdt = self._rdt
        self._rdt = (rdt + 1) & SEQ_MASK
        faults = self.faults
        ft = (self.ft_sequence_start + math.floor(t_s * INTERNAL_RATE_HZ + 1e-6)) & SEQ_MASK
        if faults.stall_ft_from is not None and rdt >= faults.stall_ft_from:
            ft = self._last_ft
        self._last_ft = ft
        counts, status = self._counts_and_status(self._wrench_si(t_s))
        payload = RECORD.pack(rdt, ft, status | faults.status, *counts)
        self._apply_faults(rdt, payload)
        if self._remaining is not None:
            self._remaining -= 1
            if self._remaining <= 0:
                self._end_stream(flush=True)

    def _counts_and_status(self, values: list[float]) -> tuple[list[int], int]:
        """Biased int32 counts; saturation status beyond the ranges or the int32 span."""
        status = 0
        if self.ranges is not None and any(abs(v) > r for v, r in zip(values, self.ranges, strict=True)):
            status = STATUS_SATURATION
        counts = [r - b for r, b in zip(self._raw_counts(values), self._bias, strict=True)]
        for i, v in enumerate(counts):
            if not _INT32_MIN <= v <= _INT32_MAX:
                counts[i] = max(_INT32_MIN, min(_INT32_MAX, v))
                status = STATUS_SATURATION
        return counts, status

    def _roll(self, prob: float) -> bool:
        return prob > 0.0 and self._rng.random() < prob

    def _apply_faults(self, rdt: int, payload: bytes) -> None:
        f = self.faults
        if rdt in f.malformed_before or self._roll(f.malformed_prob):
            self._send_datagram(payload[:-1])  # 35 bytes: not a multiple of 36
            self.stats.malformed_sent += 1
        if rdt in f.drop or self._roll(f.drop_prob):
            self.stats.dropped += 1
            return
        copies = 2 if rdt in f.duplicate or self._roll(f.duplicate_prob) else 1
        self.stats.duplicated += copies - 1
        if self._held is None and (rdt in f.reorder or self._roll(f.reorder_prob)):
            self._held = payload
            self.stats.reordered += 1
            return
        for _ in range(copies):
            self._put_record(payload)
        self._flush_held()

    def _flush_held(self) -> None:
        if self._held is not None:
            held, self._held = self._held, None
            self._put_record(held)

    def _put_record(self, payload: bytes) -> None:
        self.stats.records_sent += 1
        if not self._buffered:
            self._send_datagram(payload)
            return
        self._pending.append(payload)
        if len(self._pending) >= self.buffer_size:
            self._flush_pending()

    def _flush_pending(self) -> None:
        if self._pending:
            self._send_datagram(b"".join(self._pending))
            self._pending.clear()

    def _send_datagram(self, data: bytes) -> None:
        if self.client is None or self._udp is None:
            return
        try:
            self._udp.sendto(data, self.client)
            self.stats.datagrams_sent += 1
        except BlockingIOError:
            pass  # send buffer full: lost on the "wire", as a real network would
        except OSError as exc:
            log.debug("simulated Net F/T send failed: %s", exc)

    # HTTP netftapi2.xml ------------------------------------------------------------------------
    def netftapi2_xml(self) -> str:
        fields = {
            "prodname": self.prodname,
            "cfgcpf": _number_text(self.counts_per_force),
            "cfgcpt": _number_text(self.counts_per_torque),
            "scfgfu": self.force_unit,
            "scfgtu": self.torque_unit,
            "comrdte": "1",
            "comrdtrate": _number_text(self.rate_hz),
            "comrdtbsiz": str(self.buffer_size),
            "runstat": f"0x{self.faults.status:08X}",
        }
        fields.update(self.xml_overrides)
        body = "".join(f"<{k}>{escape(str(v))}</{k}>" for k, v in fields.items())
        return f'<?xml version="1.0" encoding="utf-8"?>\n<netft>{body}</netft>\n'

    def _http_handler(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:
                if urlsplit(self.path).path != "/netftapi2.xml":
                    self.send_error(404)
                    return
                server.stats.http_requests += 1
                body = server.netftapi2_xml().encode()
                self.send_response(200)
                self.send_header("Content-Type", "text/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:
                log.debug("simulated Net F/T http: " + format, *args)

        return Handler

    # TCP READCALINFO ---------------------------------------------------------------------------
    def calinfo_reply(self) -> bytes:
        force_code = _unit_code(FORCE_UNIT_CODES, self.force_unit)
        torque_code = _unit_code(TORQUE_UNIT_CODES, self.torque_unit)
        return CALINFO_REPLY.pack(
            RDT_HEADER,
            force_code,
            torque_code,
            round(self.counts_per_force),
            round(self.counts_per_torque),
            *([1] * 6),
        )

    def _serve_calinfo(self) -> None:
        tcp = self._tcp
        assert tcp is not None
        while not self._stop.is_set():
            try:
                conn, _ = tcp.accept()
            except TimeoutError:
                continue
            with conn:
                conn.settimeout(1.0)
                try:
                    request = _recv_exact(conn, CALINFO_REQUEST.size)
                    if request and request[0] == READCALINFO:
                        self.stats.calinfo_requests += 1
                        conn.sendall(self.calinfo_reply())
                except OSError as exc:
                    log.debug("simulated Net F/T calinfo connection: %s", exc)


def _recv_exact(conn: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = conn.recv(n - len(data))
        if not chunk:
            break
        data += chunk
    return data


def _unit_code(codes: dict[int, str], unit: str) -> int:
    wanted = _normalise_unit(unit)
    for code, name in codes.items():
        if _normalise_unit(name) == wanted:
            return code
    raise ValueError(f"unit {unit!r} has no READCALINFO code")


def _number_text(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(float(value))
