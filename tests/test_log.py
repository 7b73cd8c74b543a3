"""The MCAP trial log writer: what a finished log holds, bad times, a killed writer and the exception path."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import lz4.frame
import numpy as np
import pytest
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import NonSeekingReader, make_reader

from protocols import record
from runner.log.writer import ProcessTrialLog, TrialLog, open_trial_log

PROTOCOL_JSON = '{"name":"test","seed":0}'
PROTOCOL_SHA = hashlib.sha256(PROTOCOL_JSON.encode()).hexdigest()
TRIAL_META = {"trial_id": "A_case01_r0", "case": "case01", "n1_0": 0.0524, "repetition": 0, "driver": "sim"}
T0_NS = 1_700_000_000_000_000_000
TICK_NS = 10_000_000


def _open(path: Path, **kw: Any) -> TrialLog:
    return TrialLog(
        path, trial_meta=TRIAL_META, protocol_json=PROTOCOL_JSON, protocol_sha256=PROTOCOL_SHA, **kw
    )


def _value(field: str, schema: dict[str, Any], i: int) -> Any:
    """A value of the field's JSON Schema type; numpy where the runner has numpy."""
    kind = schema["type"]
    if field == "t_s":
        return i * 0.01
    if kind == "number":
        return np.float64(0.5 - i * 1e-4) if i % 2 else 0.25 + i * 1e-3
    if kind == "integer":
        return i
    if kind == "string":
        return "position"
    if kind == "boolean":
        return i % 3 == 0
    assert kind == "array", kind
    values = np.arange(2 * schema["minItems"], dtype=float) * 0.1 + i
    return values[::2]  # a non-contiguous view, which orjson does not take natively


def _tick(i: int) -> list[tuple[str, dict[str, Any]]]:
    """One control tick's messages on every topic but /events, built from the record format itself."""
    return [
        (name, {field: _value(field, schema, i) for field, schema in topic.fields.items()})
        for name, topic in record.TOPICS.items()
        if name != record.EVENTS
    ]


def _plain(msg: dict[str, Any]) -> dict[str, Any]:
    """The message as JSON gives it back: arrays as lists, numpy scalars as floats."""
    return {k: v.tolist() if isinstance(v, np.ndarray | np.generic) else v for k, v in msg.items()}


def _write_ticks(log: TrialLog, ticks: range) -> list[tuple[str, int, dict[str, Any]]]:
    """Write the ticks; return what a reader should decode (arrays as lists)."""
    written = []
    for i in ticks:
        for topic, msg in _tick(i):
            log.write(topic, T0_NS + i * TICK_NS, msg)
            written.append((topic, T0_NS + i * TICK_NS, _plain(msg)))
    return written


