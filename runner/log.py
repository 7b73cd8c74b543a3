"""The trial log writer: one MCAP file per trial, in the record format of protocols/record.py.

Crash safety: the log is written as `<name>.mcap.part` and renamed to `<name>.mcap` only once it is
complete (outcome metadata, summary, footer, fsync), so a final name always means a whole file. A writer
killed mid-trial leaves the .part, which a streaming reader (mcap's NonSeekingReader with
log_time_order=False, stopping at EndOfFile) reads up to its last complete chunk; `flush()` bounds that
loss window. The "trial" and "protocol" metadata are written when the log opens, so even a .part says
what it was.

Not thread-safe: one writer per trial, called from one thread.
"""

from __future__ import annotations

import datetime
import hashlib
import logging
import operator
import os
from pathlib import Path
from types import TracebackType
from typing import Any

import orjson
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

from protocols import record
from runner import __version__

_log = logging.getLogger(__name__)

_COMPRESSION = {"lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD, "none": CompressionType.NONE}
_U64 = 1 << 64  # MCAP times are uint64: a larger value would fail halfway through a record
_U32_MASK = 0xFFFFFFFF  # MCAP sequence numbers are uint32
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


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


def _fsync_dir(directory: Path) -> None:
    """Make a rename durable (POSIX; elsewhere a directory cannot be opened for fsync)."""
    if os.name != "posix":
        return
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class TrialLog:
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
        if path.suffix != ".mcap":
            raise ValueError(f"{path}: a trial log's name must end with .mcap")
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be one of {', '.join(_COMPRESSION)}, got {compression!r}")
        if chunk_size <= 0:
            raise ValueError(f"chunk_size must be > 0 bytes, got {chunk_size}")
        if hashlib.sha256(protocol_json.encode("utf-8")).hexdigest() != protocol_sha256:
            raise ValueError("protocol_sha256 is not the SHA-256 of protocol_json")
        meta = _trial_metadata(trial_meta)
        if path.exists():
            raise FileExistsError(f"{path}: a finished log is already there; not overwriting it")

        self.path = path
        self.part_path = path.with_name(path.name + ".part")
        self._result: Path | None = None  # set once closed: the final path, or the .part if finishing failed
        # "x": a stale .part is a crashed attempt's data; the caller decides what to do with it.
        self._file = open(self.part_path, "xb")  # noqa: SIM115 (closed in _close)
        try:
            self._writer = Writer(self._file, chunk_size=chunk_size, compression=_COMPRESSION[compression])
            self._writer.start(profile="", library=f"valve {__version__}; {LIBRARY_IDENTIFIER}")
            self._channels = self._register_topics()
            self._writer.add_metadata(record.META_TRIAL, meta)
            protocol_meta = {"json": protocol_json, "sha256": protocol_sha256}
            self._writer.add_metadata(record.META_PROTOCOL, protocol_meta)
            self._file.flush()
        except BaseException:
            self._file.close()
            self.part_path.unlink(missing_ok=True)  # nothing of the trial in it yet
            raise

    def _register_topics(self) -> dict[str, list[int]]:
        """topic -> [channel id, next sequence number]: one dict lookup per message finds both."""
        channels: dict[str, list[int]] = {}
        for topic in record.TOPICS.values():
            schema_id = self._writer.register_schema(
                topic.schema_name, record.SCHEMA_ENCODING, orjson.dumps(topic.json_schema())
            )
            channel_id = self._writer.register_channel(
                topic.name,
                record.MESSAGE_ENCODING,
                schema_id,
                {"log_schema_version": record.LOG_SCHEMA_VERSION},
            )
            channels[topic.name] = [channel_id, 1]  # sequence 0 means "not set" in MCAP
        return channels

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
        self._writer.add_message(channel[0], log_time_ns, data, log_time_ns, sequence)

    def event(self, log_time_ns: int, t_s: float, kind: str, phase: str, text: str) -> None:
        """A message on /events (kinds: record.EVENT_*)."""
        self.write(record.EVENTS, log_time_ns, {"t_s": t_s, "kind": kind, "phase": phase, "text": text})

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS: a crash after this loses nothing written before it."""
        self._check_open()
        self._writer.flush()

    def _no_channel(self, topic: str) -> Exception:
        if self._result is not None:
            return RuntimeError(f"{self.path}: the log is closed; cannot write to {topic}")
        return ValueError(f"unknown topic {topic!r}; the record format has {', '.join(self._channels)}")

    def _check_open(self) -> None:
        if self._result is not None:
            raise RuntimeError(f"{self.path}: the log is closed")

    # Closing ---------------------------------------------------------------------------------------

    def finish(self, outcome: dict[str, object]) -> Path:
        """Write the "outcome" metadata (it needs a "status"), the summary and footer; fsync; rename."""
        self._check_open()
        meta = {str(k): str(v) for k, v in outcome.items()}
        if "status" not in meta:
            raise ValueError("outcome needs a 'status'")
        return self._close(meta)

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
            self._writer.add_metadata(record.META_OUTCOME, meta)
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        os.replace(self.part_path, self.path)
        _fsync_dir(self.path.parent)
        self._result = self.path
        return self.path

    def __enter__(self) -> TrialLog:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._result is not None:
            return
        if exc_type is None:
            self.abort("the log was closed without finish()")
        else:
            self.abort(f"{exc_type.__name__}: {exc}")
