"""A trial log read in file order, tick by tick: the inputs `valve replay` serves and the outputs it compares.

analysis.load reads a log as columns per topic (what statistics need). Replay needs the order the trial wrote
its messages in, because that order is the tick structure (runner/trial/phases.py): a tick starts with its
/robot/joint_state; the /ft/wrench samples after it are the ones the tick drained; then come the tick's
/robot/joint_command, /controller/state (while correcting) and /loop/timing. The samples before the first
tick are those drained before it. A message's tick is therefore the last /robot/joint_state before it.

`read_trial_log` scans the file once (chunks decompressed and their CRCs checked; a file cut short is read up
to its last whole chunk, as analysis.load and `valve recover` do) and returns a `RecordedTrial`;
`RecordedTrial.tape` turns it into the replay drivers' `Tape` (drivers/replay.py), refusing, with what is
missing, a log whose inputs are incomplete.
"""

from __future__ import annotations

import hashlib
import json
import struct
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import orjson
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Chunk, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream

from drivers import replay
from drivers.base import JointState, WrenchSample
from protocols import record
from protocols.schema import Protocol, ProtocolError, Trial, protocol_from_dict

_MAGIC = b"\x89MCAP0\r\n"
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK, _OP_METADATA, _OP_DATA_END = 0x03, 0x04, 0x05, 0x06, 0x0C, 0x0F
_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time

# Trial abort reasons that name an input from outside the trial (runner/trial/safety.py's wording).
_ARM_FAULT = "arm reports a fault"
_SENSOR_PREFIX = "wrench sensor: "
_SENSOR_OWN = ("wrench sensor: non-finite torque",)  # the trial's own check of the values, not the sensor's health
_NOT_CONFIRMED = "the operator did not confirm the grasp ("
_OUTPUT_TOPICS = (record.JOINT_COMMAND, record.CONTROLLER_STATE, record.LOOP_TIMING)


class LogRefused(Exception):
    """The log cannot be replayed (the message names the file and what is missing or wrong)."""

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


class RawMessage(NamedTuple):
    channel_id: int
    sequence: int
    log_time_ns: int
    data: bytes | memoryview  # the JSON, as in the file


@dataclass
class LoggedTick:
    """One tick of the log: its joint state, the samples it drained and the outputs it wrote."""

    index: int  # 0-based among the log's ticks
    log_time_ns: int  # its /robot/joint_state's, which is the tick's start
    phase: str  # the trial's phase then
    joint_state: dict[str, Any]
    wrenches: list[dict[str, Any]] = field(default_factory=list)
    outputs: dict[str, dict[str, Any]] = field(default_factory=dict)  # topic -> message (_OUTPUT_TOPICS)

    @property
    def complete(self) -> bool:
        return record.LOOP_TIMING in self.outputs