def _messages(reader: Any) -> list[tuple[str, int, dict[str, Any]]]:
    return [
        (c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages(log_time_order=False)
    ]


def _stream_messages(path: Path) -> list[tuple[str, int, dict[str, Any]]]:
    """What a streaming reader gets out of a possibly unfinished file: every complete chunk."""
    out: list[tuple[str, int, dict[str, Any]]] = []
    with path.open("rb") as f:
        try:
            for _, channel, message in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((channel.topic, message.log_time, json.loads(message.data)))
        except EndOfFile:
            pass  # the unfinished tail
    return out


def _metadata(path: Path) -> dict[str, dict[str, str]]:
    with path.open("rb") as f:
        return {m.name: dict(m.metadata) for m in make_reader(f).iter_metadata()}


# A finished log ------------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", ["lz4", "zstd", "none"])
def test_finished_log_round_trips(tmp_path: Path, compression: str) -> None:
    path = tmp_path / "trial.mcap"
    with _open(path, compression=compression, chunk_size=4096) as log:
        written = _write_ticks(log, range(40))
        log.event(T0_NS + 40 * TICK_NS, 0.4, record.EVENT_PHASE, "correct", "done")
        written.append(
            (
                record.EVENTS,
                T0_NS + 40 * TICK_NS,
                {"t_s": 0.4, "kind": "phase", "phase": "correct", "text": "done"},
            )
        )
        final = log.finish(
            {"status": "completed", "reason": "", "ticks": 40, "duration_s": 0.4, "overruns": 0}
        )

    assert final == path and path.exists()
    assert not (tmp_path / "trial.mcap.part").exists()
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        assert summary.statistics.message_count == len(written)
        assert summary.statistics.chunk_count > 1
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(record.TOPICS)
        for name, channel in topics.items():
            assert channel.message_encoding == record.MESSAGE_ENCODING
            schema = summary.schemas[channel.schema_id]
            assert schema.encoding == record.SCHEMA_ENCODING
            assert schema.name == record.TOPICS[name].schema_name
            assert json.loads(schema.data) == record.TOPICS[name].json_schema()
        got = _messages(reader)
    assert got == written
    assert all(type(t) is int for _, t, _ in got)


def test_metadata_records(tmp_path: Path) -> None:
    with _open(tmp_path / "t.mcap") as log:
        final = log.finish({"status": "completed", "ticks": 3})
    meta = _metadata(final)
    assert meta[record.META_TRIAL]["trial_id"] == "A_case01_r0"
    assert meta[record.META_TRIAL]["n1_0"] == "0.0524"
    assert meta[record.META_TRIAL]["repetition"] == "0"
    assert meta[record.META_TRIAL]["log_schema_version"] == record.LOG_SCHEMA_VERSION
    assert meta[record.META_PROTOCOL] == {"json": PROTOCOL_JSON, "sha256": PROTOCOL_SHA}
    assert meta[record.META_OUTCOME]["status"] == "completed"
    assert meta[record.META_OUTCOME]["ticks"] == "3"
    assert "finished_utc" in meta[record.META_OUTCOME]


def test_sequences_count_per_channel(tmp_path: Path) -> None:
    with _open(tmp_path / "t.mcap") as log:
        _write_ticks(log, range(5))
        log.event(T0_NS, 0.0, record.EVENT_MESSAGE, "", "hello")
        final = log.finish({"status": "completed"})
    sequences: dict[str, list[int]] = {}
    with final.open("rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=False):
            sequences.setdefault(channel.topic, []).append(message.sequence)
    assert sequences.pop(record.EVENTS) == [1]
    assert all(seq == [1, 2, 3, 4, 5] for seq in sequences.values())


# Bad input -----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("log_time", "error"),
    [
        (1.5e18, TypeError),
        (T0_NS * 1.0, TypeError),
        (True, TypeError),
        ("1", TypeError),
        (-1, ValueError),
        (1 << 64, ValueError),
    ],
)
def test_bad_log_time_raises_and_the_file_still_finishes(
    tmp_path: Path, log_time: object, error: type
) -> None:
    with _open(tmp_path / "t.mcap", chunk_size=1) as log:
        written = _write_ticks(log, range(2))
        with pytest.raises(error, match=record.FT_WRENCH):
            log.write(record.FT_WRENCH, log_time, {"t_s": 0.0})  # type: ignore[arg-type]
        written += _write_ticks(log, range(2, 3))
        final = log.finish({"status": "completed"})
    with final.open("rb") as f:
        assert _messages(make_reader(f)) == written


def test_numpy_integer_log_time_is_accepted(tmp_path: Path) -> None:
    with _open(tmp_path / "t.mcap") as log:
        log.write(record.LOOP_TIMING, np.int64(T0_NS), {"t_s": 0.0})  # type: ignore[arg-type]
        final = log.finish({"status": "completed"})
    with final.open("rb") as f:
        assert [t for _, t, _ in _messages(make_reader(f))] == [T0_NS]


def test_unknown_topic_and_unserialisable_message(tmp_path: Path) -> None:
    with _open(tmp_path / "t.mcap") as log:
        with pytest.raises(ValueError, match="/no/such/topic"):
            log.write("/no/such/topic", T0_NS, {})
        with pytest.raises(TypeError):
            log.write(record.EVENTS, T0_NS, {"t_s": object()})
        final = log.finish({"status": "completed"})
    with final.open("rb") as f:
        assert _messages(make_reader(f)) == []


def test_constructor_checks(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"\.mcap"):
        _open(tmp_path / "t.bag")
    with pytest.raises(ValueError, match="compression"):
        _open(tmp_path / "t.mcap", compression="gzip")
    with pytest.raises(ValueError, match="SHA-256"):
        TrialLog(tmp_path / "t.mcap", trial_meta=TRIAL_META, protocol_json="{}", protocol_sha256=PROTOCOL_SHA)
    assert not list(tmp_path.iterdir())
    (tmp_path / "done.mcap").write_bytes(b"")
    with pytest.raises(FileExistsError):
        _open(tmp_path / "done.mcap")


def test_closed_log_refuses_writes(tmp_path: Path) -> None:
    log = _open(tmp_path / "t.mcap")
    final = log.finish({"status": "completed"})
    with pytest.raises(RuntimeError, match="closed"):
        log.write(record.EVENTS, T0_NS, {})
    with pytest.raises(RuntimeError, match="closed"):
        log.finish({"status": "completed"})
    assert log.abort("late") == final  # a no-op once finished
    assert _metadata(final)[record.META_OUTCOME]["status"] == "completed"
    with pytest.raises(ValueError, match="status"):
        _open(tmp_path / "u.mcap").finish({"reason": "no status"})


# Crashes and exceptions ----------------------------------------------------------------------------


def test_killed_writer_leaves_a_readable_part(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    log = _open(path, chunk_size=1 << 20)
    flushed = _write_ticks(log, range(10))
    log.flush()
    flushed += _write_ticks(log, range(10, 20))
    log.flush()
    _write_ticks(log, range(20, 25))  # still in the open chunk, in memory: lost
    log._file.close()  # what a kill leaves: no footer, no rename

    part = tmp_path / "t.mcap.part"
    assert part.exists() and not path.exists()
    assert _stream_messages(part) == flushed
    meta: dict[str, dict[str, str]] = {}
    with part.open("rb") as f, contextlib.suppress(EndOfFile):
        for m in NonSeekingReader(f).iter_metadata():
            meta[m.name] = dict(m.metadata)
    assert meta[record.META_TRIAL]["trial_id"] == "A_case01_r0"
    with part.open("rb") as f, pytest.raises(McapError):
        list(make_reader(f).iter_messages())  # the seeking reader needs the footer


KILLED_WRITER = """
import os, sys
from pathlib import Path
from tests.test_log import _open, _write_ticks
log = _open(Path(sys.argv[1]))
_write_ticks(log, range(30))
log.flush()
_write_ticks(log, range(30, 35))
os._exit(0)  # no finally, no atexit, no buffers flushed
"""


def test_writer_killed_by_os_exit(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", KILLED_WRITER, str(path)], check=True, cwd=root, timeout=60)
    part = tmp_path / "t.mcap.part"
    assert part.exists() and not path.exists()
    got = _stream_messages(part)
    per_tick = len(record.TOPICS) - 1
    assert len(got) == 30 * per_tick
    last_topic, last_msg = _tick(29)[-1]
    assert got[-1] == (last_topic, T0_NS + 29 * TICK_NS, _plain(last_msg))


def test_exception_in_context_aborts_and_keeps_data(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with pytest.raises(RuntimeError, match="boom"), _open(path) as log:
        written = _write_ticks(log, range(3))
        raise RuntimeError("boom")
    assert path.exists() and not (tmp_path / "t.mcap.part").exists()
    outcome = _metadata(path)[record.META_OUTCOME]
    assert outcome["status"] == "failed"
    assert "RuntimeError: boom" in outcome["reason"]
    assert outcome["ticks"] == "3"
    with path.open("rb") as f:
        assert _messages(make_reader(f)) == written


def test_leaving_the_context_without_finish_is_a_failure(tmp_path: Path) -> None:
    with _open(tmp_path / "t.mcap"):
        pass
    assert _metadata(tmp_path / "t.mcap")[record.META_OUTCOME]["status"] == "failed"


def test_abort_returns_the_final_path(tmp_path: Path) -> None:
    log = _open(tmp_path / "t.mcap")
    assert log.abort("operator stop") == tmp_path / "t.mcap"
    assert _metadata(tmp_path / "t.mcap")[record.META_OUTCOME]["reason"] == "operator stop"
    assert os.listdir(tmp_path) == ["t.mcap"]


def test_a_failing_abort_does_not_mask_the_original_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def full_disk(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("runner.log.writer.os.fsync", full_disk)
    with pytest.raises(RuntimeError, match="boom"), _open(tmp_path / "t.mcap") as log:
        written = _write_ticks(log, range(2))
        raise RuntimeError("boom")
    assert log.abort("again") == tmp_path / "t.mcap.part"  # the data stays where it is
    assert _stream_messages(tmp_path / "t.mcap.part") == written


# The fast MCAP path and the writer process ---------------------------------------------------------


def _open_process(path: Path, **kw: Any) -> ProcessTrialLog:
    return ProcessTrialLog(
        path, trial_meta=TRIAL_META, protocol_json=PROTOCOL_JSON, protocol_sha256=PROTOCOL_SHA, **kw
    )


def _write_session(log: TrialLog | ProcessTrialLog) -> list[tuple[str, int, dict[str, Any]]]:
    """Ticks, events and flushes in an irregular pattern (chunks close on size and on flush)."""
    written = []
    for start in range(0, 60, 7):
        written += _write_ticks(log, range(start, min(start + 7, 60)))
        log.event(T0_NS + start * TICK_NS, start * 0.01, record.EVENT_PHASE, "correct", f"block {start} ü")
        written.append((record.EVENTS, T0_NS + start * TICK_NS,
                        {"t_s": start * 0.01, "kind": "phase", "phase": "correct", "text": f"block {start} ü"}))
        if start % 14 == 0:
            log.flush()
    return written


@pytest.mark.parametrize("chunk_size", [1, 3000, 1 << 20])
def test_fast_path_is_read_back_by_mcap_and_the_analysis(tmp_path: Path, chunk_size: int) -> None:
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader, breakup_chunk

    from analysis.load import load_log

    with _open(tmp_path / "t.mcap", chunk_size=chunk_size) as log:
        written = _write_session(log)
        final = log.finish({"status": "finished"})
    with final.open("rb") as f:
        reader = make_reader(f)
        stats = reader.get_summary().statistics
        assert stats.message_count == len(written)
        assert sum(stats.channel_message_counts.values()) == len(written)
        assert stats.message_start_time == min(t for _, t, _ in written)
        assert stats.message_end_time == max(t for _, t, _ in written)
        assert _messages(reader) == written
    assert _stream_messages(final) == written
    # Every chunk's CRC and every message index entry: the index points at a message of its channel and time.
    with final.open("rb") as f:
        records = list(StreamReader(f, validate_crcs=True, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    assert len(chunks) == stats.chunk_count and indexes
    entries = 0
    by_chunk: dict[int, list[MessageIndex]] = {}
    k = -1
    for r in records:
        if isinstance(r, Chunk):
            k += 1
        elif isinstance(r, MessageIndex):
            by_chunk.setdefault(k, []).append(r)
    for i, chunk in enumerate(chunks):
        data = lz4.frame.decompress(chunk.data)
        messages = list(breakup_chunk(chunk, validate_crc=True))
        assert len(data) == chunk.uncompressed_size
        for index in by_chunk[i]:
            for log_time, offset in index.records:
                channel_id, _seq, t = struct.unpack_from("<HIQ", data, offset + 9)
                assert data[offset] == 0x05 and channel_id == index.channel_id and t == log_time
                entries += 1
        assert len(messages) == sum(len(ix.records) for ix in by_chunk[i])
    assert entries == len(written)
    loaded = load_log(final, topics=None)
    assert loaded.n_messages == len(written) and not loaded.truncated
    assert loaded.frame(record.LOOP_TIMING)["tick"].tolist() == list(range(60))


def test_writer_process_writes_the_same_file(tmp_path: Path) -> None:
    files = []
    for name, opener in (("inline.mcap", _open), ("process.mcap", _open_process)):
        with opener(tmp_path / name, chunk_size=2500) as log:
            _write_session(log)
            files.append(log.finish({"status": "finished", "finished_utc": "2024-01-01T00:00:00.000+00:00"}))
    assert files[0].read_bytes() == files[1].read_bytes()
    assert not list(tmp_path.glob("*.part"))


def test_writer_process_checks_and_refusals(tmp_path: Path) -> None:
    (tmp_path / "done.mcap").write_bytes(b"")
    with pytest.raises(FileExistsError):
        _open_process(tmp_path / "done.mcap")
    with pytest.raises(ValueError, match="SHA-256"):
        ProcessTrialLog(tmp_path / "t.mcap", trial_meta=TRIAL_META, protocol_json="{}", protocol_sha256=PROTOCOL_SHA)
    log = _open_process(tmp_path / "t.mcap")
    with pytest.raises(ValueError, match="/no/such/topic"):
        log.write("/no/such/topic", T0_NS, {})
    with pytest.raises(TypeError, match=record.FT_WRENCH):
        log.write(record.FT_WRENCH, 1.5e18, {})  # type: ignore[arg-type]
    final = log.finish({"status": "completed", "ticks": 0})
    with pytest.raises(RuntimeError, match="closed"):
        log.write(record.EVENTS, T0_NS, {})
    assert log.abort("late") == final
    assert _metadata(final)[record.META_OUTCOME]["status"] == "completed"


def test_writer_process_keeps_the_data_of_an_exception(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    with pytest.raises(RuntimeError, match="boom"), _open_process(path) as log:
        written = _write_ticks(log, range(3))
        raise RuntimeError("boom")
    outcome = _metadata(path)[record.META_OUTCOME]
    assert outcome["status"] == "failed" and "RuntimeError: boom" in outcome["reason"] and outcome["ticks"] == "3"
    with path.open("rb") as f:
        assert _messages(make_reader(f)) == written


KILLED_PARENT = """
import os, sys
from pathlib import Path
from tests.test_log import _open_process, _write_ticks
log = _open_process(Path(sys.argv[1]))
_write_ticks(log, range(30))
log.flush()
_write_ticks(log, range(30, 31))  # pending in this process: lost with it
os._exit(0)  # no finally, no atexit: the writer sees the pipe close
"""


def test_writer_process_outlives_a_killed_trial(tmp_path: Path) -> None:
    path = tmp_path / "t.mcap"
    root = Path(__file__).resolve().parents[1]
    subprocess.run([sys.executable, "-c", KILLED_PARENT, str(path)], check=True, cwd=root, timeout=60)
    part = tmp_path / "t.mcap.part"
    for _ in range(100):  # the writer writes its open chunk once it sees the end of the pipe
        got = _stream_messages(part) if part.exists() else []
        if len(got) == 30 * (len(record.TOPICS) - 1):
            break
        time.sleep(0.1)
    assert not path.exists()
    assert len(got) == 30 * (len(record.TOPICS) - 1)
    last_topic, last_msg = _tick(29)[-1]
    assert got[-1] == (last_topic, T0_NS + 29 * TICK_NS, _plain(last_msg))


def test_open_trial_log_chooses_the_writer(tmp_path: Path) -> None:
    kw = {"trial_meta": TRIAL_META, "protocol_json": PROTOCOL_JSON, "protocol_sha256": PROTOCOL_SHA}
    a = open_trial_log(tmp_path / "a.mcap", writer="inline", **kw)
    b = open_trial_log(tmp_path / "b.mcap", writer="process", **kw)
    assert isinstance(a, TrialLog) and isinstance(b, ProcessTrialLog)
    a.abort("test")
    b.abort("test")
    with pytest.raises(ValueError, match="writer"):
        open_trial_log(tmp_path / "c.mcap", writer="thread", **kw)
