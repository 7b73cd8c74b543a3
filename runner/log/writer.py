"""The trial log writer: one MCAP file per trial, in the record format of protocols/record.py.

Crash safety: the log is written as `<name>.mcap.part` and renamed to `<name>.mcap` only once it is
complete (outcome metadata, summary, footer, fsync), so a final name always means a whole file. A writer
killed mid-trial leaves the .part, which a streaming reader (mcap's NonSeekingReader with
log_time_order=False, stopping at EndOfFile) reads up to its last complete chunk; `flush()` bounds that
loss window. The "trial" and "protocol" metadata, the schemas and the channels are written when the log
opens, so even a .part says what it was.

Two writers with one API (docs/performance.md):
- `TrialLog` writes in the caller's thread. The dry run uses it: on the simulated clock nothing can be
  late, and the total CPU per tick is what counts.
- `ProcessTrialLog` encodes each message in the caller (orjson and one struct.pack, ~2 µs) and hands the
  bytes to a writer process through a pipe; chunking, compression, indexes and the disk are that
  process's. A loop on the wall clock uses it: closing a chunk (compression, a write) stalls the caller
  for milliseconds, a late tick at 1 kHz. Given the same calls, both write the same bytes.

Both write MCAP through `_McapFile`: messages go into the open chunk with one struct.pack each (the mcap
library's Writer builds a dataclass and makes many small writes per message, ~5 µs); every other record
(header, schemas, channels, chunks, metadata, the summary, the footer) is serialised by mcap's own
record classes. Read back by mcap's readers and by analysis.load (tests/test_log.py).

Not thread-safe: one writer per trial, called from one thread.
"""

from __future__ import annotations

import contextlib
import datetime
import hashlib
import json
import logging
import operator
import os
import select
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Self

import orjson
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import LIBRARY_IDENTIFIER, MCAP0_MAGIC

from protocols import record
from runner import __version__
from runner.durable import fsync_dir

_log = logging.getLogger(__name__)

COMPRESSIONS = ("lz4", "zstd", "none")
_U64 = 1 << 64  # MCAP times are uint64: a larger value would fail halfway through a record
_U32_MASK = 0xFFFFFFFF  # MCAP sequence numbers are uint32
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY

# A Message record (MCAP spec): opcode, record length, channel id, sequence, log time, publish time, data.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIXED = 22  # the record length without the data
_OP_MESSAGE = int(Opcode.MESSAGE)
_OP_MESSAGE_INDEX = int(Opcode.MESSAGE_INDEX)


def _orjson_default(value: Any) -> Any:
    """What orjson cannot take natively: non-contiguous numpy arrays and other array-likes."""
    tolist = getattr(value, "tolist", None)
    if tolist is None:
        raise TypeError(f"cannot log a value of type {type(value).__name__}")
    return tolist()


def _utc_now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="milliseconds")


def _checked_time(topic: str, log_time_ns: object) -> int:
    """The slow path of the time check in `write`: an int subclass or numpy integer, or an error."""
    if isinstance(log_time_ns, bool):
        raise TypeError(f"{topic}: log_time_ns must be an int of nanoseconds, got a bool")
    try:
        value = operator.index(log_time_ns)
    except TypeError:
        raise TypeError(
            f"{topic}: log_time_ns must be an int of nanoseconds, got {type(log_time_ns).__name__} "
            f"{log_time_ns!r}"
        ) from None
    if not 0 <= value < _U64:
        raise ValueError(f"{topic}: log_time_ns must be in [0, 2**64), got {value}")
    return value


def _trial_metadata(trial_meta: dict[str, object]) -> dict[str, str]:
    meta = {str(k): str(v) for k, v in trial_meta.items()}
    if "trial_id" not in meta:
        raise ValueError("trial_meta needs a 'trial_id'")
    version = meta.setdefault("log_schema_version", record.LOG_SCHEMA_VERSION)
    if version != record.LOG_SCHEMA_VERSION:
        raise ValueError(
            f"trial_meta log_schema_version {version!r} is not the version this writer writes "
            f"({record.LOG_SCHEMA_VERSION!r})"
        )
    meta.setdefault("software_version", __version__)
    return meta


