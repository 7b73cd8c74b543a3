"""Read trial logs (MCAP, the record format of protocols/record.py) into pandas.

One pass over each file's bytes: schemas, channels, metadata and messages are collected in file
order; only the messages of the requested topics are kept and JSON-decoded (orjson, one call per
topic), and each topic's columns are built from lists. A log whose writer never finished (no
DataEnd record, or a file named ``*.mcap.part``) is read up to its last complete chunk and
flagged ``truncated``; so is a log with a damaged chunk (its CRC does not match what it holds), read up
to the chunk before it. A log whose data section is whole but whose summary or footer is cut short or
damaged says so in ``summary_problem`` (readers that seek, Foxglove's among them, need the summary;
`valve recover` writes a whole copy).
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import numpy as np
import orjson
import pandas as pd
from mcap.data_stream import ReadDataStream
from mcap.records import Channel, Metadata, Schema

from protocols import record

__all__ = [
    "ANALYSIS_TOPICS",
    "LoadedLog",
    "LogError",
    "Skipped",
    "find_logs",
    "load_log",
    "load_logs",
    "tail_problem",
]

# The topics the analysis needs: the law's state (tilts, torques, n, θ, V) and the phase events.
ANALYSIS_TOPICS: tuple[str, ...] = (record.CONTROLLER_STATE, record.EVENTS)

_MAGIC = b"\x89MCAP0\r\n"
_LOG_SUFFIXES = (".mcap", ".mcap.part")

# MCAP opcodes (https://mcap.dev/spec).
_OP_FOOTER = 0x02
_OP_SCHEMA = 0x03
_OP_CHANNEL = 0x04
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_METADATA = 0x0C
_OP_DATA_END = 0x0F

_RECORD_HEAD = struct.Struct("<BQ")  # opcode, body length
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression length
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, summary crc


class LogError(Exception):
    """A file that cannot be analysed; the message names the file and the reason."""

    def __init__(self, path: Path | str, reason: str) -> None:
        self.path = Path(path)
        self.reason = reason
        super().__init__(f"{path}: {reason}")


@dataclass(frozen=True)
class Skipped:
    """A path that was not analysed, and why."""

    path: Path
    reason: str


@dataclass
class LoadedLog:
    """One trial log in memory.

    ``topics`` holds one DataFrame per decoded topic (columns: ``log_time_ns`` and the topic's
    fields in the order of record.py; an array field ``q_rad`` of length 7 becomes ``q_rad_0`` …
    ``q_rad_6``). ``message_counts`` counts every topic's messages, decoded or not.
    """

    path: Path
    trial: dict[str, str] | None
    protocol: dict | None
    protocol_sha256: str | None
    outcome: dict[str, str] | None
    metadata: dict[str, dict[str, str]]
    topics: dict[str, pd.DataFrame]
    message_counts: dict[str, int]
    schemas: dict[str, str]  # topic -> schema name
    topic_spans_ns: dict[str, tuple[int, int]]  # topic -> (first, last) log time of its messages
    truncated: bool
    truncation_reason: str = ""
    summary_problem: str = ""  # what is wrong with a whole data section's summary or footer ("" when nothing)
    bytes_read: int = 0
    notes: list[str] = field(default_factory=list)

    @property
    def n_messages(self) -> int:
        return sum(self.message_counts.values())

    @property
    def duration_s(self) -> float:
        """Span of all messages' log times (s); 0 for a log without messages."""
        if not self.topic_spans_ns:
            return 0.0
        first = min(a for a, _ in self.topic_spans_ns.values())
        last = max(b for _, b in self.topic_spans_ns.values())
        return (last - first) * 1e-9

    def rate_hz(self, topic: str) -> float:
        """Mean message rate of a topic over its own span; NaN with fewer than two messages."""
        n = self.message_counts.get(topic, 0)
        span = self.topic_spans_ns.get(topic)
        if n < 2 or span is None or span[1] <= span[0]:
            return float("nan")
        return (n - 1) / ((span[1] - span[0]) * 1e-9)

    @property
    def trial_id(self) -> str:
        if self.trial and self.trial.get("trial_id"):
            return self.trial["trial_id"]
        return _stem(self.path)

    def frame(self, topic: str) -> pd.DataFrame:
        """The topic's DataFrame (empty, with the record format's columns, if it has no messages)."""
        df = self.topics.get(topic)
        if df is None:
            fields = record.TOPICS[topic].fields if topic in record.TOPICS else {}
            return pd.DataFrame({"log_time_ns": pd.Series(dtype="int64"), **{f: [] for f in fields}})
        return df


