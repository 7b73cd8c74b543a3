"""A session: one run of a protocol into one directory, resumable after a crash, a Ctrl-C or a trip.

Layout of DIR (docs/runner.md has the formats):
  session.json     what was run: protocol name, path, hash and overrides, the rig (driver, sensor, hosts),
                   the planned trial ids, software version, git revision, host; written once, atomically
  protocol.json    the resolved protocol (every default filled in), exactly what the hash covers
  journal.jsonl    append-only, fsynced: trial states (planned/started/finished/aborted/failed, with a
                   reason), operator prompts and answers, files moved aside, the session starting/stopping
  session.lock     flock'ed by the process running the session, which writes its pid in it (`valve
                   status` shows it; a killed process releases it). A lock still held for a pid that is
                   not running (its leftover processes hold it) is taken over: the file is replaced
  <trial_id>.mcap  one log per trial, written as .mcap.part and renamed when the trial ends; a stale log
                   of an earlier attempt is renamed <trial_id>.attemptN.mcap[.part] before a re-run, never
                   deleted

`SessionRunner` runs trials one at a time in this process (any rig, prompts on the terminal, signals
handled by runner.lab.interrupt), or, for an unattended dry run on the simulated clock, `jobs` at a time in
worker processes (at most one per trial and per core) that ignore SIGINT/SIGTERM, poll a shared stop event,
die with the parent (runner.lab.interrupt.die_with_parent) and close their copy of the session lock.

A session that cannot be read as valve wrote it (session.json not an object or with a mistyped key, a
journal line that is not a usable JSON object) is named file by file, line by line (SessionError); `valve
resume` refuses a damaged journal, except for the torn last line a crash leaves, and a session directory
it cannot write to, before it changes anything.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import json
import logging
import multiprocessing as mp
import os
import socket
import subprocess
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from drivers import rt
from drivers.clock import MonotonicClock, SimClock
from protocols import record
from protocols.schema import Protocol, Trial, load_protocol
from runner import __version__
from runner.durable import fsync_dir, write_atomic
from runner.lab.devices import Rig, RigNotReady, RigSpec, SimRig, TrialDevices, build_sim
from runner.lab.interrupt import NoInterrupts, die_with_parent, ignore_in_worker, pid_alive
from runner.lab.journal import (
    FAILED,
    FINISHED,
    MOVED_ASIDE,
    PLANNED,
    SESSION_STARTED,
    SESSION_STOPPED,
    STARTED,
    Damage,
    Journal,
    TrialState,
    trial_states,
    utc_now,
)
from runner.lab.operator import GRASP, SAFETY_PAUSE, VALVE_POSITION, Answer, AutoOperator, Operator
from runner.log.writer import open_trial_log
from runner.trial.loop import wall_clock_loop
from runner.trial.phases import TrialResult, TrialSetup, run_trial, sensor_mount, valve_transform

SESSION_FILE = "session.json"
PROTOCOL_FILE = "protocol.json"
JOURNAL_FILE = "journal.jsonl"
LOCK_FILE = "session.lock"
SESSION_FORMAT = 1  # of session.json; a reader refuses a format it does not know

SESSION_LOGGER = __name__  # a trial that failed is logged here at DEBUG with its traceback (the CLI's --debug)
_log = logging.getLogger(SESSION_LOGGER)

__all__ = ["SESSION_LOGGER", "Journal", "Session", "SessionError", "SessionRunner", "create_session", "open_session",
           "run_sim_trial"]


class SessionError(RuntimeError):
    """The session directory cannot be used as asked (the message says why and what to do)."""


# Provenance ---------------------------------------------------------------------------------------


@functools.cache
def git_revision() -> str:
    """HEAD of the source tree this code runs from, "+dirty" with local changes; "" outside a checkout."""
    root = Path(__file__).resolve().parents[2]
    if not (root / ".git").exists():
        return ""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5, check=True).stdout.strip()  # fmt: skip
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return ""
    return head + ("+dirty" if dirty else "")


def provenance() -> dict[str, str]:
    return {"hostname": socket.gethostname(), "git_revision": git_revision(), "software_version": __version__}


def trial_meta(protocol: Protocol, trial: Trial, driver: str, **extra: object) -> dict[str, object]:
    """The log's "trial" metadata: record.TRIAL_KEYS, plus record.RUN_KEYS when a session runs it."""
    return {
        **trial.meta(),
        "driver": driver,
        "rate_hz": protocol.controller.rate_hz,
        "software_version": __version__,
        "log_schema_version": record.LOG_SCHEMA_VERSION,
        "started_utc": utc_now(),
        **extra,
    }


# Files --------------------------------------------------------------------------------------------