def _library() -> str:
    return f"valve {__version__}; {LIBRARY_IDENTIFIER}"


# The MCAP file ------------------------------------------------------------------------------------


def _compressor(compression: str) -> tuple[str, Any]:
    """(the Chunk record's compression name, a bytes -> bytes function)."""
    if compression == "lz4":
        import lz4.frame

        return "lz4", lz4.frame.compress
    if compression == "zstd":
        import zstandard

        return "zstd", zstandard.compress
    if compression == "none":
        return "", None
    raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")


class _McapFile:
    """A chunked MCAP writer (https://mcap.dev/spec) with a fast message path.

    Laid out as mcap's Writer lays it out, with every index (chunk, message, metadata), the statistics
    and the summary offsets, except that the schemas and channels go out right after the header rather
    than inside the first chunk (allowed by the spec; a killed writer's file then names its channels
    even before its first chunk). A chunk is closed when its records pass `chunk_size` bytes, on
    `flush()` and on `finish()`.
    """

    def __init__(self, stream: IO[bytes], *, chunk_size: int, compression: str, library: str) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression, self._compress = _compressor(compression)
        self._pos = 0  # bytes written to the stream so far (its offset: tell() without the call)
        self._chunk = bytearray()
        self._index: dict[int, list[int]] = {}  # channel id -> [log time, offset in chunk, ...] of the open chunk
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0
        self._builder = RecordBuilder()
        self._write(MCAP0_MAGIC)
        Header(profile="", library=library).write(self._builder)
        self._write(self._builder.end())

    def _write(self, data: bytes | bytearray) -> None:
        self._stream.write(data)
        self._pos += len(data)

    def _write_records(self) -> None:
        self._write(self._builder.end())

    # -- what the log holds --------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        schema.write(self._builder)
        self._write_records()
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata=metadata)  # fmt: skip
        self._channels.append(channel)
        self._counts[channel.id] = 0
        channel.write(self._builder)
        self._write_records()
        return channel.id

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        """The hot path: one struct.pack and two appends to the open chunk."""
        chunk = self._chunk
        index = self._index.get(channel_id)
        if index is None:
            index = self._index[channel_id] = []
        index += (log_time, len(chunk))
        chunk += _MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time,
                                    publish_time)  # fmt: skip
        chunk += data
        if len(chunk) > self._chunk_size:
            self._close_chunk()

    def add_records(self, records: bytes | bytearray | memoryview) -> None:
        """Message records already encoded (`encode_message`), back to back: as `add_message` one by one."""
        view = memoryview(records)
        unpack = _MESSAGE_HEAD.unpack_from
        end = len(view)
        pos = 0
        while pos < end:
            op, length, channel_id, _seq, log_time, _pub = unpack(view, pos)
            if op != _OP_MESSAGE or channel_id not in self._counts:
                raise ValueError(f"not a message record on a registered channel at byte {pos} (opcode {op})")
            nxt = pos + 9 + length
            if nxt > end:
                raise ValueError(f"message record at byte {pos} runs past the end of the records")
            chunk = self._chunk
            index = self._index.get(channel_id)
            if index is None:
                index = self._index[channel_id] = []
            index += (log_time, len(chunk))
            chunk += view[pos:nxt]
            pos = nxt
            if len(chunk) > self._chunk_size:
                self._close_chunk()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._pos
        Metadata(name=name, metadata=data).write(self._builder)
        records = self._builder.end()
        self._write(records)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(records), name=name))

    # -- chunks --------------------------------------------------------------------------------------
    def _close_chunk(self) -> None:
        if not self._index:
            return  # no message since the last chunk: nothing to write
        data = bytes(self._chunk)
        index = self._index
        self._chunk = bytearray()
        self._index = {}
        start = min(min(entries[0::2]) for entries in index.values())
        end = max(max(entries[0::2]) for entries in index.values())
        n = 0
        for channel_id, entries in index.items():
            k = len(entries) // 2
            self._counts[channel_id] += k
            n += k
        if self._message_count == 0:
            self._start_time, self._end_time = start, end
        else:
            self._start_time, self._end_time = min(self._start_time, start), max(self._end_time, end)
        self._message_count += n

        compressed = self._compress(data) if self._compress is not None else data
        chunk_start = self._pos
        Chunk(compression=self._compression, data=compressed, message_start_time=start, message_end_time=end,
              uncompressed_crc=zlib.crc32(data), uncompressed_size=len(data)).write(self._builder)  # fmt: skip
        self._write_records()
        chunk_length = self._pos - chunk_start
        offsets: dict[int, int] = {}
        parts = []
        pos = self._pos
        for channel_id, entries in index.items():  # Message Index records, one per channel in the chunk
            offsets[channel_id] = pos
            part = struct.pack(f"<BQHI{len(entries)}Q", _OP_MESSAGE_INDEX, 6 + 8 * len(entries), channel_id,
                               8 * len(entries), *entries)  # fmt: skip
            parts.append(part)
            pos += len(part)
        indexes = b"".join(parts)
        self._write(indexes)
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=chunk_start,
            chunk_length=chunk_length, message_index_offsets=offsets, message_index_length=len(indexes),
            compression=self._compression, compressed_size=len(compressed), uncompressed_size=len(data),
        ))  # fmt: skip

    def flush(self) -> None:
        """Close the open chunk and flush the stream (no fsync)."""
        self._close_chunk()
        self._stream.flush()

    def close_data(self) -> None:
        """What a dying writer can still do: write out the open chunk, leaving the file without a footer."""
        self._close_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The open chunk, DataEnd, the summary (schemas, channels, statistics, indexes), the footer."""
        self._close_chunk()
        DataEnd(data_section_crc=0).write(self._builder)
        self._write_records()
        summary_start = self._pos
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, items: list[Any]) -> None:
            start = b.count
            for item in items:
                item.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=b.count - start))  # fmt: skip

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=self._message_count, schema_count=len(self._schemas), channel_count=len(self._channels),
            attachment_count=0, metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time, message_end_time=self._end_time,
            channel_message_counts={cid: n for cid, n in self._counts.items() if n},
        )])  # fmt: skip
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, [])
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + b.count
        for offset in offsets:
            offset.write(b)
        summary = b.end()
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, summary_offset_start), crc)
        self._write(summary)
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=crc).write(self._builder)  # fmt: skip
        self._write_records()
        self._write(MCAP0_MAGIC)
        self._stream.flush()


def encode_message(channel_id: int, sequence: int, log_time_ns: int, data: bytes) -> bytes:
    """One MCAP Message record (publish time = log time), as `_McapFile.add_records` takes it."""
    return _MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_FIXED + len(data), channel_id, sequence, log_time_ns,
                              log_time_ns) + data  # fmt: skip


def _topic_table() -> list[tuple[str, str, bytes]]:
    """(topic, schema name, JSON Schema) in registration order: schema and channel ids are 1, 2, ..."""
    return [(t.name, t.schema_name, orjson.dumps(t.json_schema())) for t in record.TOPICS.values()]


def _open_file(mcap: _McapFile, meta: dict[str, str], protocol_json: str, protocol_sha256: str) -> None:
    """What every trial log starts with: schemas, channels, the "trial" and "protocol" metadata."""
    for topic, schema_name, schema in _topic_table():
        schema_id = mcap.register_schema(schema_name, record.SCHEMA_ENCODING, schema)
        mcap.register_channel(topic, record.MESSAGE_ENCODING, schema_id,
                              {"log_schema_version": record.LOG_SCHEMA_VERSION})  # fmt: skip
    mcap.add_metadata(record.META_TRIAL, meta)
    mcap.add_metadata(record.META_PROTOCOL, {"json": protocol_json, "sha256": protocol_sha256})


def _channel_table() -> dict[str, list[int]]:
    """topic -> [channel id, next sequence number]: one dict lookup per message finds both."""
    return {topic: [i, 1] for i, (topic, _, _) in enumerate(_topic_table(), start=1)}  # sequence 0 = "not set"


def _check_args(
    path: Path, trial_meta: dict[str, object], protocol_json: str, protocol_sha256: str, compression: str,
    chunk_size: int,
) -> dict[str, str]:  # fmt: skip
    if path.suffix != ".mcap":
        raise ValueError(f"{path}: a trial log's name must end with .mcap")
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression must be one of {', '.join(COMPRESSIONS)}, got {compression!r}")
    if chunk_size <= 0:
        raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size}")
    if hashlib.sha256(protocol_json.encode("utf-8")).hexdigest() != protocol_sha256:
        raise ValueError("protocol_sha256 is not the SHA-256 of protocol_json")
    meta = _trial_metadata(trial_meta)
    if path.exists():
        raise FileExistsError(f"{path}: a finished log is already there; not overwriting it")
    return meta


def _outcome_meta(outcome: dict[str, object]) -> dict[str, str]:
    meta = {str(k): str(v) for k, v in outcome.items()}
    if "status" not in meta:
        raise ValueError("outcome needs a 'status'")
    return meta


# The in-process writer ----------------------------------------------------------------------------


class _TrialLogBase:
    """What the in-process and the writer-process logs share: the closed-log and unknown-topic errors."""

    path: Path
    _result: Path | None
    _channels: dict
    # Called with every message's topic, log time and encoded bytes (the log's own), in the caller's
    # thread, after the message is in the log: the live view's tee (runner.live.feed). It must not block.
    tap: Callable[[str, int, bytes], None] | None = None

    def _no_channel(self, topic: str) -> Exception:
        if self._result is not None:
            return RuntimeError(f"{self.path}: the log is closed; cannot write to {topic}")
        return ValueError(f"unknown topic {topic!r}; the record format has {', '.join(self._channels)}")

    def _check_open(self) -> None:
        if self._result is not None:
            raise RuntimeError(f"{self.path}: the log is closed")

    def write(self, topic: str, log_time_ns: int, msg: dict[str, Any]) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def event(self, log_time_ns: int, t_s: float, kind: str, phase: str, text: str) -> None:
        """A message on /events (kinds: record.EVENT_*)."""
        self.write(record.EVENTS, log_time_ns, {"t_s": t_s, "kind": kind, "phase": phase, "text": text})

    def abort(self, reason: str) -> Path:  # pragma: no cover - abstract
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        # Leaving without finish() keeps the data as a failed trial, whatever the reason.
        if self._result is not None:
            return
        if exc_type is None:
            self.abort("the log was closed without finish()")
        else:
            self.abort(f"{exc_type.__name__}: {exc}")


class TrialLog(_TrialLogBase):
    """Context manager writing one trial's MCAP log; leaving it on an exception calls `abort`."""

    def __init__(
        self,
        path: Path,
        *,
        trial_meta: dict[str, object],
        protocol_json: str,
        protocol_sha256: str,
        compression: str = "lz4",
        chunk_size: int = 1 << 20,
    ) -> None:
        path = Path(path)
        meta = _check_args(path, trial_meta, protocol_json, protocol_sha256, compression, chunk_size)
        self.path = path
        self.part_path = path.with_name(path.name + ".part")
        self._result: Path | None = None  # set once closed: the final path, or the .part if finishing failed
        # "x": a stale .part is a crashed attempt's data; the caller decides what to do with it.
        self._file = open(self.part_path, "xb")  # noqa: SIM115 (closed in _close)
        try:
            self._mcap = _McapFile(self._file, chunk_size=chunk_size, compression=compression, library=_library())
            _open_file(self._mcap, meta, protocol_json, protocol_sha256)
            self._channels = _channel_table()
            self._file.flush()
        except BaseException:
            self._file.close()
            self.part_path.unlink(missing_ok=True)  # nothing of the trial in it yet
            raise

    # Writing ---------------------------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, msg: dict[str, Any]) -> None:
        """One message at log_time_ns (wall-clock int ns), checked before the writer is touched."""
        if type(log_time_ns) is not int or not 0 <= log_time_ns < _U64:
            log_time_ns = _checked_time(topic, log_time_ns)
        try:
            channel = self._channels[topic]
        except KeyError:
            raise self._no_channel(topic) from None
        data = orjson.dumps(msg, default=_orjson_default, option=_ORJSON_OPTIONS)
        sequence = channel[1]
        channel[1] = (sequence + 1) & _U32_MASK
        self._mcap.add_message(channel[0], log_time_ns, data, log_time_ns, sequence)
        if self.tap is not None:
            self.tap(topic, log_time_ns, data)

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS: a crash after this loses nothing written before it."""
        self._check_open()
        self._mcap.flush()

    # Closing ---------------------------------------------------------------------------------------

    def finish(self, outcome: dict[str, object]) -> Path:
        """Write the "outcome" metadata (it needs a "status"), the summary and footer; fsync; rename."""
        self._check_open()
        return self._close(_outcome_meta(outcome))

    def abort(self, reason: str) -> Path:
        """Finish with status "failed", keeping the data. Safe to call on any path, any number of times.

        Returns the final path, or the .part if even finishing failed (e.g. a full disk): the original
        error matters more than this one, so this one is logged, not raised."""
        if self._result is not None:
            return self._result
        try:
            return self._close({"status": "failed", "reason": reason})
        except Exception:
            _log.exception("could not finish %s; its data so far stays in %s", self.path, self.part_path)
            self._result = self.part_path
            return self.part_path

    def _close(self, meta: dict[str, str]) -> Path:
        self._result = self.part_path  # from here on no more writes, whatever happens
        meta.setdefault("ticks", str(self._channels[record.LOOP_TIMING][1] - 1))
        self._channels = {}  # a late write() now fails instead of vanishing into a finished writer
        meta.setdefault("finished_utc", _utc_now())
        try:
            self._mcap.add_metadata(record.META_OUTCOME, meta)
            self._mcap.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        os.replace(self.part_path, self.path)
        fsync_dir(self.path.parent)
        self._result = self.path
        return self.path



# The writer process -------------------------------------------------------------------------------
#
# Parent → child, on the child's stdin: frames of a 1-byte kind and a 4-byte length, then the payload.
#   O open (JSON: path, meta, protocol, compression, chunk size)   R message records (encode_message)
#   F flush                                                         E end (JSON: the outcome metadata)
# Child → parent, on the child's stdout: one JSON line after O ({"ok": true} or the error) and one after E
# ({"ok": true, "path": final path} or the error). At EOF without E (the parent died) the child writes
# out its open chunk and leaves the .part without a footer, as a killed in-process writer would (but
# with everything the parent had handed over).

_FRAME = struct.Struct("<BI")
_OPEN, _RECORDS, _FLUSH, _END = b"O", b"R", b"F", b"E"
_SEND_BYTES = 1 << 16  # records are sent when this many are pending, and on flush/finish
_PIPE_BYTES = 1 << 20  # asked of the kernel (F_SETPIPE_SZ) so the writer may lag ~0.5 s at 1 kHz
_F_SETPIPE_SZ = 1031  # Linux
WRITER_START_TIMEOUT_S = 30.0
WRITER_FINISH_TIMEOUT_S = 120.0


class WriterProcessError(RuntimeError):
    """The log's writer process failed, died, or did not answer (the message says which)."""