def _stem(path: Path) -> str:
    name = path.name
    for suffix in (".mcap.part", ".mcap"):
        if name.endswith(suffix):
            return name[: -len(suffix)]
    return path.stem


def _is_log_name(path: Path) -> bool:
    return path.name.endswith(_LOG_SUFFIXES)


def find_logs(paths: Iterable[str | Path]) -> tuple[list[Path], list[Skipped]]:
    """Expand files and directories into trial log files (``*.mcap``, ``*.mcap.part``, recursively).

    A path given as a file is taken whatever its name (the loader then says if it is not MCAP).
    Returns the files in a stable order without duplicates, and the paths that gave none.
    """
    files: list[Path] = []
    skipped: list[Skipped] = []
    seen: set[Path] = set()
    for raw in paths:
        p = Path(raw)
        if p.is_dir():
            found = sorted(q for q in p.rglob("*") if q.is_file() and _is_log_name(q))
            if not found:
                skipped.append(Skipped(p, "directory holds no *.mcap or *.mcap.part log"))
        elif p.is_file():
            found = [p]
        else:
            skipped.append(Skipped(p, "no such file or directory"))
            continue
        for q in found:
            key = q.resolve()
            if key not in seen:
                seen.add(key)
                files.append(q)
    return files, skipped


def load_log(
    path: str | Path,
    topics: Sequence[str] | None = ANALYSIS_TOPICS,
    *,
    require_trial: bool = True,
) -> LoadedLog:
    """Read one trial log.

    ``topics``: the topics to decode into DataFrames (``None``: all). Every topic is counted.
    ``require_trial``: raise LogError when the "trial" metadata record is missing.
    Raises LogError for a missing or unreadable file, a file that is not MCAP, or undecodable
    messages; a truncated file is not an error (see ``LoadedLog.truncated``).
    """
    path = Path(path)
    try:
        buf = path.read_bytes()
    except FileNotFoundError:
        raise LogError(path, "no such file") from None
    except IsADirectoryError:
        raise LogError(path, "is a directory, not a log file") from None
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from None
    if len(buf) < len(_MAGIC) or buf[: len(_MAGIC)] != _MAGIC:
        raise LogError(path, "not an MCAP file (no MCAP magic at the start)")

    want = None if topics is None else frozenset(topics)
    scan = _Scan(want)
    scan.run(buf)

    metadata = scan.metadata
    trial = metadata.get(record.META_TRIAL)
    if trial is None and require_trial:
        raise LogError(path, f'no "{record.META_TRIAL}" metadata record: not a trial log')
    protocol, sha = None, None
    notes: list[str] = []
    version = (trial or {}).get("log_schema_version", "")
    if version and version.split(".")[0] not in record.SUPPORTED_LOG_SCHEMA_MAJORS:
        raise LogError(
            path,
            f"log schema version {version} is not supported (this analysis reads "
            f"{', '.join(m + '.x' for m in record.SUPPORTED_LOG_SCHEMA_MAJORS)}); use a matching valve release",
        )
    if version and version != record.LOG_SCHEMA_VERSION:
        notes.append(f"log schema version {version}; this analysis reads {record.LOG_SCHEMA_VERSION}")
    proto_meta = metadata.get(record.META_PROTOCOL)
    if proto_meta is not None:
        sha = proto_meta.get("sha256")
        try:
            protocol = orjson.loads(proto_meta.get("json", "null"))
        except orjson.JSONDecodeError:
            notes.append('the "protocol" metadata holds invalid JSON; ignored')
        if protocol is not None and not isinstance(protocol, dict):
            notes.append('the "protocol" metadata is not a JSON object; ignored')
            protocol = None

    truncated = scan.truncation_reason != ""
    reason = scan.truncation_reason
    if path.name.endswith(".mcap.part"):
        truncated = True
        reason = reason or "file named *.mcap.part: its writer did not finish"
    tail = tail_problem(buf, scan.data_end) if scan.data_end is not None and not truncated else ""
    if tail:
        notes.append(f"summary: {tail} (the data is whole; `valve recover` writes a whole copy)")

    counts: dict[str, int] = {}
    schema_names: dict[str, str] = {}
    frames: dict[str, pd.DataFrame] = {}
    spans: dict[str, tuple[int, int]] = {}
    for cid, n in scan.counts.items():
        ch = scan.channels[cid]
        counts[ch.topic] = counts.get(ch.topic, 0) + n
        if cid in scan.spans:
            a, b = scan.spans[cid]
            old = spans.get(ch.topic)
            spans[ch.topic] = (a, b) if old is None else (min(a, old[0]), max(b, old[1]))
        sch = scan.schemas.get(ch.schema_id)
        if sch is not None:
            schema_names[ch.topic] = sch.name
    for cid, (times, parts) in scan.kept.items():
        ch = scan.channels[cid]
        if ch.message_encoding != record.MESSAGE_ENCODING:
            notes.append(f"{ch.topic}: message encoding {ch.message_encoding!r} is not JSON; not decoded")
            continue
        frames[ch.topic] = _frame(path, ch.topic, times, parts, scan.schemas.get(ch.schema_id))

    return LoadedLog(
        path=path,
        trial=trial,
        protocol=protocol,
        protocol_sha256=sha,
        outcome=metadata.get(record.META_OUTCOME),
        metadata=metadata,
        topics=frames,
        message_counts=counts,
        schemas=schema_names,
        topic_spans_ns=spans,
        truncated=truncated,
        truncation_reason=reason,
        summary_problem=tail,
        bytes_read=len(buf),
        notes=notes,
    )