def _write_atomic(path: Path, text: str) -> None:
    """Whole or not at all: a crash never leaves a half-written session.json."""
    write_atomic(path, lambda f: f.write(text.encode("utf-8")))


_LOCK_WAIT_S = 5.0  # how long to wait for another valve process that is taking the lock right now


def _lock_pid(fd: int) -> int | None:
    text = os.pread(fd, 64, 0).decode("ascii", "replace").strip()
    return int(text) if text.isdigit() else None


@contextlib.contextmanager
def _taking_locks(directory: Path) -> Iterator[None]:
    """One valve process at a time decides who holds DIR/session.lock (a flock on DIR itself, held for
    that decision only): two resumes cannot both take over a lock left to a dead run's leftovers."""
    fd = os.open(directory, os.O_RDONLY)
    try:
        deadline = time.monotonic() + _LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise SessionError(f"{directory}: another valve process is taking its lock; try again") from None
                time.sleep(0.01)
        yield
    finally:
        os.close(fd)


class SessionLock:
    """An exclusive flock on DIR/session.lock while a process runs the session (released when it dies).

    The lock belongs to a live process: one held for a pid that is not running any more (its leftover
    processes, e.g. pool workers of an older release that outlived a SIGKILL, still hold the flock) is
    taken over by replacing the file; `taken_from` is then that pid."""

    def __init__(self, directory: Path) -> None:
        self.path = Path(directory) / LOCK_FILE
        self._fd: int | None = None
        self.taken_from: int | None = None

    @property
    def fileno(self) -> int | None:
        return self._fd

    def acquire(self) -> SessionLock:
        try:
            with _taking_locks(self.path.parent):
                fd = self._lock(os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644))
                try:
                    os.ftruncate(fd, 0)
                    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                except BaseException:
                    os.close(fd)
                    raise
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot take the session's lock: {exc.strerror or exc}") from None
        self._fd = fd
        return self

    def _lock(self, fd: int) -> int:
        """`fd` locked, or a new lock file's locked fd in its place; `fd` is closed unless returned."""
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            try:
                pid = _lock_pid(fd)
            finally:
                os.close(fd)
        except BaseException:
            os.close(fd)
            raise
        if pid is None or pid_alive(pid):
            raise SessionError(
                f"{self.path.parent} is in use by another valve process"
                + (f" (pid {pid})" if pid else " (pid unknown)")
                + ": wait for it to end, or stop it first"
            )
        # Held, but for a pid that is gone: only its leftovers hold the old file. A new file takes its place.
        tmp = self.path.with_name(f"{LOCK_FILE}.{os.getpid()}")
        fd = os.open(tmp, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # a file nobody else has opened
            os.replace(tmp, self.path)
            fsync_dir(self.path.parent)
        except BaseException:
            os.close(fd)
            tmp.unlink(missing_ok=True)
            raise
        self.taken_from = pid
        return fd

    def release(self) -> None:
        # Close, not LOCK_UN: the close drops this process's reference (pool workers closed theirs).
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def holder(directory: Path) -> int | None:
    """The live pid running the session in `directory` (-1: held, pid unreadable), or None when nobody
    holds its lock or only the leftovers of a process that is gone do."""
    path = Path(directory) / LOCK_FILE
    if not path.exists():
        return None
    fd = os.open(path, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = _lock_pid(fd)
        if pid is None:
            return -1
        return pid if pid_alive(pid) else None
    else:
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


# Sessions -----------------------------------------------------------------------------------------


@dataclass
class Session:
    directory: Path
    meta: dict[str, Any]
    journal: Journal
    lock: SessionLock | None = None
    damage: list[Damage] = field(default_factory=list)  # journal lines skipped when it was read

    @property
    def name(self) -> str:
        return self.directory.resolve().name

    @property
    def trial_ids(self) -> list[str]:
        return list(self.meta.get("trials", []))

    @property
    def spec(self) -> RigSpec:
        return RigSpec.from_json(self.meta.get("rig", {"driver": self.meta.get("driver", "sim")}))

    def states(self) -> dict[str, TrialState]:
        found = trial_states(self.journal.entries())
        return {tid: found.get(tid, TrialState(tid)) for tid in self.trial_ids}

    def close(self) -> None:
        if self.lock is not None:
            self.lock.release()


def check_new_dir(out_dir: Path) -> None:
    """Refuse an --out that would mix two runs, before anything is asked or touched."""
    out_dir = Path(out_dir)
    if (out_dir / SESSION_FILE).exists():
        raise SessionError(
            f"{out_dir} already holds a session: `valve resume {out_dir}`, or choose a new --out directory"
        )
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise SessionError(f"{out_dir} is not empty: choose a new or empty --out directory")


def create_session(out_dir: Path, protocol: Protocol, trials: list[Trial], spec: RigSpec, *, limit: int = 0) -> Session:
    """Make DIR, lock it, write protocol.json and session.json, and journal every trial as planned."""
    out_dir = Path(out_dir)
    check_new_dir(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    lock = SessionLock(out_dir).acquire()
    try:
        _write_atomic(out_dir / PROTOCOL_FILE, protocol.to_json() + "\n")
        meta = {
            "format": SESSION_FORMAT,
            "protocol": protocol.name,
            "protocol_source": protocol.source,
            "protocol_path": str(Path(protocol.source).resolve()),
            "protocol_sha256": protocol.sha256(),
            "overrides": list(protocol.overrides),
            "driver": spec.driver,
            "sensor": spec.sensor,
            "rig": spec.to_json(),
            "limit": limit,
            "trials": [t.trial_id for t in trials],
            "log_schema_version": record.LOG_SCHEMA_VERSION,
            "created_utc": utc_now(),
            **provenance(),
        }
        _write_atomic(out_dir / SESSION_FILE, json.dumps(meta, indent=2) + "\n")
        journal = Journal(out_dir / JOURNAL_FILE)
        for t in trials:
            journal.append(t.trial_id, PLANNED, valve=t.valve.name, case=t.case.name)
    except BaseException:
        lock.release()
        raise
    return Session(out_dir, meta, journal, lock)


# session.json's keys: (type, what the message says it must be). protocol_path and protocol_sha256 are required.
_META_KEYS: dict[str, tuple[type | tuple[type, ...], str]] = {
    "format": (int, "an integer"),
    "protocol": (str, "a string"),
    "protocol_path": (str, "a string"),
    "protocol_sha256": (str, "a string"),
    "overrides": (list, "a list of strings"),
    "driver": (str, "a string"),
    "sensor": (str, "a string"),
    "rig": (dict, "an object"),
    "limit": (int, "an integer"),
    "trials": (list, "a list of strings"),
    "log_schema_version": (str, "a string"),
    "created_utc": (str, "a string"),
}


def _check_meta(path: Path, meta: object) -> dict[str, Any]:
    if not isinstance(meta, dict):
        raise SessionError(f"{path}: not a JSON object (it holds {json.dumps(meta)[:40]}): the session file is "
                           "damaged; valve writes it once, when the session is made")  # fmt: skip
    for key in ("protocol_path", "protocol_sha256"):
        if key not in meta:
            raise SessionError(f"{path}: {key} is missing: not a session file valve wrote")
    for key, (kind, what) in _META_KEYS.items():
        value = meta.get(key)
        bad = key in meta and (isinstance(value, bool) or not isinstance(value, kind))
        if not bad and what == "a list of strings":
            bad = not all(isinstance(v, str) for v in value or [])
        if bad:
            raise SessionError(f"{path}: {key} must be {what}, got {json.dumps(value)[:60]}")
    return meta


def read_session(directory: Path) -> Session:
    """session.json and the journal, checked, without locking (for `valve status`). The journal's damaged
    lines are skipped and listed in `Session.damage`."""
    directory = Path(directory)
    path = directory / SESSION_FILE
    if not path.is_file():
        raise SessionError(f"{directory} is not a session directory (no {SESSION_FILE}); `valve run` makes one")
    try:
        meta = _check_meta(path, json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError) as exc:  # ValueError: invalid JSON, or bytes that are not UTF-8
        raise SessionError(f"{path}: unreadable: {exc}") from None
    journal = Journal(directory / JOURNAL_FILE)
    try:
        entries, damage = journal.read()
    except OSError as exc:
        raise SessionError(f"{journal.path}: unreadable: {exc.strerror or exc}") from None
    fmt = meta.get("format", SESSION_FORMAT)  # sessions from before the format key are format 1
    if fmt != SESSION_FORMAT:
        raise SessionError(f"{path}: session format {fmt!r} is not one this release reads ({SESSION_FORMAT}); "
                           "use the valve release that made it")  # fmt: skip
    version = str(meta.get("log_schema_version", ""))
    majors = getattr(record, "SUPPORTED_LOG_SCHEMA_MAJORS", (record.LOG_SCHEMA_VERSION.split(".")[0],))
    if version.split(".")[0] not in majors:
        raise SessionError(f"{path}: log schema version {version or '(none)'} is not one this release writes "
                           f"({record.LOG_SCHEMA_VERSION}): resuming would mix formats in one session")  # fmt: skip
    if "trials" not in meta:  # an older session: the plan is in the journal
        meta["trials"] = list(dict.fromkeys(
            e["trial_id"] for e in entries if e.get("state") == PLANNED and e.get("trial_id")
        ))  # fmt: skip
    return Session(directory, meta, journal, damage=damage)


def check_journal(session: Session) -> list[Damage]:
    """Refuse to run on a journal with a damaged line (something other than valve wrote it: resuming on a
    guess could run a trial twice, or not at all); a torn last line, what a crash leaves, is returned to be
    warned about."""
    bad = [d for d in session.damage if not d.torn]
    if bad:
        lines = "; ".join(d.describe(session.journal.path) for d in bad[:3]) + ("; …" if len(bad) > 3 else "")
        raise SessionError(
            f"{lines}. The journal is the session's record and valve did not write that: look at the line, "
            f"repair or remove it (keep a copy), then resume; `valve status {session.directory}` shows the rest"
        )
    return list(session.damage)


def check_writable(directory: Path) -> None:
    """Resuming writes the journal, the lock and the logs in DIR: say so before anything, if it cannot."""
    directory = Path(directory)
    if os.statvfs(directory).f_flag & os.ST_RDONLY:
        raise SessionError(f"{directory} is on a read-only file system: resuming writes its journal and logs there")
    for path in (directory, directory / JOURNAL_FILE, directory / LOCK_FILE):
        if path.exists() and not os.access(path, os.W_OK):
            raise SessionError(f"{path} is not writable (permission denied): resuming writes the journal, the "
                               "lock and the logs there")  # fmt: skip


def open_session(directory: Path) -> Session:
    """`read_session`, checked for running (`check_journal`, `check_writable`) and locked."""
    session = read_session(directory)
    check_journal(session)
    check_writable(session.directory)
    session.lock = SessionLock(session.directory).acquire()
    return session


def session_protocol(session: Session, protocol_path: Path | None = None) -> Protocol:
    """The session's protocol, loaded again with its overrides; refused if it is not the same experiment."""
    path = Path(protocol_path) if protocol_path is not None else Path(session.meta["protocol_path"])
    if not path.is_file():
        raise SessionError(f"{path}: the session's protocol file is gone; give its new place with --protocol PATH")
    protocol = load_protocol(path, session.meta.get("overrides", []))  # ProtocolError names file and key
    want, got = session.meta["protocol_sha256"], protocol.sha256()
    if got != want:
        raise SessionError(
            f"{path} with overrides {session.meta.get('overrides', [])} is not the protocol this session ran "
            f"(sha256 {got[:12]}… ≠ {want[:12]}…): it changed since. A resumed session must run the same "
            "experiment; start a new session with `valve run`"
        )
    return protocol


def resume_spec(session: Session, given: dict[str, Any]) -> RigSpec:
    """The recorded rig, with the addresses given now; a different driver or sensor is refused."""
    recorded = session.spec
    values = recorded.to_json()
    for key in ("driver", "sensor"):
        if given.get(key) not in (None, values[key]):
            raise SessionError(
                f"{session.directory} ran on {recorded.kind} (driver/sensor); resume it on the same, "
                f"not {given.get('driver', recorded.driver)}/{given.get('sensor', recorded.sensor)}"
            )
    values.update({k: v for k, v in given.items() if v is not None and k not in ("driver", "sensor")})
    return RigSpec.from_json(values)


def log_outcome(path: Path) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """(trial, protocol, outcome) metadata of a finished log."""
    with open(path, "rb") as f:
        meta = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    return meta.get(record.META_TRIAL, {}), meta.get(record.META_PROTOCOL, {}), meta.get(record.META_OUTCOME, {})


def reconcile(session: Session) -> list[str]:
    """Trials the journal left "started" whose log did finish (killed between the rename and the journal
    line): journal them as finished, so a resume does not run them twice."""
    found = []
    sha = session.meta["protocol_sha256"]
    for tid, st in session.states().items():
        path = session.directory / f"{tid}.mcap"
        if st.state != STARTED or not path.is_file():
            continue
        try:
            trial, proto, outcome = log_outcome(path)
        except Exception:
            continue  # unreadable: it is moved aside and the trial runs again
        if trial.get("trial_id") == tid and proto.get("sha256") == sha and outcome.get("status") == FINISHED:
            session.journal.append(tid, FINISHED, outcome.get("reason", ""), path=path.name, reconciled=True)
            found.append(tid)
    return found


def log_missing(session: Session, st: TrialState) -> bool:
    """A trial journaled finished whose log is not at its name any more (deleted or moved)."""
    return st.state == FINISHED and not (session.directory / (st.path or f"{st.trial_id}.mcap")).exists()


def pending_trials(session: Session, protocol: Protocol) -> list[Trial]:
    """The planned trials that did not finish, or finished without their log now, in plan order."""
    by_id = {t.trial_id: t for t in protocol.trials()}
    states = session.states()
    missing = [tid for tid in session.trial_ids if tid not in by_id]
    if missing:
        raise SessionError(f"{session.directory}: planned trials {missing} are not in the protocol")
    return [by_id[tid] for tid in session.trial_ids if not states[tid].done or log_missing(session, states[tid])]


def move_aside(directory: Path, trial_id: str) -> list[tuple[str, str]]:
    """Rename an earlier attempt's log out of the way (`<id>.attemptN.mcap[.part]`); never delete it."""
    moved = []
    for suffix in (".mcap.part", ".mcap"):
        src = directory / f"{trial_id}{suffix}"
        if not src.exists():
            continue
        n = 1
        while any((directory / f"{trial_id}.attempt{n}{s}").exists() for s in (".mcap", ".mcap.part")):
            n += 1
        dst = directory / f"{trial_id}.attempt{n}{suffix}"
        os.rename(src, dst)  # the session lock keeps anyone else from taking dst meanwhile
        moved.append((src.name, dst.name))
    if moved:
        fsync_dir(directory)
    return moved


# Running trials -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialJob:
    """Everything one trial needs; picklable, so a pool worker can run it."""

    protocol: Protocol
    trial: Trial
    out_dir: str
    meta: dict[str, object]
    preamble: tuple[tuple[str, str], ...] = ()
    journal_path: str = ""
    physics: str = "spring"  # the simulated valve's contact model (RigSpec.physics)
    physics_params: str = ""


def execute_trial(
    job: TrialJob,
    devices: TrialDevices,
    *,
    stop_requested: Callable[[], bool],
    stop_reason: Callable[[], str] | None,
    confirm: Callable[[str], Any] | None,
    on_log: Callable[[Any, dict[str, object]], None] | None = None,
) -> TrialResult:
    """One trial into its log; run_trial stops the arm on every way out and re-raises what it cannot handle.
    on_log(log, meta): called once the log is open (the live view tees it: runner.live.feed)."""
    p, t = job.protocol, job.trial
    path = Path(job.out_dir) / f"{t.trial_id}.mcap"
    # On the wall clock the log is written by a process of its own (a chunk close stalls the caller by
    # milliseconds), started before the loop thread turns real-time so that it never is.
    wall = not devices.clock.simulated
    rt_loop = wall_clock_loop(devices.rt_priority) if wall else contextlib.nullcontext(None)
    with open_trial_log(path, writer="process" if wall else "inline", trial_meta=job.meta,
                        protocol_json=p.to_json(), protocol_sha256=p.sha256()) as log, rt_loop as granted:  # fmt: skip
        if on_log is not None:
            on_log(log, job.meta)
        preamble = job.preamble
        if granted is not None:  # the loop's scheduling, in the log beside its timing
            preamble += ((record.EVENT_MESSAGE, f"loop thread: SCHED_FIFO {rt.PRIORITY_LOOP}" if granted
                          else "loop thread: SCHED_FIFO not permitted; default scheduler"),)  # fmt: skip
        setup = TrialSetup(
            p, t, devices.arm, devices.sensor, devices.clock, log,
            valve_transform(t.valve.position_m, t.valve.rpy_deg), sensor_mount(p),
            stop_requested=stop_requested, stop_reason=stop_reason, confirm=confirm,
            on_tick=devices.on_tick, preamble=preamble,
        )  # fmt: skip
        return run_trial(setup)


def run_sim_trial(
    protocol: Protocol, trial: Trial, out_dir: str, realtime: bool = False, *, physics: str = "spring"
) -> TrialResult:
    """One trial on the simulated drivers, outside any session (no prompts, nothing journaled)."""
    clock = MonotonicClock() if realtime else SimClock()
    d = build_sim(protocol, trial, clock, physics=physics)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    job = TrialJob(protocol, trial, str(out_dir), trial_meta(protocol, trial, "sim"))
    return execute_trial(job, TrialDevices(d.arm, d.sensor, clock, world=d.world),
                         stop_requested=lambda: False, stop_reason=None, confirm=None)  # fmt: skip


_WORKER_STOP: Any = None  # the pool's shared stop event, in a worker process


def _worker_init(stop_event: Any, parent_pid: int, close_fds: tuple[int, ...]) -> None:
    global _WORKER_STOP
    die_with_parent(parent_pid)
    ignore_in_worker()
    for fd in close_fds:  # the session lock, inherited by fork: it must be the parent's alone
        with contextlib.suppress(OSError):
            os.close(fd)
    _WORKER_STOP = stop_event


def _worker_stop_requested() -> bool:
    return _WORKER_STOP is not None and _WORKER_STOP.is_set()


def _pool_trial(job: TrialJob) -> TrialResult:
    """A trial in a pool worker: simulated devices on the simulated clock, prompts answered yes."""
    operator = AutoOperator(Journal(Path(job.journal_path)) if job.journal_path else None)
    return execute_trial(
        job,
        SimRig(job.protocol, physics=job.physics, physics_params=job.physics_params or None).trial_devices(job.trial),
        stop_requested=_worker_stop_requested,
        stop_reason=lambda: "interrupted by the operator (the session was asked to stop)",
        confirm=lambda text: operator.ask(job.trial.trial_id, GRASP, text),
    )  # fmt: skip


class _Inline:
    """Runs each trial in this process, synchronously: any rig, interactive prompts, real-time signals."""

    def __init__(self, run_one: Callable[[TrialJob], TrialResult]) -> None:
        self.run_one = run_one

    def submit(self, job: TrialJob) -> Future:
        fut: Future = Future()
        fut.set_result(self.run_one(job))
        return fut

    def wait(self, running: Iterable[Future]) -> set[Future]:
        return set(running)

    def request_stop(self) -> None:
        pass

    def kill(self) -> None:
        pass

    def shutdown(self) -> None:
        pass


class _Pool:
    """`jobs` worker processes for the unattended dry run; they ignore signals, poll `stop_event`, die with
    this process and close `close_fds` (this process's, inherited when they are forked)."""

    def __init__(self, jobs: int, close_fds: Iterable[int] = ()) -> None:
        ctx = mp.get_context()
        self.stop_event = ctx.Event()
        inherited = tuple(close_fds) if ctx.get_start_method() == "fork" else ()
        self.pool = ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=_worker_init,
                                        initargs=(self.stop_event, os.getpid(), inherited))  # fmt: skip

    def submit(self, job: TrialJob) -> Future:
        return self.pool.submit(_pool_trial, job)

    def wait(self, running: Iterable[Future]) -> set[Future]:
        done, _ = wait(list(running), timeout=0.1, return_when=FIRST_COMPLETED)  # short: the stop is polled
        return done

    def request_stop(self) -> None:
        self.stop_event.set()  # from ordinary code, never inside the signal handler

    def kill(self) -> None:
        """A second interrupt: the workers (simulated devices only) are killed; their .part logs stay."""
        self.stop_event.set()
        for child in mp.active_children():  # this process's only multiprocessing children are the workers
            child.kill()
        self.pool.shutdown(wait=False, cancel_futures=True)

    def shutdown(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=True)


@dataclass
class SessionObserver:
    """What the CLI shows as the session runs (library code does not print)."""

    started: Callable[[Trial, int], None] = lambda trial, attempt: None
    finished: Callable[[TrialResult], None] = lambda result: None
    note: Callable[[str], None] = lambda text: None


@dataclass
class _LoopState:
    queue: deque[Trial]
    running: dict[Future, Trial] = field(default_factory=dict)
    last_valve: str | None = None
    trip: TrialResult | None = None  # a trial that did not finish: pause for it before the next one


@dataclass
class SessionOutcome:
    results: list[TrialResult] = field(default_factory=list)
    stopped: str = ""  # why the session stopped before its last trial; "" when it ran them all
    interrupted: bool = False  # a signal stopped it


def runs_in_pool(spec: RigSpec, jobs: int, n_trials: int, *, unattended: bool) -> bool:
    """Whether a session's trials run in a pool of worker processes: only where nothing is real (simulated
    devices, simulated clock, prompts answered yes), with more than one job and trial."""
    return (jobs > 1 and n_trials > 1 and unattended and spec.driver == "sim" and spec.sensor == "sim"
            and not spec.wall_clock)  # fmt: skip


class SessionRunner:
    """Runs trials of a session on a rig: prompts, journal, pauses after trips, interruption."""

    def __init__(
        self,
        session: Session,
        protocol: Protocol,
        rig: Rig,
        operator: Operator,
        *,
        stop: Any = None,
        jobs: int = 1,
        observer: SessionObserver | None = None,
        on_log: Callable[[Any, dict[str, object]], None] | None = None,
    ) -> None:
        self.session = session
        self.protocol = protocol
        self.rig = rig
        self.operator = operator
        self.stop = stop if stop is not None else NoInterrupts()
        self.jobs = max(1, jobs)
        self.observer = observer or SessionObserver()
        self.on_log = on_log  # the live view: its server is this process's, so the trials run here
        self._inflight: dict[str, Trial] = {}
        self._devices_meta: dict[str, str] | None = None

    # -- the loop -----------------------------------------------------------------------------
    def run(self, trials: list[Trial], *, command: str = "run") -> SessionOutcome:
        """Run `trials` in order; returns when they ran, the operator or the rig stopped the session, or a
        first signal asked to stop. A second signal raises (KeyboardInterrupt) once the journal says so."""
        executor: Any = self._executor(trials)
        out = SessionOutcome()
        st = _LoopState(deque(trials))
        try:
            self.session.journal.append("", SESSION_STARTED, command=command, pid=os.getpid(), jobs=self.jobs,
                                        trials=[t.trial_id for t in trials], rig=self.session.spec.to_json(),
                                        **provenance())  # fmt: skip
            while st.queue or st.running:
                if self.stop.requested and not out.stopped:
                    out.stopped, out.interrupted = self.stop.reason(), True
                    executor.request_stop()
                if not out.stopped:
                    out.stopped = self._submit_ready(st, executor)
                if not st.running:
                    if self.stop.requested and not out.stopped:
                        continue  # the top of the loop records the interrupt
                    break
                for fut in executor.wait(st.running):
                    self._done(st, fut, out)
        except KeyboardInterrupt as exc:
            self._stopped_at_once(executor, exc)
            raise
        finally:
            executor.shutdown()
        if self.stop.requested:  # a signal, also one that ended a prompt with "no": the interrupt is the reason
            out.stopped, out.interrupted = self.stop.reason(), True
        order = {t.trial_id: i for i, t in enumerate(trials)}
        out.results.sort(key=lambda r: order[r.trial_id])
        self.session.journal.append("", SESSION_STOPPED, out.stopped or _all_ran(out.results),
                                    interrupted=out.interrupted)  # fmt: skip
        return out

    def _submit_ready(self, st: _LoopState, executor: Any) -> str:
        """Start trials while there is room; "" or why the session must stop."""
        while st.queue and len(st.running) < self.jobs:
            t = st.queue[0]
            new_valve = t.valve.name != st.last_valve
            # A prompt waits for the running trials: the person acts on an idle rig. In the unattended dry
            # run (a pool of simulated rigs, prompts answered by AutoOperator) nobody moves a valve, so the
            # next valve's trials start as soon as a worker is free.
            if (st.trip is not None or (new_valve and not isinstance(executor, _Pool))) and st.running:
                return ""
            preamble: list[tuple[str, str]] = []  # prompts before the log opens: written first in it
            if st.trip is not None:
                trip, st.trip = st.trip, None
                text, answer = self._pause(trip)
                if not answer.yes:
                    return f"stopped by the operator after {trip.trial_id} {trip.status} ({answer.note})"
                preamble.append((record.EVENT_PROMPT, f"{text} answer: {answer.note}"))
            stopped = self._not_ready()
            if stopped:
                return stopped
            if new_valve:
                text, answer = self._ask_valve(t)
                if not answer.yes:
                    return f"the valve was not confirmed at position {t.valve.name} ({answer.note})"
                preamble.append((record.EVENT_PROMPT, f"{text} answer: {answer.note}"))
                st.last_valve = t.valve.name
            if self.stop.requested:
                return ""  # asked to stop while a prompt waited: the loop records it
            st.queue.popleft()
            st.running[executor.submit(self._prepare(t, tuple(preamble)))] = t
        return ""

    def _done(self, st: _LoopState, fut: Future, out: SessionOutcome) -> None:
        r = self._collect(fut, st.running.pop(fut))
        out.results.append(r)
        if r.status == FINISHED or self.stop.requested or not (st.queue or st.running):
            return
        if self.protocol.safety.on_trip == "pause":
            st.trip = st.trip or r
        else:
            self.observer.note(f"{r.trial_id} {r.status}; safety.on_trip = continue: moving on")

    def _stopped_at_once(self, executor: Any, exc: BaseException) -> None:
        """A second signal: what was running is failed in the journal (its log closed or left as .part)."""
        executor.kill()
        name = self.stop.name
        why = f"stopped at once by a second signal (after {name})" if name else type(exc).__name__
        for tid in list(self._inflight):
            self.session.journal.append(tid, FAILED, why, path="")
        self._inflight.clear()
        self.session.journal.append("", SESSION_STOPPED, why, interrupted=True)

    def _executor(self, trials: list[Trial]) -> Any:
        parallel = self.on_log is None and runs_in_pool(self.session.spec, self.jobs, len(trials),
                                                        unattended=isinstance(self.operator, AutoOperator))  # fmt: skip
        if not parallel:
            self.jobs = 1
            return _Inline(self._run_inline)
        asked, cores = self.jobs, usable_cores()
        self.jobs = min(asked, len(trials), cores)  # a worker more than the trials or the cores only waits
        if asked > cores:
            self.observer.note(f"{asked} jobs asked: {self.jobs} worker processes (this host gives it {cores} cores)")
        lock = self.session.lock.fileno if self.session.lock is not None else None
        return _Pool(self.jobs, close_fds=() if lock is None else (lock,))

    # -- prompts ------------------------------------------------------------------------------
    def _ask_valve(self, t: Trial) -> tuple[str, Answer]:
        v = t.valve
        x, y, z = v.position_m
        r, p, w = v.rpy_deg
        text = (f"Put the valve at position {v.name} (x {x:.3f}, y {y:.3f}, z {z:.3f} m; rpy {r:g}, {p:g}, {w:g}°) "
                f"for trial {t.trial_id}. Is it there?")  # fmt: skip
        return text, self.operator.ask(t.trial_id, VALVE_POSITION, text)

    def _pause(self, r: TrialResult) -> tuple[str, Answer]:
        text = (f"Trial {r.trial_id} {r.status}: {r.reason}. The arm is stopped. Check the rig; "
                "go on with the next trial?")  # fmt: skip
        return text, self.operator.ask(r.trial_id, SAFETY_PAUSE, text)

    def _not_ready(self) -> str:
        try:
            self.rig.check_ready()
        except RigNotReady as exc:
            return str(exc)
        return ""

    # -- one trial ----------------------------------------------------------------------------
    def _prepare(self, t: Trial, preamble: tuple[tuple[str, str], ...]) -> TrialJob:
        s = self.session
        for src, dst in move_aside(s.directory, t.trial_id):
            s.journal.append("", MOVED_ASIDE, f"{src} → {dst}", trial=t.trial_id, **{"from": src, "to": dst})
        attempt = trial_states(s.journal.entries()).get(t.trial_id, TrialState(t.trial_id)).attempts + 1
        if self._devices_meta is None:
            self._devices_meta = self.rig.describe()
        meta = trial_meta(self.protocol, t, self.rig.driver, **provenance(), session=s.name, attempt=attempt,
                          sensor=self.rig.sensor_kind, **self._devices_meta)  # fmt: skip
        s.journal.append(t.trial_id, STARTED, attempt=attempt)
        self._inflight[t.trial_id] = t
        self.observer.started(t, attempt)
        spec = s.spec
        return TrialJob(self.protocol, t, str(s.directory), meta, preamble, str(s.journal.path),
                        physics=spec.physics, physics_params=spec.physics_params)  # fmt: skip

    def _run_inline(self, job: TrialJob) -> TrialResult:
        t = job.trial
        path = Path(job.out_dir) / f"{t.trial_id}.mcap"
        try:
            devices = self.rig.trial_devices(t)
            return execute_trial(
                job, devices, stop_requested=self.stop, stop_reason=self.stop.reason,
                confirm=lambda text: self.operator.ask(t.trial_id, GRASP, text), on_log=self.on_log,
            )  # fmt: skip
        except Exception as exc:  # run_trial already stopped the arm and closed the log as failed
            _log.debug("%s failed:", t.trial_id, exc_info=exc)  # the traceback, for `--debug`
            return TrialResult(
                t.trial_id, FAILED, f"{type(exc).__name__}: {exc}", path=str(path) if path.exists() else ""
            )

    def _collect(self, fut: Future, t: Trial) -> TrialResult:
        try:
            r = fut.result()
        except Exception as exc:  # a worker that died or raised; its trial code stopped its arm
            _log.debug("%s failed:", t.trial_id, exc_info=exc)  # the traceback (the worker's within it), for --debug
            path = Path(self.session.directory) / f"{t.trial_id}.mcap"
            r = TrialResult(t.trial_id, FAILED, f"{type(exc).__name__}: {exc}", path=str(path) if path.exists() else "")
        self._inflight.pop(t.trial_id, None)
        self.session.journal.append(
            r.trial_id, r.status, r.reason, path=Path(r.path).name if r.path else "", ticks=r.ticks,
            duration_s=round(r.duration_s, 6),
        )  # fmt: skip
        self.observer.finished(r)
        return r


def usable_cores() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return os.cpu_count() or 1


def _all_ran(results: list[TrialResult]) -> str:
    """session_stopped's reason when no trial was left to run: how many finished, and how the rest ended."""
    done = sum(r.status == FINISHED for r in results)
    if done == len(results):
        return "every trial finished"
    rest = Counter(r.status for r in results if r.status != FINISHED)
    return f"no trial left to run: {done} of {len(results)} finished (" + ", ".join(
        f"{n} {status}" for status, n in sorted(rest.items())) + ")"  # fmt: skip