def _raise_reply(reply: dict[str, Any], path: Path) -> None:
    kind, text = reply.get("type"), reply.get("error", "unknown error")
    if kind == "FileExistsError":
        raise FileExistsError(text)
    if kind == "ValueError":
        raise ValueError(text)
    raise WriterProcessError(f"{path}: the writer process failed: {kind}: {text}")


class ProcessTrialLog(_TrialLogBase):
    """`TrialLog`'s API, with the MCAP writing done by a writer process fed encoded bytes.

    The caller's per-message cost is orjson and one struct.pack; every `_SEND_BYTES` of records (and
    every flush) is one write to a pipe. `flush()` does not wait for the writer: what is in the pipe is
    the OS's, and the writer writes it even if this process dies next. `finish()` and `abort()` wait for
    the file to be complete, fsynced and renamed. The writer ignores SIGINT and runs in its own session:
    an operator's Ctrl-C reaches the trial, which then closes the log properly.
    """

    def __init__(
        self,
        path: Path,
        *,
        trial_meta: dict[str, object],
        protocol_json: str,
        protocol_sha256: str,
        compression: str = "lz4",
        chunk_size: int = 1 << 20,
        start_timeout_s: float = WRITER_START_TIMEOUT_S,
    ) -> None:
        path = Path(path)
        meta = _check_args(path, trial_meta, protocol_json, protocol_sha256, compression, chunk_size)
        self.path = path
        self.part_path = path.with_name(path.name + ".part")
        self._result: Path | None = None
        self._channels = _channel_table()
        self._pending = bytearray()
        self.bytes_sent = 0
        self.send_s = 0.0  # time spent in the pipe writes (a full pipe blocks: the writer is behind)
        root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", "from runner.log.writer import _writer_main; _writer_main()"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env, cwd=root, start_new_session=True,
        )  # fmt: skip
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._out = self._proc.stdin.fileno()
        self._in = self._proc.stdout
        with contextlib.suppress(OSError, AttributeError):  # a bigger pipe: Linux only, best effort
            import fcntl

            fcntl.fcntl(self._out, _F_SETPIPE_SZ, _PIPE_BYTES)
        try:
            self._frame(_OPEN, json.dumps({
                "path": str(path), "meta": meta, "protocol_json": protocol_json, "protocol_sha256": protocol_sha256,
                "compression": compression, "chunk_size": chunk_size,
            }).encode())  # fmt: skip
            reply = self._reply(start_timeout_s, "open the log")
        except BaseException:
            self._kill()
            raise
        if not reply.get("ok"):
            self._kill()
            _raise_reply(reply, path)

    # Writing ---------------------------------------------------------------------------------------

    def write(self, topic: str, log_time_ns: int, msg: dict[str, Any]) -> None:
        """One message at log_time_ns (wall-clock int ns), checked and encoded here, written by the writer."""
        if type(log_time_ns) is not int or not 0 <= log_time_ns < _U64:
            log_time_ns = _checked_time(topic, log_time_ns)
        try:
            channel = self._channels[topic]
        except KeyError:
            raise self._no_channel(topic) from None
        data = orjson.dumps(msg, default=_orjson_default, option=_ORJSON_OPTIONS)
        sequence = channel[1]
        channel[1] = (sequence + 1) & _U32_MASK
        pending = self._pending
        pending += _MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_FIXED + len(data), channel[0], sequence, log_time_ns,
                                      log_time_ns)  # fmt: skip
        pending += data
        if len(pending) >= _SEND_BYTES:
            self._send_pending()
        if self.tap is not None:
            self.tap(topic, log_time_ns, data)

    def flush(self) -> None:
        """Hand everything written so far to the writer and ask it to close its chunk (it does not wait)."""
        self._check_open()
        self._send_pending()
        self._frame(_FLUSH, b"")

    def _send_pending(self) -> None:
        if self._pending:
            self._frame(_RECORDS, self._pending)
            self._pending = bytearray()

    def _frame(self, kind: bytes, payload: bytes | bytearray) -> None:
        t0 = time.perf_counter()
        data = memoryview(_FRAME.pack(kind[0], len(payload)) + payload)
        try:
            while data:
                data = data[os.write(self._out, data):]
        except OSError as exc:  # BrokenPipeError: the writer is gone
            raise WriterProcessError(f"{self.path}: the writer process is gone ({exc}); "
                                     f"its data so far is in {self.part_path}") from None  # fmt: skip
        self.bytes_sent += len(payload)
        self.send_s += time.perf_counter() - t0

    def _reply(self, timeout_s: float, what: str) -> dict[str, Any]:
        ready, _, _ = select.select([self._in], [], [], timeout_s)
        line = self._in.readline() if ready else b""
        if not line:
            code = self._proc.poll()
            state = f"exited with code {code}" if code is not None else f"did not answer in {timeout_s:g} s"
            raise WriterProcessError(f"{self.path}: the writer process {state} (asked to {what})")
        return json.loads(line)

    # Closing ---------------------------------------------------------------------------------------

    def finish(self, outcome: dict[str, object]) -> Path:
        """Write the "outcome" metadata (it needs a "status"), the summary and footer; fsync; rename; wait."""
        self._check_open()
        return self._close(_outcome_meta(outcome))

    def abort(self, reason: str) -> Path:
        """Finish with status "failed", keeping the data; never raises (see TrialLog.abort)."""
        if self._result is not None:
            return self._result
        try:
            return self._close({"status": "failed", "reason": reason})
        except Exception:
            _log.exception("could not finish %s; its data so far stays in %s", self.path, self.part_path)
            self._result = self.part_path
            self._kill()
            return self.part_path

    def _close(self, meta: dict[str, str]) -> Path:
        self._result = self.part_path
        meta.setdefault("ticks", str(self._channels[record.LOOP_TIMING][1] - 1))
        self._channels = {}
        meta.setdefault("finished_utc", _utc_now())
        self._send_pending()
        self._frame(_END, json.dumps(meta).encode())
        reply = self._reply(WRITER_FINISH_TIMEOUT_S, "finish the log")
        self._proc.stdin.close()  # type: ignore[union-attr]
        self._proc.wait(WRITER_FINISH_TIMEOUT_S)
        self._in.close()
        if not reply.get("ok"):
            _raise_reply(reply, self.path)
        self._result = Path(reply["path"])
        return self._result

    def _kill(self) -> None:
        with contextlib.suppress(Exception):
            self._proc.stdin.close()  # type: ignore[union-attr]  # EOF: the writer writes out what it has
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        with contextlib.suppress(Exception):
            self._in.close()