@dataclass
class RecordedTrial:
    path: Path
    metadata: dict[str, dict[str, str]]
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[RawMessage]  # every message, in file order
    ticks: list[LoggedTick]
    pre_wrenches: list[dict[str, Any]]  # drained before the first tick
    setup: dict[str, Any] | None  # the /trial/setup message (1.1)
    events: list[tuple[int, int, dict[str, Any]]]  # (tick it followed, -1 before the first; log time; message)
    truncated: bool
    truncation_reason: str = ""
    dropped_ticks: int = 0  # incomplete ticks at the end of a truncated log, left out

    @property
    def trial_meta(self) -> dict[str, str]:
        return self.metadata.get(record.META_TRIAL, {})

    @property
    def outcome(self) -> dict[str, str] | None:
        return self.metadata.get(record.META_OUTCOME)

    @property
    def version(self) -> str:
        return self.trial_meta.get("log_schema_version", "")

    @property
    def stem(self) -> str:
        return log_stem(self.path)

    def refuse(self, reason: str) -> LogRefused:
        return LogRefused(self.path, reason)

    # -- the experiment -------------------------------------------------------------------------------
    def protocol(self, overrides: tuple[str, ...] = ()) -> tuple[Protocol, Trial]:
        """The protocol the trial ran (with `overrides` applied) and the trial in it."""
        meta = self.metadata.get(record.META_PROTOCOL)
        if meta is None or "json" not in meta:
            raise self.refuse(f'no "{record.META_PROTOCOL}" metadata record: the protocol the trial ran is not in it')
        text = meta["json"]
        sha = meta.get("sha256", "")
        if sha and hashlib.sha256(text.encode("utf-8")).hexdigest() != sha:
            raise self.refuse(f'the "{record.META_PROTOCOL}" record\'s JSON does not match its sha256: corrupted')
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise self.refuse(f'the "{record.META_PROTOCOL}" record is not valid JSON ({exc})') from None
        try:
            protocol = protocol_from_dict(data, source="its protocol", overrides=overrides)
        except ProtocolError as exc:  # a bad --set, or a protocol this release no longer accepts
            raise self.refuse(str(exc)) from None
        tid = self.trial_meta.get("trial_id", "")
        trial = next((t for t in protocol.trials() if t.trial_id == tid), None)
        if trial is None:
            raise self.refuse(f"trial {tid!r} is not in its protocol's grid")
        return protocol, trial

    # -- the inputs -----------------------------------------------------------------------------------
    def tape(self) -> tuple[replay.Tape, list[str]]:
        """The replay drivers' inputs, and notes on what was derived rather than read. Raises LogRefused."""
        notes: list[str] = []
        ticks = self.ticks
        if not ticks and self.setup is None:  # (a trial that ended in planning has its start in /trial/setup)
            raise self.refuse(f"no tick to replay: {record.JOINT_STATE} holds no message")
        if ticks and not self.pre_wrenches and not any(t.wrenches for t in ticks):
            raise self.refuse(f"{record.FT_WRENCH} holds no sample: the torques the controller read are not in it")
        for t in ticks[:-1]:
            if not t.complete:
                raise self.refuse(f"tick {t.index} has no {record.LOOP_TIMING} message: its clock is not in the log")
        origin = self._clock_origin(notes)
        start_ns = 0
        if ticks:
            lt0 = ticks[0].outputs.get(record.LOOP_TIMING)
            start_ns = ticks[0].log_time_ns - origin - (_ns(lt0["t_s"]) if lt0 is not None else 0)
        tape_ticks = []
        for t in ticks:
            t_ns = t.log_time_ns - origin
            lt = t.outputs.get(record.LOOP_TIMING)
            if lt is not None and _ns(lt["t_s"]) != t_ns - start_ns:
                raise self.refuse(f"tick {t.index}: {record.LOOP_TIMING} t_s {lt['t_s']} disagrees with the tick's log "
                                  "time: the log's clock is inconsistent")  # fmt: skip
            tape_ticks.append(replay.TapeTick(
                t_ns=t_ns,
                compute_ns=None if lt is None else _ns(lt["compute_s"]),
                state=self._joint_state(t.joint_state, f"tick {t.index}: {record.JOINT_STATE}"),
                samples=tuple(self._sample(w, f"tick {t.index}: {record.FT_WRENCH}") for w in t.wrenches),
                commanded=record.JOINT_COMMAND in t.outputs,
            ))  # fmt: skip
        return replay.Tape(
            simulated=self._simulated(notes),
            start_ns=start_ns,
            start_state=self._start_state(notes),
            pre_samples=tuple(self._sample(w, f"before the first tick: {record.FT_WRENCH}") for w in self.pre_wrenches),
            ticks=tuple(tape_ticks),
            end=self._end(notes),
        ), notes

    def answer(self) -> tuple[bool, str]:
        """The operator's answer to the grasp prompt: no only where the log's trial ended on it."""
        reason = (self.outcome or {}).get("reason", "")
        if reason.startswith(_NOT_CONFIRMED) and reason.endswith(")"):
            return False, reason[len(_NOT_CONFIRMED) : -1]
        return True, "yes (as logged)"

    def valve_and_mount(self) -> tuple[np.ndarray | None, tuple[np.ndarray, np.ndarray, float] | None]:
        """T_V^R and (R_S^V, origin, sign) as /trial/setup recorded them (None in a 1.0 log)."""
        s = self.setup
        if s is None:
            return None, None
        try:
            t_v = np.array(s["t_valve_in_base"], dtype=float).reshape(4, 4)
            r_s = np.array(s["sensor_rotation_in_valve"], dtype=float).reshape(3, 3)
            origin = np.array(s["sensor_origin_in_valve_m"], dtype=float).reshape(3)
            sign = float(s["sensor_sign"])
        except (KeyError, TypeError, ValueError) as exc:
            raise self.refuse(f"{record.TRIAL_SETUP}: the valve pose or sensor mount is unreadable ({exc})") from None
        return t_v, (r_s, origin, sign)

    def _clock_origin(self, notes: list[str]) -> int:
        """The log time of the trial clock's zero: every event has both (log time, t_s of the same reading)."""
        for _, log_time, ev in self.events:
            t_s = ev.get("t_s")
            if isinstance(t_s, int | float):
                return log_time - _ns(t_s)
        notes.append("no /events message: the samples' and states' stamps are taken relative to the first tick")
        return self.ticks[0].log_time_ns if self.ticks else 0

    def _simulated(self, notes: list[str]) -> bool:
        if self.setup is not None:
            clock = self.setup.get("clock")
            if clock not in (record.CLOCK_SIMULATED, record.CLOCK_WALL):
                raise self.refuse(f"{record.TRIAL_SETUP}: clock {clock!r} is neither "
                                  f"{record.CLOCK_SIMULATED!r} nor {record.CLOCK_WALL!r}")  # fmt: skip
            return clock == record.CLOCK_SIMULATED
        # 1.0: the clock's kind decides only whether a tick can overrun; a log with no overrun replays the
        # same either way, and one with an overrun ran on the wall clock.
        overran = any(t.outputs.get(record.LOOP_TIMING, {}).get("overrun") for t in self.ticks)
        notes.append(f"1.0 log: the clock's kind is not logged; taken as {'wall' if overran else 'simulated'} "
                     "(where no tick overran, either kind replays the same)")  # fmt: skip
        return not overran

    def _start_state(self, notes: list[str]) -> JointState:
        if self.setup is not None:
            where = f"{record.TRIAL_SETUP}"
            s = self.setup
            try:
                q, qd = _vector(s["q_start_rad"], 7), _vector(s["qd_start_rad_s"], 7)
                return JointState(q, qd, _ns(s["start_t_s"]))
            except (KeyError, TypeError, ValueError) as exc:
                raise self.refuse(f"{where}: the joint state the trial started from is unreadable ({exc})") from None
        if _minor(self.version) >= 1:
            raise self.refuse(f"no {record.TRIAL_SETUP} message, which a {self.version} log writes before its first "
                              "tick: the joint state the trial planned from is not in it")  # fmt: skip
        notes.append("1.0 log: the joint state the trial planned from is taken from its first tick "
                     "(the same reading on the simulated clock)")  # fmt: skip
        first = self._joint_state(self.ticks[0].joint_state, f"tick 0: {record.JOINT_STATE}")
        return first

    def _end(self, notes: list[str]) -> replay.TapeEnd:
        outcome = self.outcome
        if self.truncated or outcome is None or "recovered_from" in outcome:
            notes.append(f"truncated ({self.truncation_reason or 'no outcome record'}): replayed up to its last "
                         f"complete tick, {len(self.ticks) - 1}")  # fmt: skip
            return replay.TapeEnd()
        status, reason = outcome.get("status", ""), outcome.get("reason", "")
        if status == "failed":
            return replay.TapeEnd(replay.END_FAILED, reason)
        if status != "aborted" or not self.ticks or self.ticks[-1].complete:
            return replay.TapeEnd()
        interrupted = outcome.get(record.OUTCOME_INTERRUPTED)
        if interrupted is None:  # 1.0: the stop request's reason is the session's wording
            interrupted = reason.startswith("interrupted by the operator")
            if interrupted:
                notes.append("1.0 log: its stop request is recognised by its wording")
        elif interrupted not in ("True", "False", "true", "false"):
            raise self.refuse(f'outcome "{record.OUTCOME_INTERRUPTED}" is {interrupted!r}, not True or False')
        else:
            interrupted = interrupted.lower() == "true"
        if interrupted:
            return replay.TapeEnd(replay.END_STOP, reason)
        if reason == _ARM_FAULT:
            return replay.TapeEnd(replay.END_ARM_FAULT, reason)
        if reason.startswith(_SENSOR_PREFIX) and reason not in _SENSOR_OWN:
            return replay.TapeEnd(replay.END_SENSOR, reason[len(_SENSOR_PREFIX) :])
        return replay.TapeEnd()  # the trial's own check: today's code must trip on it again

    def _joint_state(self, msg: dict[str, Any], where: str) -> JointState:
        try:
            return JointState(_vector(msg["q_rad"], 7), _vector(msg["qd_rad_s"], 7), _ns(msg["t_s"]))
        except (KeyError, TypeError, ValueError) as exc:
            raise self.refuse(f"{where} lacks {exc} (q_rad and qd_rad_s: 7 numbers each, and t_s)") from None

    def _sample(self, msg: dict[str, Any], where: str) -> WrenchSample:
        try:
            force = (float(msg["fx_n"]), float(msg["fy_n"]), float(msg["fz_n"]))
            torque = (float(msg["tx_nm"]), float(msg["ty_nm"]), float(msg["tz_nm"]))
            return WrenchSample(force, torque, _ns(msg["t_s"]), int(msg.get("rdt_sequence", 0)),
                                int(msg.get("ft_sequence", 0)), int(msg.get("status", 0)))  # fmt: skip
        except (KeyError, TypeError, ValueError) as exc:
            raise self.refuse(f"{where} lacks {exc} (fx_n … tz_nm and t_s)") from None