def load_logs(
    paths: Iterable[str | Path], topics: Sequence[str] | None = ANALYSIS_TOPICS
) -> tuple[list[LoadedLog], list[Skipped]]:
    """Load every log under ``paths``; files that fail are returned as Skipped, not raised."""
    files, skipped = find_logs(paths)
    logs: list[LoadedLog] = []
    for f in files:
        try:
            logs.append(load_log(f, topics))
        except LogError as e:
            skipped.append(Skipped(e.path, e.reason))
    return logs, skipped


class _Scan:
    """The single pass over a file's records."""

    def __init__(self, want: frozenset[str] | None) -> None:
        self.want = want
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.keep: dict[int, bool] = {}
        self.counts: dict[int, int] = {}
        self.kept: dict[int, tuple[list[int], list[memoryview]]] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.spans: dict[int, list[int]] = {}  # channel id -> [first, last] log time (ns)
        self.truncation_reason = ""
        self.data_end: int | None = None  # where the data section ends (after DataEnd), once it is read

    def run(self, buf: bytes) -> None:
        view = memoryview(buf)
        end = len(buf)
        pos = len(_MAGIC)
        while True:
            if pos == end:
                self.truncation_reason = "the file ends without a DataEnd record (its writer did not finish)"
                return
            if pos + 9 > end:
                self.truncation_reason = "the file ends inside a record header"
                return
            op, length = _RECORD_HEAD.unpack_from(buf, pos)
            body = pos + 9
            nxt = body + length
            if nxt > end:
                self.truncation_reason = f"the file ends inside a record (opcode 0x{op:02x}) at byte {pos}"
                return
            if op == _OP_CHUNK:
                try:
                    data = _chunk_records(view, body, nxt)
                    self._records(memoryview(data), 0, len(data))
                except _BadRecord as e:
                    what = "damaged" if isinstance(e, _BadCRC) else "unreadable"
                    self.truncation_reason = f"{what} chunk at byte {pos}: {e}"
                    return
            elif op == _OP_DATA_END:
                # The data section is complete; the summary section repeats what we have (tail_problem checks it).
                (crc,) = struct.unpack_from("<I", buf, body) if length >= 4 else (0,)
                got = zlib.crc32(view[:pos]) if crc else 0
                if got != crc:
                    self.truncation_reason = (f"damaged data section: its CRC does not match (recorded "
                                              f"0x{crc:08x}, computed 0x{got:08x}): a record outside the chunks "
                                              "changed")  # fmt: skip
                self.data_end = nxt
                return
            else:
                try:
                    self._record(view, op, body, nxt)
                except _BadRecord as e:
                    self.truncation_reason = f"unreadable record at byte {pos}: {e}"
                    return
            pos = nxt

    def _records(self, view: memoryview, pos: int, end: int) -> None:
        # The hot loop: a chunk holds mostly messages, parsed inline.
        head = _RECORD_HEAD.unpack_from
        mhead = _MESSAGE_HEAD.unpack_from
        keep, counts, kept, spans = self.keep, self.counts, self.kept, self.spans
        while pos < end:
            if pos + 9 > end:
                raise _BadRecord("record header past the end of the chunk")
            op, length = head(view, pos)
            body = pos + 9
            nxt = body + length
            if nxt > end:
                raise _BadRecord("record past the end of the chunk")
            if op == _OP_MESSAGE:
                cid, _seq, t, _pub = mhead(view, body)
                if cid not in keep:
                    raise _BadRecord(f"message on unknown channel {cid}")
                counts[cid] += 1
                sp = spans.get(cid)
                if sp is None:
                    spans[cid] = [t, t]
                elif t > sp[1]:
                    sp[1] = t
                elif t < sp[0]:
                    sp[0] = t
                if keep[cid]:
                    times, parts = kept[cid]
                    times.append(t)
                    parts.append(view[body + 22 : nxt])
            else:
                self._record(view, op, body, nxt)
            pos = nxt

    def _record(self, view: memoryview, op: int, body: int, nxt: int) -> None:
        if op == _OP_MESSAGE:  # a message outside a chunk (an unchunked writer)
            self._records(view, body - 9, nxt)
            return
        if op not in (_OP_SCHEMA, _OP_CHANNEL, _OP_METADATA):
            return
        stream = ReadDataStream(BytesIO(view[body:nxt]))
        try:
            if op == _OP_SCHEMA:
                s = Schema.read(stream)
                self.schemas[s.id] = s
            elif op == _OP_CHANNEL:
                c = Channel.read(stream)
                if c.id not in self.channels:
                    self.channels[c.id] = c
                    self.counts[c.id] = 0
                    wanted = self.want is None or c.topic in self.want
                    self.keep[c.id] = wanted
                    if wanted:
                        self.kept[c.id] = ([], [])
            else:
                m = Metadata.read(stream)
                self.metadata[m.name] = dict(m.metadata)
        except Exception as e:  # a short or malformed record body
            raise _BadRecord(f"malformed record (opcode 0x{op:02x}): {e}") from None


