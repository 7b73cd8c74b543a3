"""Faults a hostile test campaign found getting through (issue 16), each reproduced with real processes,
real signals and real files: orphaned pool workers and the lock they held, silent skips in `valve analyze`,
unchecked chunk CRCs and cut footers, damaged session files, an unsafe protocol name, and the smaller ones
(a duration with no cap, --jobs beyond the trials and cores, a sensor rate that must trip, a deleted log of
a finished trial, the session_stopped wording, recover into a full disk, a second SIGTERM in the report).

Waits are bounded (WAIT_S), nothing timed is asserted; every process a test starts is ended by its pid.
docs/runner.md's "what survives what" table lists each fault with its outcome.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lz4.frame
import pandas as pd
import pytest
from mcap.reader import make_reader
from typer.testing import CliRunner

from analysis import load_log
from protocols.schema import ProtocolError, load_protocol
from runner.cli import app
from runner.lab.journal import Journal
from runner.lab.plan import plan_session
from tests.test_interrupt import finish, wait_for
from tests.test_session import finished_logs

ROOT = Path(__file__).resolve().parents[1]
HARDWARE = ROOT / "protocols" / "paper-hardware.toml"
VALVE = Path(sys.executable).parent / "valve"
WAIT_S = 60.0  # an upper bound for a process to reach a state; never a measured duration
FAST = ["--set", "controller.duration_s=1", "--set", "controller.stop.hold_s=0"]
LINUX_PROC = Path("/proc/self/stat").exists()


# Helpers --------------------------------------------------------------------------------------------


def valve(*args: object, input: str | None = None):
    return CliRunner().invoke(app, [str(a) for a in args], input=input)


def no_traceback(res) -> None:
    """The command ended by its own exit code, not by an exception it let through."""
    assert res.exception is None or isinstance(res.exception, SystemExit), repr(res.exception)


def entries(out: Path) -> list[dict]:
    return Journal(out / "journal.jsonl").entries()


def started(out: Path, n: int = 1) -> list[str]:
    if not (out / "journal.jsonl").exists():
        return []
    ids = [e["trial_id"] for e in entries(out) if e.get("state") == "started"]
    return ids if len(ids) >= n else []


def snapshot(directory: Path) -> dict[str, tuple[bytes, int]]:
    """Every file's bytes and mode: "no change to the files" is this, equal before and after."""
    return {p.name: (p.read_bytes(), p.stat().st_mode) for p in sorted(directory.iterdir()) if p.is_file()}


