"""ATI Net F/T reader: RDT over UDP, drained by a receiver thread, scaled with the box's calibration.

Protocol facts (ATI Net F/T manual; docs/netft.md): every field is big-endian; a request is
`>HHI` (0x1234, command, sample_count); a record is `>III6i` (rdt_sequence, ft_sequence, status,
Fx Fy Fz Tx Ty Tz in counts); a buffered datagram holds k back-to-back records. The box answers to
the address and port that sent the command, so the reader binds an ephemeral port and connects.

Design choices against the known failures of existing readers:
- a daemon receiver thread drains the socket continuously (no backlog); the control loop only
  ever reads the newest sample, the logger drains a bounded buffer;
- the start request is retried until the first record arrives, and a finite sample_count that
  the receiver renews works as a lease: a client that dies leaves a stream that ends by itself;
- sequence gaps are computed mod 2^32, so a reordered record or a wrap is never 4e9 lost;
- counts are scaled by counts-per-force/torque read from the box (or given explicitly) in a known
  unit; an unknown unit is refused, never guessed.
"""

from __future__ import annotations

import contextlib
import inspect
import logging
import math
import socket
import struct
import sys
import threading
import time
import urllib.request
import weakref
import xml.etree.ElementTree as ET
from collections import deque
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

from drivers import rt
from drivers.base import STATUS_OK, SensorHealth, WrenchSample

log = logging.getLogger(__name__)

# Protocol constants ----------------------------------------------------------------------------
RDT_PORT = 49152
CALINFO_PORT = 49151
HTTP_PORT = 80
RDT_HEADER = 0x1234

CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_START_MULTI_UNIT = 0x0004
CMD_RESET_THRESHOLD_LATCH = 0x0041
CMD_SET_SOFTWARE_BIAS = 0x0042

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
RECORD_SIZE = RECORD.size  # 36
MAX_RECORDS_PER_DATAGRAM = 40
CALINFO_REQUEST = struct.Struct(">B19x")
CALINFO_REPLY = struct.Struct(">HBBII6H")
READCALINFO = 1

INTERNAL_RATE_HZ = 7000.0  # the box's internal sample rate; ft_sequence advances at this rate
SEQ_MOD = 1 << 32
SEQ_MASK = SEQ_MOD - 1
SEQ_HALF = 1 << 31

STATUS_MONITOR_LATCHED = 0x80010000  # latched threshold-monitor condition: a warning
STATUS_SATURATION = 0x80020000  # saturation or A/D error
_SATURATION_BIT = 0x00020000

# A record with an rdt_sequence this small, arriving behind the newest one after we asked for a
# (re)start, is the new stream's beginning, not a reordered record of the old one.
_RESTART_WINDOW = 1000
# This many consecutive out-of-order records mean someone else restarted the stream: follow it.
_RESYNC_AFTER = 8