def log_stem(path: Path) -> str:
    """A log's name without .mcap or .mcap.part (what the files `valve replay --out` writes are named after)."""
    return path.name.removesuffix(".part").removesuffix(".mcap")


def _ns(t_s: float) -> int:
    """Integer ns back from a t_s the trial computed as ns·1e-9 (exact below 10⁶ s)."""
    if isinstance(t_s, bool) or not isinstance(t_s, int | float):
        raise TypeError(f"t_s {t_s!r} is not a number")
    return round(t_s * 1e9)


def _minor(version: str) -> int:
    """The minor number of a record format version ("1.1" -> 1); 0 when there is none."""
    _, _, minor = version.partition(".")
    return int(minor) if minor.isdigit() else 0


def _vector(values: Any, n: int) -> np.ndarray:
    v = np.array([np.nan if x is None else x for x in values], dtype=float)
    if v.shape != (n,):
        raise ValueError(f"{len(v)} values, not {n}")
    return v


# Reading ------------------------------------------------------------------------------------------------


class _Bad(Exception):
    pass


class _Scan:
    """One pass over the data section, in file order."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.messages: list[RawMessage] = []
        self.stopped = ""  # why the scan stopped before a DataEnd record ("" when it reached one)

    def run(self, buf: bytes) -> None:
        view, end, pos = memoryview(buf), len(buf), len(_MAGIC)
        while True:
            if pos + 9 > end:
                self.stopped = "the file ends without a DataEnd record (its writer did not finish)"
                return
            op, length = _RECORD_HEAD.unpack_from(buf, pos)
            body, nxt = pos + 9, pos + 9 + length
            if nxt > end:
                self.stopped = f"the file ends inside a record (opcode 0x{op:02x}) at byte {pos}"
                return
            try:
                if op == _OP_CHUNK:
                    data = _chunk(view, body, nxt)
                    self._records(memoryview(data), 0, len(data))
                elif op == _OP_DATA_END:
                    return
                else:
                    self._records(view, pos, nxt)
            except _Bad as exc:
                self.stopped = f"unreadable record at byte {pos}: {exc}"
                return
            pos = nxt

    def _records(self, view: memoryview, pos: int, end: int) -> None:
        found: list[RawMessage] = []  # a chunk is taken whole or not at all
        while pos < end:
            if pos + 9 > end:
                raise _Bad("record header past the end")
            op, length = _RECORD_HEAD.unpack_from(view, pos)
            body, nxt = pos + 9, pos + 9 + length
            if nxt > end:
                raise _Bad("record past the end")
            if op == _OP_MESSAGE:
                cid, seq, t, _ = _MESSAGE_HEAD.unpack_from(view, body)
                if cid not in self.channels:
                    raise _Bad(f"message on unknown channel {cid}")
                found.append(RawMessage(cid, seq, t, view[body + 22 : nxt]))
            elif op in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
                try:
                    stream = ReadDataStream(BytesIO(view[body:nxt]))
                    if op == _OP_SCHEMA:
                        s = Schema.read(stream)
                        self.schemas.setdefault(s.id, s)
                    elif op == _OP_CHANNEL:
                        c = Channel.read(stream)
                        self.channels.setdefault(c.id, c)
                    else:
                        m = Metadata.read(stream)
                        self.metadata[m.name] = dict(m.metadata)
                except Exception as exc:
                    raise _Bad(f"malformed record (opcode 0x{op:02x}): {exc}") from None
            pos = nxt
        self.messages.extend(found)


def _chunk(view: memoryview, body: int, nxt: int) -> bytes:
    """A chunk's records, decompressed and checked against its CRC (by mcap's own reader functions)."""
    try:
        chunk = Chunk.read(ReadDataStream(BytesIO(view[body:nxt])))
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        return stream.read(size)
    except Exception as exc:  # a torn header, an unknown compression, a CRC mismatch
        raise _Bad(f"unreadable chunk: {exc}") from None


def read_trial_log(path: str | Path) -> RecordedTrial:
    """Read one trial log for replay. Raises LogRefused for a file that is no trial log of a supported version."""
    path = Path(path)
    try:
        buf = path.read_bytes()
    except OSError as exc:  # missing, a directory, no permission
        raise LogRefused(path, f"cannot read it: {exc.strerror or exc}") from None
    if buf[: len(_MAGIC)] != _MAGIC:
        raise LogRefused(path, "not an MCAP file (no MCAP magic at the start)")
    scan = _Scan()
    scan.run(buf)
    trial = scan.metadata.get(record.META_TRIAL)
    if trial is None:
        raise LogRefused(path, f'no "{record.META_TRIAL}" metadata record: not a trial log')
    version = trial.get("log_schema_version", "")
    if version.split(".")[0] not in record.SUPPORTED_LOG_SCHEMA_MAJORS:
        raise LogRefused(path, f"record format {version or '(none)'} is not supported: this release replays "
                               f"{', '.join(m + '.x' for m in record.SUPPORTED_LOG_SCHEMA_MAJORS)} "
                               "(use the valve release that wrote it)")  # fmt: skip
    truncated = scan.stopped != "" or path.name.endswith(".mcap.part")
    reason = scan.stopped or ("file named *.mcap.part: its writer did not finish" if truncated else "")
    rec = RecordedTrial(path, scan.metadata, scan.schemas, scan.channels, scan.messages, [], [], None, [],
                        truncated, reason)  # fmt: skip
    _structure(rec, _decode(rec))
    return rec


def _decode(rec: RecordedTrial) -> list[dict[str, Any]]:
    """Every message's JSON, in file order (one orjson call per topic)."""
    by_channel: dict[int, list[int]] = {}
    for i, m in enumerate(rec.messages):
        by_channel.setdefault(m.channel_id, []).append(i)
    out: list[Any] = [None] * len(rec.messages)
    for cid, idx in by_channel.items():
        ch = rec.channels[cid]
        if ch.topic not in record.TOPICS:
            continue
        if ch.message_encoding != record.MESSAGE_ENCODING:
            raise rec.refuse(f"{ch.topic}: message encoding {ch.message_encoding!r} is not JSON")
        try:
            rows = orjson.loads(b"[" + b",".join(rec.messages[i].data for i in idx) + b"]")
        except orjson.JSONDecodeError:
            raise rec.refuse(f"{ch.topic}: a message is not valid JSON") from None
        for i, row in zip(idx, rows, strict=True):
            if not isinstance(row, dict):
                raise rec.refuse(f"{ch.topic}: a message is not a JSON object")
            out[i] = row
    return out


