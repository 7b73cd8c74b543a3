"""Salvage a killed writer's `*.mcap.part`, or a damaged log, into a readable MCAP.

The trial log is written in chunks (closed every FLUSH_EVERY_S and before prompts), and its "trial" and
"protocol" metadata go out when it opens. A process killed mid-trial leaves the header, those records and
every complete chunk, then perhaps a torn one. `recover` streams the records in file order and stops at the
first one that does not read whole (a torn chunk, a record cut short, a chunk whose CRC does not match):
everything before it is re-written, with its original channels, times and sequence numbers, into a new
file, with an "outcome" record saying where it came from. A log whose data section is whole but whose
summary or footer is cut short or damaged (analysis.load.tail_problem) is written again whole, its own outcome
kept. The source is never modified or removed; a failed write (a full disk) leaves nothing behind.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from protocols import record
from runner import __version__
from runner.durable import write_atomic
from runner.lab.journal import utc_now


class RecoverError(RuntimeError):
    """The file cannot be salvaged (the message names it and says why)."""


@dataclass
class Recovery:
    source: Path
    output: Path
    messages: Counter = field(default_factory=Counter)  # topic -> messages salvaged
    metadata: list[str] = field(default_factory=list)  # metadata record names, in order
    stopped_at: str = ""  # why reading stopped, or what was wrong with a whole log's end ("" when complete)
    complete: bool = False  # the source was a whole MCAP, footer and summary checked: nothing was missing
    data_lost: bool = True  # records were lost (False: only the summary or footer needed writing again)
    trial_id: str = ""

    @property
    def total(self) -> int:
        return sum(self.messages.values())


def default_output(path: Path) -> Path:
    """X.mcap.part → X.recovered.mcap (beside it: the session directory keeps everything)."""
    name = path.name
    for suffix in (".mcap.part", ".mcap"):
        if name.endswith(suffix):
            return path.with_name(name[: -len(suffix)] + ".recovered.mcap")
    return path.with_name(name + ".recovered.mcap")


def _tail_problem(path: Path) -> str:
    from analysis.load import tail_problem  # here: the analysis package (pandas, matplotlib) loads slowly

    return tail_problem(path.read_bytes())


def _read_salvageable(path: Path) -> tuple[list[object], str, bool]:
    """Records up to the first unreadable one (chunks opened whole or not at all); why reading stopped;
    whether the data section was read whole (DataEnd)."""
    out: list[object] = []
    data_end = False
    with open(path, "rb") as f:
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        records = iter(reader.records)
        while True:
            at = f.tell()  # the next record's first byte (the reader reads exactly what it parses)
            try:
                rec = next(records)
                if isinstance(rec, Chunk):
                    out.extend(breakup_chunk(rec, validate_crc=True))  # raises before adding a bad chunk
                    continue
            except StopIteration:  # the footer and the closing magic were read
                break
            except CRCValidationError as exc:  # a bit changed since it was written: the rest is not trusted
                what = "chunk" if isinstance(exc.record, Chunk) else "data section"
                crc = f"recorded 0x{exc.expected:08x}, computed 0x{exc.actual:08x}"
                return out, f"a damaged {what} at byte {at}: its CRC does not match ({crc})", data_end
            except Exception as exc:  # EndOfFile, a record cut short: the rest is lost
                why = f"{type(exc).__name__} after {f.tell()} of {path.stat().st_size} bytes"
                why += f": {exc}" if str(exc) else ""
                if data_end:  # only the summary or the footer is cut: say what is wrong with them
                    why = _tail_problem(path) or why
                return out, why, data_end
            data_end = data_end or isinstance(rec, DataEnd)
            if not isinstance(rec, Footer):
                out.append(rec)
    if not data_end:
        return out, "the file ends without a DataEnd record", False
    return out, _tail_problem(path), True


def recover(path: Path, output: Path | None = None) -> Recovery:
    path = Path(path)
    output = default_output(path) if output is None else Path(output)
    if not path.is_file():
        raise RecoverError(f"{path}: no such file")
    if output.exists():
        raise RecoverError(f"{output} already exists; not overwriting it (choose another with --out)")
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise RecoverError(f"{path}: not an MCAP file (no MCAP magic at the start)")
    records, stopped, data_whole = _read_salvageable(path)
    complete = data_whole and not stopped
    metas = [r for r in records if isinstance(r, Metadata)]
    trial = next((m.metadata for m in metas if m.name == record.META_TRIAL), None)
    if trial is None:
        raise RecoverError(f'{path}: no readable "{record.META_TRIAL}" metadata: not a trial log, or cut before it')
    _check_version(path, trial)
    rec = Recovery(path, output, stopped_at=stopped, complete=complete, data_lost=not data_whole,
                   trial_id=trial.get("trial_id", ""))  # fmt: skip
    if not complete:  # a complete file needs no salvage: nothing is written
        try:
            _write(records, rec)
        except OSError as exc:
            raise RecoverError(f"{output}: cannot write it: {exc.strerror or exc}; nothing was written "
                               f"({path} is as it was)") from None  # fmt: skip
    return rec


def _check_version(path: Path, trial: dict[str, str]) -> None:
    version = trial.get("log_schema_version", "")
    majors = getattr(record, "SUPPORTED_LOG_SCHEMA_MAJORS", (record.LOG_SCHEMA_VERSION.split(".")[0],))
    if version.split(".")[0] not in majors:
        raise RecoverError(
            f"{path}: log schema version {version or '(none)'} is not one this release reads "
            f"({', '.join(m + '.x' for m in majors)}); recover it with a matching valve release"
        )


def _write(records: list[object], rec: Recovery) -> None:
    """Into OUTPUT whole or not at all (runner.durable.write_atomic: a full disk fails in a write or in the
    close's flush, and the temporary file goes)."""
    write_atomic(rec.output, lambda f: _write_records(f, records, rec))


def _write_records(f: BinaryIO, records: list[object], rec: Recovery) -> None:
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    topics: dict[int, str] = {}
    outcome_seen = False
    w = Writer(f, compression=CompressionType.LZ4)
    w.start(profile="", library=f"valve {__version__} recover")
    for r in records:
        if isinstance(r, Schema) and r.id not in schemas:
            schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
        elif isinstance(r, Channel) and r.id not in channels:
            channels[r.id] = w.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, 0), r.metadata)
            topics[r.id] = r.topic
        elif isinstance(r, Message) and r.channel_id in channels:
            w.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
            rec.messages[topics[r.channel_id]] += 1
        elif isinstance(r, Metadata):
            w.add_metadata(r.name, r.metadata)
            rec.metadata.append(r.name)
            outcome_seen = outcome_seen or r.name == record.META_OUTCOME
        elif isinstance(r, DataEnd):
            break
    if not outcome_seen:  # the trial's end was not read (its writer died, or a damaged chunk stopped reading)
        w.add_metadata(record.META_OUTCOME, {
            "status": "failed",
            "reason": f"recovered from {rec.source.name}: reading stopped at {rec.stopped_at}",
            "recovered_from": rec.source.name,
            "recovered_utc": utc_now(),
            "recovered_messages": str(rec.total),
        })  # fmt: skip
        rec.metadata.append(record.META_OUTCOME)
    w.finish()