def open_trial_log(path: Path, *, writer: str = "inline", **kwargs: Any) -> TrialLog | ProcessTrialLog:
    """A trial log: `writer="inline"` (TrialLog, in this thread) or `"process"` (ProcessTrialLog)."""
    if writer == "inline":
        return TrialLog(path, **kwargs)
    if writer == "process":
        return ProcessTrialLog(path, **kwargs)
    raise ValueError(f"writer must be 'inline' or 'process', got {writer!r}")


def _read_exact(stream: IO[bytes], n: int) -> bytes | None:
    data = stream.read(n)
    return data if len(data) == n else None


def _writer_main() -> None:
    """The writer process (ProcessTrialLog): frames from stdin, replies on stdout."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the trial handles Ctrl-C and then closes the log
    inp, out = sys.stdin.buffer, sys.stdout.buffer

    def reply(**fields: Any) -> None:
        out.write(json.dumps(fields).encode() + b"\n")
        out.flush()

    def error(exc: BaseException) -> None:
        reply(ok=False, type=type(exc).__name__, error=str(exc))

    head = _read_exact(inp, _FRAME.size)
    if head is None:
        return
    kind, n = _FRAME.unpack(head)
    args = json.loads(_read_exact(inp, n) or b"{}")
    path = Path(args["path"])
    part = path.with_name(path.name + ".part")
    try:
        if path.exists():
            raise FileExistsError(f"{path}: a finished log is already there; not overwriting it")
        f = open(part, "xb")  # noqa: SIM115
    except Exception as exc:
        error(exc)
        return
    try:
        mcap = _McapFile(f, chunk_size=args["chunk_size"], compression=args["compression"], library=_library())
        _open_file(mcap, args["meta"], args["protocol_json"], args["protocol_sha256"])
        f.flush()
    except Exception as exc:
        f.close()
        part.unlink(missing_ok=True)
        error(exc)
        return
    reply(ok=True)
    try:
        while True:
            head = _read_exact(inp, _FRAME.size)
            if head is None:  # the parent is gone without finishing: keep what it handed over
                mcap.close_data()
                return
            kind, n = _FRAME.unpack(head)
            payload = _read_exact(inp, n) if n else b""
            if payload is None:
                mcap.close_data()
                return
            if kind == _RECORDS[0]:
                mcap.add_records(payload)
            elif kind == _FLUSH[0]:
                mcap.flush()
            elif kind == _END[0]:
                break
            else:
                raise ValueError(f"unknown frame kind {kind}")
        mcap.add_metadata(record.META_OUTCOME, json.loads(payload))
        mcap.finish()
        f.flush()
        os.fsync(f.fileno())
        f.close()
        os.replace(part, path)
        fsync_dir(path.parent)
    except Exception as exc:
        error(exc)
        return
    finally:
        f.close()  # a no-op once closed
    reply(ok=True, path=str(path))