def proc_stat(pid: int) -> list[str] | None:
    """/proc/PID/stat's fields after the command name (state first), or None when there is no such process."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return text[text.rindex(")") + 2 :].split()


def alive(pid: int) -> bool:
    fields = proc_stat(pid)
    return fields is not None and fields[0] not in ("Z", "X")  # a zombie has ended; only its parent can reap it


def children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            fields = proc_stat(int(entry.name))
            if fields is not None and int(fields[1]) == pid and fields[0] not in ("Z", "X"):
                found.append(int(entry.name))
    return found


_STARTED: list[subprocess.Popen] = []
_PIDS: list[int] = []  # processes not ours to wait for (orphaned workers): killed by pid when a test fails


@pytest.fixture(autouse=True)
def _no_process_left_behind():
    yield
    while _PIDS:  # first: orphans hold their parent's pipes open
        with contextlib.suppress(ProcessLookupError):
            os.kill(_PIDS.pop(), signal.SIGKILL)
    while _STARTED:
        proc = _STARTED.pop()
        if proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(proc.pid, signal.SIGKILL)
        proc.communicate(timeout=WAIT_S)


def popen(cmd: list[object], **kw: Any) -> subprocess.Popen:
    kw.setdefault("stdout", subprocess.PIPE)
    kw.setdefault("stderr", subprocess.PIPE)
    proc = subprocess.Popen([str(c) for c in cmd], text=True, cwd=kw.pop("cwd", ROOT), **kw)
    _STARTED.append(proc)
    return proc


@pytest.fixture(scope="module")
def two_done(tmp_path_factory) -> Path:
    """A finished two-trial session, copied by the tests that damage it."""
    out = tmp_path_factory.mktemp("base") / "s"
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", out, "--limit", "2", *FAST)
    assert res.exit_code == 0, res.output
    return out


@pytest.fixture
def session_copy(two_done: Path, tmp_path: Path) -> Path:
    out = tmp_path / "s"
    shutil.copytree(two_done, out)
    return out


@pytest.fixture
def one_left(tmp_path: Path) -> Path:
    """A two-trial session with a trial left: the operator declined the first grasp."""
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--out", out, "--limit", "2", *FAST, input="y\ny\nn\n")
    assert res.exit_code == 1, res.output
    return out


# 1. Pool workers die with their parent; the lock belongs to a live process only ------------------------


@pytest.mark.skipif(not LINUX_PROC, reason="finds the workers through /proc")
def test_workers_die_with_a_sigkilled_parent_and_resume_is_not_blocked(tmp_path: Path) -> None:
    out = tmp_path / "s"
    proc = popen([VALVE, "run", HARDWARE, "--sim", "--yes", "--jobs", "2", "--limit", "3", "--out", out],
                 start_new_session=True)  # fmt: skip
    wait_for(lambda: started(out, 2), "two trials running in the pool", proc)
    workers = wait_for(lambda: children(proc.pid) if len(children(proc.pid)) == 2 else [], "two workers", proc)
    _PIDS.extend(workers)
    os.kill(proc.pid, signal.SIGKILL)  # the parent only, as `kill -9 PID` does
    proc.wait(WAIT_S)
    wait_for(lambda: not any(alive(w) for w in workers), "the workers to die with their parent")

    status = json.loads(valve("status", out, "--json").output)
    assert status["running_pid"] is None  # nobody holds the lock
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0, res.output
    trials = json.loads((out / "session.json").read_text())["trials"]
    assert finished_logs(out) == dict.fromkeys(trials, 1)



@pytest.mark.skipif(not LINUX_PROC, reason="finds the workers through /proc")
def test_a_sigkilled_sweep_s_workers_die_with_it(tmp_path: Path) -> None:
    spec = tmp_path / "slow.toml"  # a batch of one full-length condition each: the pool is busy when killed
    spec.write_text('name = "slow"\nprotocol = "paper-hardware"\nbatch_size = 1\n[axes]\n'
                    'tilt_x0_deg = [-8.0, -4.0, 4.0, 8.0]\n', encoding="utf-8")  # fmt: skip
    proc = popen([VALVE, "sweep", spec, "--out", tmp_path / "out", "--workers", "2"], start_new_session=True)
    workers = wait_for(lambda: children(proc.pid) if len(children(proc.pid)) == 2 else [], "two workers", proc)
    _PIDS.extend(workers)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(WAIT_S)
    wait_for(lambda: not any(alive(w) for w in workers), "the workers to die with their parent")

PARENT_WATCH = textwrap.dedent(
    """
    import multiprocessing as mp, os, sys, time
    from runner.lab.interrupt import watch_parent

    def worker(parent):
        watch_parent(parent, poll_s=0.05)  # the portable check alone: no parent-death signal armed
        time.sleep(600)

    if __name__ == "__main__":
        p = mp.get_context("fork").Process(target=worker, args=(os.getpid(),))
        p.start()
        print(p.pid, flush=True)
        time.sleep(600)
    """
)


@pytest.mark.skipif(not LINUX_PROC, reason="follows the worker through /proc")
def test_the_parent_watch_ends_an_orphan_where_no_parent_death_signal_exists(tmp_path: Path) -> None:
    script = tmp_path / "watch.py"
    script.write_text(PARENT_WATCH)
    proc = popen([sys.executable, script])
    worker = int(proc.stdout.readline())
    _PIDS.append(worker)
    assert alive(worker)
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=WAIT_S)
    wait_for(lambda: not alive(worker), "the orphan to notice its parent is gone")


ORPHAN = textwrap.dedent(
    """
    import fcntl, os, sys, time
    fd = os.open(sys.argv[1], os.O_RDWR | os.O_CREAT, 0o644)
    fcntl.flock(fd, fcntl.LOCK_EX)  # as an orphaned worker of the dead run holds its inherited lock
    os.ftruncate(fd, 0)
    os.write(fd, f"{sys.argv[2]}\\n".encode())
    print("locked", flush=True)
    time.sleep(600)
    """
)


def test_a_lock_held_for_a_dead_pid_does_not_block_resume_but_a_live_one_does(tmp_path: Path, one_left: Path) -> None:
    out = one_left
    script = tmp_path / "orphan.py"
    script.write_text(ORPHAN)

    live = popen([sys.executable, script, out / "session.lock", os.getpid()])  # a live valve process "holds" it
    assert live.stdout.readline().strip() == "locked"
    res = valve("resume", out, "--yes")
    assert res.exit_code == 2 and f"in use by another valve process (pid {os.getpid()})" in res.output
    live.kill()
    live.communicate(timeout=WAIT_S)

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(gone.stdout)
    orphan = popen([sys.executable, script, out / "session.lock", dead_pid])
    assert orphan.stdout.readline().strip() == "locked"
    status = json.loads(valve("status", out, "--json").output)
    assert status["running_pid"] is None  # the pid in the lock is dead: nobody runs the session
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0, res.output
    assert f"pid {dead_pid}" in res.output and "not running" in res.output  # said, not silent
    trials = json.loads((out / "session.json").read_text())["trials"]
    assert finished_logs(out) == dict.fromkeys(trials, 1)
    assert orphan.poll() is None  # its lock is on a file that is no longer the session's
    assert json.loads(valve("status", out, "--json").output)["running_pid"] is None


# 2. `valve analyze` exit codes -------------------------------------------------------------------------


def test_analyze_exits_1_when_an_input_was_skipped_and_2_when_nothing_was_analysed(
    session_copy: Path, tmp_path: Path
) -> None:
    missing = tmp_path / "no-such-dir"
    res = valve("analyze", session_copy, missing, "--out", tmp_path / "r1", "--no-figures")
    assert res.exit_code == 1, res.output
    assert f"{missing}: no such file or directory" in res.output
    assert len(pd.read_csv(tmp_path / "r1" / "trials.csv")) == 2  # what could be analysed was written

    res = valve("analyze", missing, "--out", tmp_path / "r2")
    assert res.exit_code == 2 and "no trial log could be analysed" in res.output
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    res = valve("analyze", junk, "--out", tmp_path / "r3")
    assert res.exit_code == 2 and "not an MCAP file" in res.output

    res = valve("analyze", session_copy, "--out", tmp_path / "r4", "--no-figures")
    assert res.exit_code == 0, res.output


# 3. Chunk CRCs, a cut footer or summary ----------------------------------------------------------------


def _chunks(data: bytes) -> list[tuple[int, int, int]]:
    """(record start, compressed data start, compressed data end) of every chunk, in file order."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            body = pos + 9
            clen = struct.unpack_from("<I", data, body + 28)[0]
            start = body + 32 + clen + 8
            out.append((pos, start, start + struct.unpack_from("<Q", data, body + 32 + clen)[0]))
        if op == 0x0F:  # DataEnd
            break
        pos += 9 + length
    return out