# Units -----------------------------------------------------------------------------------------
# Exact factors to SI. Keys are normalised (lower case, no '-', '·', '.', ' ', '/').
_FORCE_TO_N = {
    "n": 1.0,
    "kn": 1000.0,
    "lbf": 4.4482216152605,
    "lb": 4.4482216152605,
    "klbf": 4448.2216152605,
    "kgf": 9.80665,
    "gf": 0.00980665,
}
_TORQUE_TO_NM = {
    "nm": 1.0,
    "nmm": 1e-3,
    "knm": 1000.0,
    "lbfin": 0.1129848290276167,
    "lbin": 0.1129848290276167,
    "lbfft": 1.3558179483314004,
    "lbft": 1.3558179483314004,
    "kgfcm": 0.0980665,
}
# READCALINFO unit codes (ATI Net F/T manual).
FORCE_UNIT_CODES = {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kgf", 6: "gf"}
TORQUE_UNIT_CODES = {1: "lbf-in", 2: "lbf-ft", 3: "N-m", 4: "N-mm", 5: "kgf-cm", 6: "kN-m"}


class NetFTError(RuntimeError):
    """The Net F/T box could not be reached, calibrated or started."""


def _normalise_unit(unit: str) -> str:
    return "".join(ch for ch in unit.strip().lower() if ch not in "-·. /_")


def force_unit_to_newton(unit: str) -> float:
    """Newtons per one `unit` of force; refuses a unit it does not know."""
    try:
        return _FORCE_TO_N[_normalise_unit(unit)]
    except KeyError:
        raise ValueError(f"unknown Net F/T force unit {unit!r}: expected one of N, kN, lbf, klbf, kgf, gf") from None


def torque_unit_to_newton_meter(unit: str) -> float:
    """Newton-metres per one `unit` of torque; refuses a unit it does not know."""
    try:
        return _TORQUE_TO_NM[_normalise_unit(unit)]
    except KeyError:
        raise ValueError(
            f"unknown Net F/T torque unit {unit!r}: expected one of Nm, N-m, Nmm, N-mm, kN-m, lbf-in, lbf-ft, kgf-cm"
        ) from None


def classify_status(status: int) -> Literal["ok", "warning", "saturation", "error"]:
    """Status word: 0 healthy, 0x80010000 latched monitor warning, saturation/A-D bit, else error."""
    if status == STATUS_OK:
        return "ok"
    if status == STATUS_MONITOR_LATCHED:
        return "warning"
    if status & _SATURATION_BIT:
        return "saturation"
    return "error"


def pack_request(command: int, sample_count: int = 0) -> bytes:
    """An 8-byte RDT request; sample_count 0 streams until stopped."""
    if not 0 <= sample_count <= SEQ_MASK:
        raise ValueError(f"sample_count {sample_count} outside 0..2^32-1")
    return REQUEST.pack(RDT_HEADER, command, sample_count)


# Calibration -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Calibration:
    """Counts per unit of force and torque, in the units the box is configured for."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "N-m"
    source: str = "explicit"  # "explicit", "http" or "tcp"

    def __post_init__(self) -> None:
        for name in ("counts_per_force", "counts_per_torque"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite positive number, got {value!r}")
        force_unit_to_newton(self.force_unit)  # refuse unknown units at construction
        torque_unit_to_newton_meter(self.torque_unit)

    @property
    def newton_per_count(self) -> float:
        return force_unit_to_newton(self.force_unit) / self.counts_per_force

    @property
    def newton_meter_per_count(self) -> float:
        return torque_unit_to_newton_meter(self.torque_unit) / self.counts_per_torque


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    """What netftapi2.xml says about the box besides calibration."""

    prodname: str = ""
    rdt_rate_hz: float | None = None  # comrdtrate: the rate the box actually streams at
    rdt_buffer_size: int | None = None  # comrdtbsiz: records per datagram in buffered mode
    runstat: int | None = None
    fields: dict[str, str] = field(default_factory=dict)


def _xml_fields(xml: bytes | str) -> dict[str, str]:
    root = ET.fromstring(xml)
    values: dict[str, str] = {}
    for elem in root.iter():
        tag = elem.tag.rsplit("}", 1)[-1].lower()  # ignore any namespace
        if elem.text is not None and tag not in values:
            values[tag] = elem.text.strip()
    return values


def _parse_number(fields: dict[str, str], name: str) -> float:
    if name not in fields:
        raise NetFTError(f"netftapi2.xml has no <{name}>")
    try:
        return float(fields[name])
    except ValueError:
        raise NetFTError(f"netftapi2.xml <{name}> is not a number: {fields[name]!r}") from None


def _optional_int(text: str | None) -> int | None:
    if text is None:
        return None
    try:
        return int(text, 0)
    except ValueError:
        try:
            return int(float(text))
        except ValueError:
            return None


def parse_netftapi2(xml: bytes | str) -> tuple[Calibration, DeviceInfo]:
    """Calibration and device info from the text of GET /netftapi2.xml."""
    fields = _xml_fields(xml)
    for name in ("scfgfu", "scfgtu"):
        if name not in fields:
            raise NetFTError(f"netftapi2.xml has no <{name}>: the unit cannot be known")
    calibration = Calibration(
        counts_per_force=_parse_number(fields, "cfgcpf"),
        counts_per_torque=_parse_number(fields, "cfgcpt"),
        force_unit=fields["scfgfu"],
        torque_unit=fields["scfgtu"],
        source="http",
    )
    rate = fields.get("comrdtrate")
    info = DeviceInfo(
        prodname=fields.get("prodname", ""),
        rdt_rate_hz=float(rate) if rate else None,
        rdt_buffer_size=_optional_int(fields.get("comrdtbsiz")),
        runstat=_optional_int(fields.get("runstat")),
        fields=fields,
    )
    return calibration, info


def fetch_netftapi2(host: str, port: int = HTTP_PORT, timeout_s: float = 2.0) -> tuple[Calibration, DeviceInfo]:
    """GET http://host:port/netftapi2.xml and parse it."""
    url = f"http://{host}:{port}/netftapi2.xml"
    with urllib.request.urlopen(url, timeout=timeout_s) as response:
        return parse_netftapi2(response.read())


def parse_calinfo(reply: bytes) -> Calibration:
    """Calibration from a 24-byte READCALINFO reply."""
    if len(reply) != CALINFO_REPLY.size:
        raise NetFTError(f"READCALINFO reply is {len(reply)} bytes, expected {CALINFO_REPLY.size}")
    header, force_code, torque_code, cpf, cpt, *_scale = CALINFO_REPLY.unpack(reply)
    if header != RDT_HEADER:
        raise NetFTError(f"READCALINFO reply header 0x{header:04X}, expected 0x{RDT_HEADER:04X}")
    if force_code not in FORCE_UNIT_CODES:
        raise ValueError(f"unknown READCALINFO force unit code {force_code}")
    if torque_code not in TORQUE_UNIT_CODES:
        raise ValueError(f"unknown READCALINFO torque unit code {torque_code}")
    return Calibration(cpf, cpt, FORCE_UNIT_CODES[force_code], TORQUE_UNIT_CODES[torque_code], "tcp")


def read_calinfo(host: str, port: int = CALINFO_PORT, timeout_s: float = 2.0) -> Calibration:
    """Ask the box for its calibration over TCP (READCALINFO)."""
    with socket.create_connection((host, port), timeout=timeout_s) as conn:
        conn.sendall(CALINFO_REQUEST.pack(READCALINFO))
        reply = b""
        while len(reply) < CALINFO_REPLY.size:
            chunk = conn.recv(CALINFO_REPLY.size - len(reply))
            if not chunk:
                break
            reply += chunk
    return parse_calinfo(reply)


# Statistics ------------------------------------------------------------------------------------
class _Counters:
    """Mutated by the receiver thread (start_requests also by whoever sends a start); read by
    anyone without a lock: a snapshot may be a record apart between two counters."""

    __slots__ = (
        "buffer_overflows",
        "datagrams",
        "duplicates",
        "ft_stalls",
        "lost",
        "malformed",
        "out_of_order",
        "received",
        "restart_gap",
        "restarts",
        "resyncs",
        "saturations",
        "start_requests",
        "status_errors",
        "status_warnings",
    )

    def __init__(self) -> None:
        for name in self.__slots__:
            setattr(self, name, 0)


@dataclass(frozen=True, slots=True)
class NetFTStats:
    """A snapshot of the reader's counters.

    received counts every well-formed record, duplicates and out-of-order ones included; the
    consumer got `received - duplicates - out_of_order` of them. lost counts rdt_sequence numbers
    skipped over (mod 2^32); a late record is dropped, so it stays counted as lost and also as
    out_of_order. status_errors includes saturations. restart_gap counts the records due between the last
    record of a stream and the first of the next one (after a lease renewal, a bias, a silence restart)
    that neither delivered: rdt_sequence starts again at 1 there, so only ft_sequence (the box's 7000 Hz
    clock, never reset) shows them. Whatever lost them (a buffered box dropping its half-filled datagram
    at the start request, the network, the outage a silence restart followed), they are holes in the data
    that `lost` cannot see. A stream someone else restarted (a resync) is not counted.
    """

    received: int
    lost: int
    duplicates: int
    out_of_order: int
    malformed: int  # datagrams whose length is not a positive multiple of 36
    datagrams: int
    status_warnings: int  # records with the latched monitor condition 0x80010000
    status_errors: int  # records with a device error status (saturation included)
    saturations: int
    ft_stalls: int  # accepted records whose ft_sequence did not advance
    resyncs: int  # stream restarted by someone else, followed
    buffer_overflows: int  # samples pushed out of the drain buffer before the logger read them
    start_requests: int
    restarts: int  # automatic start requests after the stream went silent
    newest_age_s: float  # age of the newest sample (inf before the first)
    rate_hz: float  # the box's streaming rate in the current stream, on its own 7000 Hz clock
    restart_gap: int = 0  # records left out across stream restarts (from ft_sequence)

    def counters(self) -> dict[str, int]:
        return {k: v for k, v in asdict(self).items() if isinstance(v, int)}


# Reader ----------------------------------------------------------------------------------------
CalibrationSource = Literal["auto", "http", "tcp", "explicit"]
Mode = Literal["realtime", "buffered"]


def _send_stop(sock: socket.socket) -> None:
    """Finalizer: a reader dropped without close() still stops the box."""
    with contextlib.suppress(OSError):
        sock.send(pack_request(CMD_STOP))


class NetFTReader:
    """WrenchSensor over ATI Net F/T RDT. Use as a context manager, or call start() and close().

    latest() is for the control loop (newest sample, cheap), drain() for the logger (every sample
    since the last drain, oldest first), health() for the safety checks. rt_priority: run the receiver
    thread under SCHED_FIFO at this priority (drivers/rt.py's PRIORITY_SENSOR beside a real-time loop);
    `rt_granted` says whether the host permitted it.
    """

    def __init__(
        self,
        host: str,
        *,
        port: int = RDT_PORT,
        counts_per_force: float | None = None,
        counts_per_torque: float | None = None,
        calibration: CalibrationSource = "auto",
        http_port: int = HTTP_PORT,
        calinfo_port: int = CALINFO_PORT,
        mode: Mode = "realtime",
        rdt_rate_hz: float | None = None,
        stale_after_s: float | None = None,
        lease_s: float = 10.0,
        buffer_len: int = 16384,
        rcvbuf_bytes: int = 4 << 20,
        start_timeout_s: float = 2.0,
        start_retry_s: float = 0.1,
        restart_after_s: float = 0.5,
        ft_stall_limit: int = 10,
        io_timeout_s: float = 2.0,
        rt_priority: int | None = None,
    ) -> None:
        if mode not in ("realtime", "buffered"):
            raise ValueError(f"mode must be 'realtime' or 'buffered', got {mode!r}")
        if calibration not in ("auto", "http", "tcp", "explicit"):
            raise ValueError(f"calibration must be auto, http, tcp or explicit, got {calibration!r}")
        _check_positive("rdt_rate_hz", rdt_rate_hz, allow_none=True)
        _check_positive("stale_after_s", stale_after_s, allow_none=True)
        if lease_s < 0:
            raise ValueError(f"lease_s must be >= 0 (0 = no lease), got {lease_s}")
        self.host = host
        self.port = port
        self.mode: Mode = mode
        self._calibration_source = calibration
        self._explicit = self._explicit_calibration(counts_per_force, counts_per_torque, calibration)
        self._http_port = http_port
        self._calinfo_port = calinfo_port
        self._requested_rate_hz = rdt_rate_hz
        self._stale_after_s = stale_after_s
        self._lease_s = lease_s
        self._rcvbuf_bytes = rcvbuf_bytes
        self._start_timeout_s = start_timeout_s
        self._start_retry_s = start_retry_s
        self._restart_after_s = restart_after_s
        self._ft_stall_limit = ft_stall_limit
        self._io_timeout_s = io_timeout_s
        rt.check_priority("rt_priority", rt_priority)
        self._rt_priority = rt_priority
        # Whether the receiver thread runs under SCHED_FIFO (None: not asked for, or not started yet).
        self.rt_granted: bool | None = None
        self.receiver_native_id: int | None = None

        self.calibration: Calibration | None = None
        self.device_info = DeviceInfo()
        self._f_scale = 0.0
        self._t_scale = 0.0
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._finalizer: weakref.finalize | None = None
        self._running = False
        self._closed = False
        self._thread_error: BaseException | None = None

        # Receiver state (written by the receiver thread only, except where noted).
        self._c = _Counters()
        self._buffer: deque[tuple[int, tuple[int, ...]]] = deque(maxlen=buffer_len)
        self._latest: tuple[int, tuple[int, ...]] | None = None
        self._prev_rdt: int | None = None
        self._prev_ft: int | None = None
        self._ooo_run = 0
        self._stall_run = 0
        self._restart_pending = False  # set by whoever sends a start request
        self._stream_started = threading.Event()
        self._stream_first: tuple[int, int] = (0, -1)  # (rdt, ft) at the start of the stream
        self._stream_records = 0
        self._next_renew = 0
        self._lease_count = 0
        self._last_start_ns = 0
        self._last_error_status = STATUS_OK
        self._errors_seen = 0  # status_errors already reported by health()
        self._cached: tuple[tuple[int, tuple[int, ...]] | None, WrenchSample | None] = (None, None)

    # Construction helpers ----------------------------------------------------------------------
    @classmethod
    def from_config(cls, section: Mapping[str, Any]) -> NetFTReader:
        """Build from a protocol section, e.g. {host, port, calibration, stale_after_s, rdt_rate_hz}."""
        params = inspect.signature(cls.__init__).parameters
        allowed = set(params) - {"self"}
        unknown = sorted(set(section) - allowed)
        if unknown:
            raise ValueError(f"unknown Net F/T setting(s) {unknown}; allowed: {sorted(allowed)}")
        if "host" not in section:
            raise ValueError("Net F/T section needs a 'host'")
        kwargs = dict(section)
        return cls(kwargs.pop("host"), **kwargs)

    @staticmethod
    def _explicit_calibration(cpf: float | None, cpt: float | None, source: CalibrationSource) -> Calibration | None:
        if cpf is None and cpt is None:
            if source == "explicit":
                raise ValueError("calibration='explicit' needs counts_per_force and counts_per_torque")
            return None
        if cpf is None or cpt is None:
            missing = "counts_per_torque" if cpt is None else "counts_per_force"
            raise ValueError(f"counts given explicitly but {missing} is missing")
        if source not in ("auto", "explicit"):
            raise ValueError(f"counts given explicitly contradict calibration={source!r}")
        return Calibration(float(cpf), float(cpt), "N", "N-m", "explicit")

    # Lifecycle ---------------------------------------------------------------------------------
    def __enter__(self) -> NetFTReader:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Calibrate, open the socket, start the receiver and the stream (retried until data)."""
        if self._closed:
            raise NetFTError("reader is closed")
        if self._thread is not None:
            return
        self._load_calibration()
        self._open_socket()
        self._running = True
        self._thread = threading.Thread(target=self._receive_loop, name="netft-rx", daemon=True)
        self._thread.start()
        try:
            self._request_stream()
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        """Stop the stream (sends 0x0000), stop the receiver, close the socket. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._running = False
        sock = self._sock
        if sock is not None:
            for _ in range(2):  # UDP may lose one; the lease covers the rest
                self._send(CMD_STOP)
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RD)  # wakes the receiver at once on Linux
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            if self._thread.is_alive():
                log.warning("Net F/T receiver thread did not stop within 2 s")
        if self._finalizer is not None:
            self._finalizer.detach()
        if sock is not None:
            sock.close()

    def _load_calibration(self) -> None:
        cal, info = self._fetch_calibration()
        self.calibration = cal
        self.device_info = info
        self._f_scale = cal.newton_per_count
        self._t_scale = cal.newton_meter_per_count
        log.info(
            "Net F/T %s: %s counts/%s, %s counts/%s (%s)",
            self.host,
            cal.counts_per_force,
            cal.force_unit,
            cal.counts_per_torque,
            cal.torque_unit,
            cal.source,
        )
        box_rate = info.rdt_rate_hz
        wanted = self._requested_rate_hz
        if box_rate and wanted and abs(box_rate - wanted) > 1e-6 * wanted:
            log.warning("Net F/T streams at %s Hz (comrdtrate), not the %s Hz asked for", box_rate, wanted)
        if self.mode == "buffered" and info.rdt_buffer_size == 1:
            log.warning("buffered mode with comrdtbsiz=1: one record per datagram, no saving")

    def _fetch_calibration(self) -> tuple[Calibration, DeviceInfo]:
        if self._explicit is not None:
            return self._explicit, DeviceInfo()
        errors: list[str] = []
        if self._calibration_source in ("auto", "http"):
            try:
                return fetch_netftapi2(self.host, self._http_port, self._io_timeout_s)
            except ValueError:
                raise  # the box answered with a unit we refuse: do not fall back to another source
            except (OSError, NetFTError, ET.ParseError) as exc:
                errors.append(f"http://{self.host}:{self._http_port}/netftapi2.xml: {exc}")
        if self._calibration_source in ("auto", "tcp"):
            try:
                return read_calinfo(self.host, self._calinfo_port, self._io_timeout_s), DeviceInfo()
            except ValueError:
                raise
            except (OSError, NetFTError) as exc:
                errors.append(f"tcp {self.host}:{self._calinfo_port} READCALINFO: {exc}")
        raise NetFTError(
            "cannot read the Net F/T calibration (give counts_per_force/counts_per_torque explicitly "
            "if the box cannot be asked): " + "; ".join(errors)
        )

    def _open_socket(self) -> None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self._rcvbuf_bytes)
        granted = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        if sys.platform.startswith("linux"):
            granted //= 2  # Linux reports twice what was set (bookkeeping overhead)
        if granted < self._rcvbuf_bytes:
            log.warning("SO_RCVBUF %d bytes granted of %d asked: raise net.core.rmem_max", granted, self._rcvbuf_bytes)
        try:  # a kernel receive timeout: one syscall per datagram, and a periodic wake-up
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", 0, 100_000))
        except OSError:
            sock.settimeout(0.1)
        try:
            sock.connect((self.host, self.port))  # only the box's datagrams reach us
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._finalizer = weakref.finalize(self, _send_stop, sock)

    # Stream control ----------------------------------------------------------------------------
    @property
    def rdt_rate_hz(self) -> float:
        """The rate the box streams at: read back from it, else as configured, else 7000 Hz."""
        return self.device_info.rdt_rate_hz or self._requested_rate_hz or INTERNAL_RATE_HZ

    def _sample_count(self) -> int:
        if self._lease_s == 0:
            return 0
        return min(SEQ_MASK, max(100, math.ceil(self._lease_s * self.rdt_rate_hz)))

    def _send(self, command: int, sample_count: int = 0) -> None:
        sock = self._sock
        if sock is None:
            return
        try:
            sock.send(pack_request(command, sample_count))
        except OSError as exc:  # e.g. ICMP port unreachable reported on a connected socket
            log.debug("Net F/T send 0x%04X failed: %s", command, exc)

    def _send_start(self) -> None:
        count = self._sample_count()
        self._lease_count = count
        self._restart_pending = True
        self._last_start_ns = time.monotonic_ns()
        self._c.start_requests += 1
        cmd = CMD_START_BUFFERED if self.mode == "buffered" else CMD_START_REALTIME
        self._send(cmd, count)

    def _request_stream(self) -> None:
        """Send start until the first record of the new stream arrives."""
        self._stream_started.clear()
        deadline = time.monotonic() + self._start_timeout_s
        attempts = 0
        while True:
            self._send_start()
            attempts += 1
            if self._stream_started.wait(self._start_retry_s):
                return
            if self._thread_error is not None:
                raise NetFTError(f"Net F/T receiver failed: {self._thread_error!r}")
            if time.monotonic() >= deadline:
                raise NetFTError(
                    f"no RDT record from {self.host}:{self.port} after {attempts} start requests "
                    f"in {self._start_timeout_s} s"
                )

    def bias(self) -> None:
        """Software bias (0x0042). The box ends the stream on any command: start it again."""
        self._command_and_restart(CMD_SET_SOFTWARE_BIAS)

    def reset_latch(self) -> None:
        """Reset the threshold-monitor latch (0x0041) and start again."""
        self._command_and_restart(CMD_RESET_THRESHOLD_LATCH)

    def _command_and_restart(self, command: int) -> None:
        if self._thread is None or self._closed:
            raise NetFTError("reader is not running")
        self._restart_pending = True  # records of the old stream may still be in flight
        self._send(command)
        self._request_stream()

    # Receiver thread ---------------------------------------------------------------------------
    def _receive_loop(self) -> None:
        self.receiver_native_id = threading.get_native_id()
        try:
            self.rt_granted = rt.enter_fifo(self._rt_priority, "Net F/T receiver")  # above the loop's (drivers/rt.py)
            self._receive()
        except BaseException as exc:  # surfaced through health() and start()
            if self._running:
                self._thread_error = exc
                log.exception("Net F/T receiver thread died")

    def _receive(self) -> None:
        sock = self._sock
        assert sock is not None
        buf = bytearray(65536)
        recv_into = sock.recv_into
        unpack_from = RECORD.unpack_from
        mono = time.monotonic_ns
        c = self._c
        while self._running:
            try:
                n = recv_into(buf)
            except (BlockingIOError, TimeoutError, InterruptedError, ConnectionRefusedError):
                self._on_idle()
                continue
            t = mono()
            if not self._running:
                break
            c.datagrams += 1
            if n == 0 or n % RECORD_SIZE:
                c.malformed += 1
                continue
            for off in range(0, n, RECORD_SIZE):
                self._on_record(t, unpack_from(buf, off))

    def _on_record(self, t: int, rec: tuple[int, ...]) -> None:
        c = self._c
        c.received += 1
        rdt = rec[0]
        prev = self._prev_rdt
        if prev is None:
            self._begin_stream(rec)
        else:
            d = (rdt - prev) & SEQ_MASK
            if d != 1:
                if d == 0:
                    c.duplicates += 1
                    return
                if d < SEQ_HALF:
                    c.lost += d - 1
                elif self._restart_pending and rdt <= _RESTART_WINDOW:
                    self._begin_stream(rec)
                else:
                    c.out_of_order += 1
                    self._ooo_run += 1
                    if self._ooo_run < _RESYNC_AFTER:
                        return
                    c.resyncs += 1
                    log.warning("Net F/T stream restarted by someone else (rdt %d after %d)", rdt, prev)
                    self._begin_stream(rec, count_lost=False)
        self._prev_rdt = rdt
        self._ooo_run = 0
        self._stream_records += 1
        ft = rec[1]
        if ft == self._prev_ft:
            c.ft_stalls += 1
            self._stall_run += 1
        else:
            self._stall_run = 0
            self._prev_ft = ft
        status = rec[2]
        if status:
            self._on_status(status)
        item = (t, rec)
        buffer = self._buffer
        if len(buffer) == buffer.maxlen:
            c.buffer_overflows += 1
        buffer.append(item)
        self._latest = item
        if self._lease_count and self._stream_records >= self._next_renew:
            self._renew_lease()

    def _begin_stream(self, rec: tuple[int, ...], count_lost: bool = True) -> None:
        """The first record of a stream: every start request makes rdt_sequence begin at 1."""
        rdt = rec[0]
        if count_lost and rdt <= _RESTART_WINDOW:
            self._c.lost += rdt - 1
            self._count_restart_gap(rec[1], rdt)
        self._restart_pending = False
        self._stream_first = (rdt, rec[1])
        self._stream_records = 0
        self._next_renew = self._lease_count // 2
        self._stream_started.set()

    def _count_restart_gap(self, ft: int, rdt: int) -> None:
        """Records due between the old stream's last one and this new stream's first, on the box's clock,
        that neither stream sent: the (rdt - 1) of the new stream that never arrived are lost already."""
        latest, prev_ft = self._latest, self._prev_ft
        if latest is None or prev_ft is None:
            return  # the first stream of this reader
        rate = self._box_rate(latest[1]) or self.rdt_rate_hz  # measured on the old stream, else configured
        d_ft = (ft - prev_ft) & SEQ_MASK
        if d_ft >= SEQ_HALF:
            return  # ft_sequence went backwards: the box was power-cycled, nothing to count
        unsent = round(d_ft * rate / INTERNAL_RATE_HZ) - 1 - (rdt - 1)
        if unsent > 0:
            self._c.restart_gap += unsent

    def _renew_lease(self) -> None:
        # Renewing restarts rdt_sequence at 1; _restart_pending tells the new stream apart.
        self._send_start()
        self._next_renew = self._stream_records + max(1, self._lease_count // 8)

    def _on_status(self, status: int) -> None:
        c = self._c
        kind = classify_status(status)
        if kind == "warning":
            c.status_warnings += 1
            return
        if kind == "saturation":
            c.saturations += 1
        c.status_errors += 1
        self._last_error_status = status

    def _on_idle(self) -> None:
        """No datagram for 100 ms: if the stream went silent, ask for it again."""
        if not self._running or self._latest is None:
            return
        now = time.monotonic_ns()
        silence = min(now - self._latest[0], now - self._last_start_ns)
        if silence > self._restart_after_s * 1e9:
            self._c.restarts += 1
            log.debug("Net F/T silent for %.3f s: sending start again", silence / 1e9)
            self._send_start()

    # Consumer side -----------------------------------------------------------------------------
    def _to_sample(self, item: tuple[int, tuple[int, ...]]) -> WrenchSample:
        t, (rdt, ft, status, fx, fy, fz, tx, ty, tz) = item
        fs, ts = self._f_scale, self._t_scale
        return WrenchSample(
            force_n=(fx * fs, fy * fs, fz * fs),
            torque_nm=(tx * ts, ty * ts, tz * ts),
            t_mono_ns=t,
            rdt_sequence=rdt,
            ft_sequence=ft,
            status=status,
        )

    def latest(self) -> WrenchSample | None:
        """The newest sample (N, N·m, host arrival time), or None before the first one."""
        item = self._latest
        cached_item, cached_sample = self._cached
        if item is cached_item:
            return cached_sample
        sample = None if item is None else self._to_sample(item)
        self._cached = (item, sample)
        return sample

    def drain(self) -> list[WrenchSample]:
        """Every sample since the previous drain, oldest first (the buffer is bounded: see stats)."""
        buffer = self._buffer
        popleft = buffer.popleft
        to_sample = self._to_sample
        return [to_sample(popleft()) for _ in range(len(buffer))]

    @property
    def stats(self) -> NetFTStats:
        c = self._c
        latest = self._latest
        now = time.monotonic_ns()
        age = math.inf if latest is None else (now - latest[0]) / 1e9
        rate = 0.0 if latest is None else self._box_rate(latest[1])
        return NetFTStats(
            received=c.received,
            lost=c.lost,
            duplicates=c.duplicates,
            out_of_order=c.out_of_order,
            malformed=c.malformed,
            datagrams=c.datagrams,
            status_warnings=c.status_warnings,
            status_errors=c.status_errors,
            saturations=c.saturations,
            ft_stalls=c.ft_stalls,
            resyncs=c.resyncs,
            buffer_overflows=c.buffer_overflows,
            start_requests=c.start_requests,
            restarts=c.restarts,
            newest_age_s=age,
            rate_hz=rate,
            restart_gap=c.restart_gap,
        )

    def _box_rate(self, rec: tuple[int, ...]) -> float:
        """Records per second on the box's clock: rdt steps per ft_sequence step, times 7000 Hz."""
        rdt0, ft0 = self._stream_first
        ft_steps = (rec[1] - ft0) & SEQ_MASK if ft0 >= 0 else 0
        return INTERNAL_RATE_HZ * ((rec[0] - rdt0) & SEQ_MASK) / ft_steps if ft_steps else 0.0

    @property
    def stale_after_s(self) -> float:
        """The staleness limit: as configured, else 50 ms or four datagram periods if longer."""
        if self._stale_after_s is not None:
            return self._stale_after_s
        k = (self.device_info.rdt_buffer_size or 1) if self.mode == "buffered" else 1
        return max(0.05, 4.0 * k / self.rdt_rate_hz)

    def health(self) -> SensorHealth:
        """ok is False on a device error status (sticky until seen here once), an ft_sequence stall,
        a stale newest sample, a dead receiver or a closed reader; reason says which."""
        stats = self.stats
        latest = self._latest
        status = STATUS_OK if latest is None else latest[1][2]
        reasons = self._health_reasons(stats, status)
        return SensorHealth(
            ok=not reasons,
            age_s=stats.newest_age_s,
            status=status,
            reason="; ".join(reasons),
            counters=stats.counters(),
        )

    def _health_reasons(self, stats: NetFTStats, status: int) -> list[str]:
        reasons: list[str] = []
        if self._closed:
            reasons.append("reader closed")
        if self._thread_error is not None:
            reasons.append(f"receiver thread died: {self._thread_error!r}")
        kind = classify_status(status)
        if kind in ("saturation", "error"):
            reasons.append(f"device status 0x{status:08X} ({_STATUS_TEXT[kind]})")
        elif stats.status_errors > self._errors_seen:
            reasons.append(
                f"{stats.status_errors - self._errors_seen} record(s) with device status "
                f"0x{self._last_error_status:08X} since the last check"
            )
        self._errors_seen = stats.status_errors
        if self._stall_run >= self._ft_stall_limit:
            reasons.append(f"ft_sequence stalled at {self._prev_ft} for {self._stall_run} records")
        if math.isinf(stats.newest_age_s):
            reasons.append("no sample yet")
        elif stats.newest_age_s > self.stale_after_s:
            reasons.append(f"stale: newest sample {stats.newest_age_s:.3f} s old (limit {self.stale_after_s} s)")
        return reasons


_STATUS_TEXT = {"saturation": "saturation or A/D error", "error": "device error"}


def _check_positive(name: str, value: float | None, *, allow_none: bool = False) -> None:
    if value is None and allow_none:
        return
    if value is None or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