def _structure(rec: RecordedTrial, decoded: list[dict[str, Any]]) -> None:
    """Group the messages into ticks (module doc)."""
    ticks, phase, cur = rec.ticks, "", None
    for m, msg in zip(rec.messages, decoded, strict=True):
        if msg is None:
            continue
        topic = rec.channels[m.channel_id].topic
        if topic == record.JOINT_STATE:
            cur = LoggedTick(len(ticks), m.log_time_ns, phase, msg)
            ticks.append(cur)
        elif topic == record.FT_WRENCH:
            (rec.pre_wrenches if cur is None else cur.wrenches).append(msg)
        elif topic in _OUTPUT_TOPICS:
            if cur is None:
                raise rec.refuse(f"a {topic} message comes before the first {record.JOINT_STATE}")
            if topic in cur.outputs:
                raise rec.refuse(f"tick {cur.index} holds two {topic} messages")
            cur.outputs[topic] = msg
        elif topic == record.EVENTS:
            rec.events.append((-1 if cur is None else cur.index, m.log_time_ns, msg))
            if msg.get("kind") == record.EVENT_PHASE:
                phase = str(msg.get("phase", ""))
        elif topic == record.TRIAL_SETUP and rec.setup is None:
            rec.setup = msg
    if rec.truncated or rec.outcome is None or "recovered_from" in rec.outcome:
        while ticks and not ticks[-1].complete:  # a tick the file was cut inside of
            ticks.pop()
            rec.dropped_ticks += 1