def _flip_a_value(data: bytes, chunk: tuple[int, int, int]) -> bytes:
    """A digit inside the chunk's lz4 literals changed so that the chunk still decompresses, to other values."""
    _, a, b = chunk
    original = lz4.frame.decompress(data[a:b])
    for p in range(a + 16, b):
        if 0x31 <= data[p] <= 0x38:
            bad = bytearray(data)
            bad[p] += 1
            try:
                changed = lz4.frame.decompress(bytes(bad[a:b]))
            except RuntimeError:
                continue
            if len(changed) == len(original) and changed != original:
                return bytes(bad)
    raise AssertionError("no literal digit found in the chunk")


def test_a_flipped_bit_in_a_chunk_is_reported_and_read_like_a_truncation(session_copy: Path, tmp_path: Path) -> None:
    path = sorted(session_copy.glob("*.mcap"))[0]
    data = path.read_bytes()
    chunks = _chunks(data)
    assert len(chunks) >= 3, "the log has chunks before and after the damaged one"
    damaged = chunks[len(chunks) // 2]
    bad = tmp_path / path.name
    bad.write_bytes(_flip_a_value(data, damaged))

    whole = load_log(path, topics=None)
    log = load_log(bad, topics=None)
    assert not whole.truncated and log.truncated
    assert "CRC" in log.truncation_reason and f"byte {damaged[0]}" in log.truncation_reason
    assert 0 < log.n_messages < whole.n_messages  # the chunks before the damaged one, nothing of it or after
    read = {topic: df for topic, df in log.topics.items() if len(df)}
    assert read
    for topic, kept in read.items():  # every value read is the value written
        pd.testing.assert_frame_equal(kept, whole.topics[topic].iloc[: len(kept)])

    res = valve("inspect", bad)
    assert "CRC" in res.output and "truncated" in res.output and ", complete" not in res.output
    res = valve("analyze", bad, "--out", tmp_path / "r", "--no-figures")
    row = pd.read_csv(tmp_path / "r" / "trials.csv").iloc[0]
    assert bool(row["truncated"]) and "CRC" in row["notes"]

    res = valve("recover", bad, "--out", tmp_path / "rec.mcap")
    assert res.exit_code == 0, res.output
    rec = load_log(tmp_path / "rec.mcap", topics=None)
    assert not rec.truncated and rec.outcome["status"] == "failed" and "CRC" in rec.outcome["reason"]
    assert rec.message_counts == log.message_counts  # what the loader kept, no more


@pytest.mark.parametrize("cut", [3, 20, 60, 400])  # in the closing magic, the footer, the summary offsets, deeper
def test_a_log_cut_in_its_footer_or_summary_is_not_complete_and_recover_repairs_it(
    session_copy: Path, tmp_path: Path, cut: int
) -> None:
    path = sorted(session_copy.glob("*.mcap"))[0]
    short = tmp_path / path.name
    short.write_bytes(path.read_bytes()[:-cut])
    log = load_log(short)
    assert log.summary_problem and not log.truncated  # its data section is whole
    res = valve("inspect", short)
    assert res.exit_code == 0 and ", complete" not in res.output and "valve recover" in res.output, res.output

    res = valve("recover", short, "--out", tmp_path / "fixed.mcap")
    assert res.exit_code == 0, res.output
    fixed = load_log(tmp_path / "fixed.mcap")
    whole = load_log(path)
    assert not fixed.summary_problem and not fixed.truncated
    assert fixed.message_counts == whole.message_counts and fixed.outcome == whole.outcome
    with open(tmp_path / "fixed.mcap", "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == whole.n_messages  # seekable again


def test_a_summary_with_a_changed_byte_fails_its_crc(session_copy: Path, tmp_path: Path) -> None:
    path = sorted(session_copy.glob("*.mcap"))[0]
    data = bytearray(path.read_bytes())
    data[-8 - 29 - 30] ^= 0x01  # inside the summary offsets, before the footer
    bad = tmp_path / path.name
    bad.write_bytes(bytes(data))
    assert "CRC" in load_log(bad).summary_problem
    assert "CRC" in valve("inspect", bad).output
    res = valve("recover", bad, "--out", tmp_path / "fixed.mcap")
    assert res.exit_code == 0, res.output
    assert not load_log(tmp_path / "fixed.mcap").summary_problem
    res = valve("recover", path, "--out", tmp_path / "again.mcap")  # a whole log is still left alone
    assert res.exit_code == 0 and "nothing to recover" in res.output and not (tmp_path / "again.mcap").exists()


# 4. Damaged session files ------------------------------------------------------------------------------


@pytest.mark.parametrize("text", ["[]", "42", "null", '"s"'])
def test_a_session_json_that_is_not_an_object_is_named_and_nothing_changes(session_copy: Path, text: str) -> None:
    (session_copy / "session.json").write_text(text)
    before = snapshot(session_copy)
    for args in (["status", session_copy], ["status", session_copy, "--json"], ["resume", session_copy, "--yes"]):
        res = valve(*args)
        assert res.exit_code == 2, res.output
        assert f"{session_copy / 'session.json'}: not a JSON object" in res.output
        no_traceback(res)
    assert snapshot(session_copy) == before


def test_a_session_json_with_a_mistyped_key_is_named(session_copy: Path) -> None:
    meta = json.loads((session_copy / "session.json").read_text())
    (session_copy / "session.json").write_text(json.dumps({**meta, "trials": "A_tx+0_ty-15_r0"}))
    before = snapshot(session_copy)
    res = valve("resume", session_copy, "--yes")
    assert res.exit_code == 2 and "session.json: trials" in res.output and "list" in res.output, res.output
    assert snapshot(session_copy) == before


def _damage_line(out: Path, line_no: int, raw: bytes) -> None:
    lines = (out / "journal.jsonl").read_bytes().split(b"\n")
    lines[line_no - 1] = raw
    (out / "journal.jsonl").write_bytes(b"\n".join(lines))


@pytest.mark.parametrize("raw", [b"7", b"null", b'{"trial_id": "x", "state": "fin\xe9ished"}', b'{"trial_id": [1]}'])
def test_a_damaged_journal_line_is_named_skipped_by_status_and_refused_by_resume(
    session_copy: Path, raw: bytes
) -> None:
    out = session_copy
    trials = json.loads((out / "session.json").read_text())["trials"]
    _damage_line(out, 2, raw)  # the second trial's "planned" line
    before = snapshot(out)
    journal = out / "journal.jsonl"

    res = valve("status", out)
    assert res.exit_code == 1, res.output  # shown, but not everything could be read
    assert f"{journal} line 2" in res.output and "skipped" in res.output
    assert all(t in res.output for t in trials) and "2 finished" in res.output  # the rest of the journal holds
    res = valve("status", out, "--json")
    assert res.exit_code == 1 and json.loads(res.stdout)["journal_problems"][0]["line"] == 2

    res = valve("resume", out, "--yes")
    assert res.exit_code == 2, res.output
    assert f"{journal} line 2" in res.output
    no_traceback(res)
    assert snapshot(out) == before


def test_a_torn_last_line_is_warned_about_and_the_next_line_starts_on_its_own(one_left: Path) -> None:
    out = one_left
    journal = out / "journal.jsonl"
    n = len(journal.read_bytes().splitlines())
    with open(journal, "ab") as f:
        f.write(b'{"utc": "2026-01-01T00:00:00.000Z", "trial_id": "A_tx+0_ty-1')  # a crash mid-write
    res = valve("status", out)
    assert res.exit_code == 0 and f"{journal} line {n + 1}" in res.output and "torn" in res.output, res.output
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0, res.output
    assert "torn" in res.output
    lines = journal.read_bytes().splitlines()
    assert all(json.loads(line) for line in lines[n + 1 :])  # every line appended after it is whole
    assert json.loads(lines[n + 1])["state"] == "torn_line" and json.loads(lines[n + 1])["line"] == n + 1
    (damage,) = Journal(journal).read()[1]  # only the torn one is damaged, and it is still known as torn
    assert damage.line == n + 1 and damage.torn
    res = valve("status", out)
    assert res.exit_code == 0 and "torn" in res.output, res.output
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0 and "nothing to resume" in res.output, res.output


def _read_only_cmd(directory: Path, cmd: list[object]) -> list[str]:
    """`cmd` with `directory` read-only: by its mode for a user, by a read-only bind mount for root."""
    if os.geteuid() != 0:
        directory.chmod(0o555)
        return [str(c) for c in cmd]
    if not shutil.which("unshare"):
        pytest.skip("root needs unshare(1) to make a read-only directory")
    probe = subprocess.run(["unshare", "--mount", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip(f"cannot make a mount namespace: {probe.stderr.decode().strip()}")
    script = 'mount --bind "$0" "$0" && mount -o remount,bind,ro "$0" "$0" && exec "$@"'
    return ["unshare", "--mount", "sh", "-c", script, str(directory), *map(str, cmd)]


def test_resume_on_a_read_only_session_directory_says_so_and_changes_nothing(one_left: Path) -> None:
    out = one_left
    before = snapshot(out)
    try:
        proc = subprocess.run(_read_only_cmd(out, [VALVE, "resume", out, "--yes"]), capture_output=True,
                              text=True, timeout=WAIT_S, cwd=ROOT)  # fmt: skip
    finally:
        out.chmod(0o755)
    text = proc.stdout + proc.stderr
    assert proc.returncode == 2, text
    assert str(out) in text and ("read-only" in text or "not writable" in text) and "Traceback" not in text
    assert snapshot(out) == before


# 5. The protocol's name ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["../../x", "/tmp/x", "a/b", ".hidden", ""])
def test_the_protocol_name_must_be_a_safe_file_name_stem(tmp_path: Path, name: str) -> None:
    proto = tmp_path / "p.toml"
    proto.write_text(HARDWARE.read_text().replace('name = "paper-hardware"', f"name = {json.dumps(name)}", 1))
    with pytest.raises(ProtocolError, match=r"^.*: name = .*: must be a"):
        load_protocol(proto)
    work = tmp_path / "cwd"
    work.mkdir()
    proc = subprocess.run([str(VALVE), "run", str(proto), "--sim", "--yes", "--limit", "1", *FAST],
                          capture_output=True, text=True, timeout=WAIT_S, cwd=work)  # fmt: skip
    assert proc.returncode == 2 and "name" in proc.stdout + proc.stderr
    assert list(work.iterdir()) == [] and not list(tmp_path.glob("x-*"))
    assert not list(Path("/tmp").glob("x-2???????-??????"))


# 6. The smaller ones --------------------------------------------------------------------------------------


def test_a_duration_beyond_the_cap_is_refused_with_the_cap() -> None:
    # `valve plan` loads the protocol as `valve run` does (a run would, on the old code, never end)
    res = valve("plan", HARDWARE, "--limit", "1", "--set", "controller.duration_s=1e9")
    assert res.exit_code == 2 and "controller.duration_s" in res.output and "must be <= 3600" in res.output
    with pytest.raises(ProtocolError, match=r"controller\.duration_s = 1000000000\.0: must be <= 3600"):
        load_protocol(HARDWARE, ["controller.duration_s=1e9"])
    assert load_protocol(HARDWARE, ["controller.duration_s=3600"]).controller.duration_s == 3600


@pytest.mark.skipif(not LINUX_PROC, reason="counts the workers through /proc")
def test_jobs_are_capped_at_the_trials_and_the_cores(tmp_path: Path) -> None:
    out = tmp_path / "s"
    proc = popen([VALVE, "run", HARDWARE, "--sim", "--yes", "--jobs", "64", "--limit", "3", "--out", out, *FAST])
    wait_for(lambda: list(out.glob("*.mcap*")), "a worker to open its log", proc)
    cores = len(os.sched_getaffinity(0))
    workers = children(proc.pid)
    _PIDS.extend(workers)
    assert 1 <= len(workers) <= min(3, cores)  # every worker of the pool exists once one runs
    assert proc.wait(WAIT_S) == 0, finish(proc)
    assert [e["jobs"] for e in entries(out) if e["state"] == "session_started"] == [min(3, cores)]


def test_plan_refuses_a_simulated_sensor_rate_that_must_trip(tmp_path: Path) -> None:
    res = valve("plan", HARDWARE, "--limit", "1", "--set", "sim.sensor_rate_hz=10")
    assert res.exit_code == 2 and "sim.sensor_rate_hz" in res.output and "sensor_stale_s" in res.output
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", tmp_path / "s", "--set", "sim.sensor_rate_hz=10")
    assert res.exit_code == 2 and not (tmp_path / "s").exists()
    assert valve("plan", HARDWARE, "--limit", "1", "--set", "sim.sensor_rate_hz=100").exit_code == 0
    slow = load_protocol(HARDWARE, ["sim.sensor_rate_hz=10"])  # the real box's rate is not the simulation's
    assert plan_session(slow, slow.trials()[:1], hardware=True).ok


def test_resume_reruns_a_finished_trial_whose_log_was_deleted(session_copy: Path) -> None:
    out = session_copy
    first, second = json.loads((out / "session.json").read_text())["trials"]
    (out / f"{first}.mcap").unlink()
    assert "(missing)" in valve("status", out).output
    res = valve("resume", out, "--yes")
    assert res.exit_code == 0, res.output
    assert f"{first}" in res.output and "nothing to resume" not in res.output
    assert finished_logs(out) == {first: 1, second: 1}
    assert [e["trial_id"] for e in entries(out) if e["state"] == "started"] == [first, second, first]


def test_session_stopped_does_not_say_every_trial_ran_when_none_finished(tmp_path: Path) -> None:
    out = tmp_path / "s"
    res = valve("run", HARDWARE, "--sim", "--yes", "--out", out, "--limit", "2", *FAST,
                "--set", "safety.max_torque_nm=0.05", "--set", "safety.on_trip=continue")  # fmt: skip
    assert res.exit_code == 1, res.output
    stopped = [e for e in entries(out) if e["state"] == "session_stopped"][-1]
    assert stopped["reason"] == "no trial left to run: 0 of 2 finished (2 aborted)"


def _full_disk_cmd(
    directory: Path, size: int, cmd: list[object], how: str
) -> tuple[list[str], Callable[[], None] | None]:
    """`cmd` with `directory` full after `size` bytes: a tmpfs of that size mounted there (a mount namespace
    of its own), or a file-size limit (the same failed write, EFBIG instead of ENOSPC, unprivileged)."""
    if how == "fsize":
        import resource

        return [str(c) for c in cmd], lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
    args = ["--mount"] if os.geteuid() == 0 else ["--user", "--map-root-user", "--mount"]
    probe = subprocess.run(["unshare", *args, "true"], capture_output=True) if shutil.which("unshare") else None
    if probe is None or probe.returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (no mount namespace)")
    script = 'mount -t tmpfs -o size=$1 tmpfs "$0" && shift && "$@"; rc=$?; ls -A "$0"; exit $rc'
    return ["unshare", *args, "sh", "-c", script, str(directory), str(size), *map(str, cmd)], None


@pytest.mark.parametrize("how", ["tmpfs", "fsize"])
def test_recover_into_a_full_disk_leaves_no_part_behind(session_copy: Path, tmp_path: Path, how: str) -> None:
    path = sorted(session_copy.glob("*.mcap"))[0]
    part = tmp_path / "t.mcap.part"
    source = path.read_bytes()[: path.stat().st_size * 2 // 3]  # a killed writer's file
    part.write_bytes(source)
    assert valve("recover", part, "--out", tmp_path / "probe.mcap").exit_code == 0
    probe = (tmp_path / "probe.mcap").read_bytes()
    summary_start = struct.unpack_from("<Q", probe, len(probe) - 8 - 29 + 9)[0]
    # Full inside the summary: its last, small writes wait in the file's buffer, and the close fails too.
    size = (summary_start // 4096 + 1) * 4096
    assert size < len(probe)
    disk = tmp_path / "disk"
    disk.mkdir()
    target = disk / "t.recovered.mcap"
    cmd, limit = _full_disk_cmd(disk, size, [VALVE, "recover", part, "--out", target], how)
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=WAIT_S, cwd=ROOT, preexec_fn=limit)
    text = proc.stdout + proc.stderr
    listed = [line for line in proc.stdout.splitlines() if line.startswith("t.recovered")]
    assert listed == [] and list(disk.iterdir()) == [], text  # tmpfs: `ls -A` inside the mount; fsize: here
    assert proc.returncode == 2, text
    assert f"{target}: cannot write it" in text and "Traceback" not in text
    assert part.read_bytes() == source  # the source is untouched


REPORT_STALLS = textwrap.dedent(
    """
    import sys, time
    from pathlib import Path
    from runner.cli import app
    from runner.lab.session import SessionRunner

    marker = Path(sys.argv[1])
    run = SessionRunner.run

    def run_then_stall_the_terminal(self, *args, **kwargs):
        outcome = run(self, *args, **kwargs)
        real = sys.stdout

        class Stalled:  # the report's terminal stops reading (a paused pager, a stalled SSH link)
            def write(self, text):
                marker.touch()
                while True:
                    time.sleep(0.01)

            def __getattr__(self, name):
                return getattr(real, name)

        sys.stdout = Stalled()
        return outcome

    SessionRunner.run = run_then_stall_the_terminal
    app(sys.argv[2:], prog_name="valve")
    """
)


def test_a_second_sigterm_during_the_parallel_runs_report_exits_143(tmp_path: Path) -> None:
    script = tmp_path / "stall.py"
    script.write_text(REPORT_STALLS)
    out, marker = tmp_path / "s", tmp_path / "reporting"
    proc = popen([sys.executable, script, marker, "run", HARDWARE, "--sim", "--yes", "--jobs", "2", "--limit", "6",
                  "--out", out], start_new_session=True)  # fmt: skip
    wait_for(lambda: started(out, 2), "two trials running in the pool", proc)
    os.kill(proc.pid, signal.SIGTERM)
    wait_for(marker.exists, "the report to start (and its terminal to stall)", proc)
    os.kill(proc.pid, signal.SIGTERM)
    text = finish(proc)
    assert proc.returncode == 143, text
    stopped = [e for e in entries(out) if e["state"] == "session_stopped"]
    assert stopped[-1]["reason"] == "interrupted by the operator (SIGTERM)"