class _BadRecord(Exception):
    pass


class _BadCRC(_BadRecord):
    """A chunk whose records do not have the CRC it recorded: bytes changed since it was written."""


def _chunk_records(view: memoryview, body: int, nxt: int) -> bytes | memoryview:
    if body + _CHUNK_HEAD.size > nxt:
        raise _BadRecord("chunk header too short")
    _start, _end, usize, crc, clen = _CHUNK_HEAD.unpack_from(view, body)
    p = body + _CHUNK_HEAD.size
    compression = bytes(view[p : p + clen]).decode()
    p += clen
    if p + 8 > nxt:
        raise _BadRecord("chunk header too short")
    (dlen,) = struct.unpack_from("<Q", view, p)
    p += 8
    if p + dlen > nxt:
        raise _BadRecord("chunk data past the end of the record")
    data = view[p : p + dlen]
    try:
        if compression == "":
            out: bytes | memoryview = data
        elif compression == "zstd":
            import zstandard

            out = zstandard.ZstdDecompressor().decompress(data, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            out = lz4.frame.decompress(data)
        else:
            raise _BadRecord(f"unsupported chunk compression {compression!r}")
    except _BadRecord:
        raise
    except Exception as e:
        raise _BadRecord(f"cannot decompress ({compression}): {e}") from None
    if len(out) != usize:
        raise _BadRecord(f"chunk decompressed to {len(out)} bytes, expected {usize}")
    if crc:  # 0: the writer did not compute one
        got = zlib.crc32(out)
        if got != crc:
            raise _BadCRC(f"its CRC does not match (recorded 0x{crc:08x}, computed 0x{got:08x})")
    return out


def tail_problem(buf: bytes | memoryview, data_end: int | None = None) -> str:
    """What is wrong with the end of a whole MCAP file: "" when it ends with its footer and closing magic,
    the footer points at the summary (right after the data section, `data_end`, when given) and the
    summary's CRC matches (https://mcap.dev/spec#footer-op0x02)."""
    n = len(buf)
    foot = n - len(_MAGIC) - _FOOTER.size
    if foot < len(_MAGIC) or bytes(buf[n - len(_MAGIC) :]) != _MAGIC:
        return "the file does not end with the MCAP magic: cut short inside its summary or footer"
    op, length, summary_start, _offsets, crc = _FOOTER.unpack_from(buf, foot)
    if op != _OP_FOOTER or length != _FOOTER.size - 9:
        return "no footer record before the closing magic: the summary or footer is damaged"
    start = summary_start or foot  # 0: no summary section
    if not len(_MAGIC) <= start <= foot or (data_end is not None and start != data_end):
        return f"the footer puts the summary at byte {summary_start}, not after the data section: it is damaged"
    if crc:  # from the summary's start through the footer's summary offset start
        got = zlib.crc32(buf[start : foot + _FOOTER.size - 4])
        if got != crc:
            return f"the summary's CRC does not match (recorded 0x{crc:08x}, computed 0x{got:08x}): it is damaged"
    return ""


def _schema_fields(topic: str, schema: Schema | None) -> list[str]:
    if schema is not None and schema.encoding == record.SCHEMA_ENCODING:
        try:
            props = orjson.loads(schema.data).get("properties")
            if isinstance(props, dict) and props:
                return list(props)
        except (orjson.JSONDecodeError, AttributeError):
            pass
    if topic in record.TOPICS:
        return list(record.TOPICS[topic].fields)
    return []


def _frame(path: Path, topic: str, times: list[int], parts: list[memoryview], schema: Schema | None) -> pd.DataFrame:
    try:
        rows = orjson.loads(b"[" + b",".join(parts) + b"]")
    except orjson.JSONDecodeError:
        for i, p in enumerate(parts):  # find the culprit to name it
            try:
                orjson.loads(p)
            except orjson.JSONDecodeError as e:
                raise LogError(path, f"{topic}: message {i} is not valid JSON ({e})") from None
        raise LogError(path, f"{topic}: messages are not valid JSON") from None
    fields = _schema_fields(topic, schema)
    if rows:
        if not all(isinstance(r, dict) for r in rows):
            raise LogError(path, f"{topic}: a message is not a JSON object")
        fields += [k for k in rows[0] if k not in fields]
    cols: dict[str, object] = {"log_time_ns": np.array(times, dtype=np.int64)}
    for f in fields:
        values = [r.get(f) for r in rows]
        sample = next((v for v in values if v is not None), None)
        if isinstance(sample, list):
            width = len(sample)
            try:
                arr = np.array([v if v is not None else [np.nan] * width for v in values], dtype=float)
            except (ValueError, TypeError):
                cols[f] = values  # ragged or non-numeric arrays: keep them as lists
                continue
            for j in range(width):
                cols[f"{f}_{j}"] = arr[:, j]
        else:
            cols[f] = values
    return pd.DataFrame(cols)
