"""A session: one run of a protocol into one directory.

Layout of DIR:
  session.json     what was run: protocol name, hash, driver, overrides, software version
  protocol.json    the resolved protocol (every default filled in), exactly what the hash covers
  journal.jsonl    append-only, fsynced: one line per trial state change (planned/started/finished/...)
  <trial_id>.mcap  one log per trial (written as .mcap.part, renamed when the trial ends)
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict
from pathlib import Path

from drivers.clock import MonotonicClock, SimClock
from protocols import record
from protocols.schema import Protocol, Trial
from runner import __version__
from runner.devices import build_sim
from runner.log import TrialLog
from runner.trial import FAILED, TrialResult, TrialSetup, run_trial, sensor_mount, valve_transform

SESSION_FILE = "session.json"
PROTOCOL_FILE = "protocol.json"
JOURNAL_FILE = "journal.jsonl"


class SessionError(RuntimeError):
    """The session directory cannot be used as asked (the message says why and what to do)."""


def _utc() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class Journal:
    """Append-only JSON lines, each fsynced before the call returns: a crash loses nothing written."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def append(self, trial_id: str, state: str, reason: str = "", **extra: object) -> None:
        line = json.dumps({"utc": _utc(), "trial_id": trial_id, "state": state, "reason": reason, **extra})
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())

    def entries(self) -> list[dict]:
        if not self.path.exists():
            return []
        out = []
        for line in self.path.read_text(encoding="utf-8").splitlines():
            if line.strip():
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:  # a torn last line from a crash: everything before it holds
                    continue
        return out


def create_session(out_dir: Path, protocol: Protocol, *, driver: str) -> Journal:
    out_dir = Path(out_dir)
    if (out_dir / SESSION_FILE).exists():
        raise SessionError(f"{out_dir} already holds a session: choose a new --out directory")
    if out_dir.exists() and any(out_dir.iterdir()):
        raise SessionError(f"{out_dir} is not empty: choose a new or empty --out directory")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / PROTOCOL_FILE).write_text(protocol.to_json() + "\n", encoding="utf-8")
    meta = {
        "protocol": protocol.name,
        "protocol_source": protocol.source,
        "protocol_sha256": protocol.sha256(),
        "overrides": list(protocol.overrides),
        "driver": driver,
        "software_version": __version__,
        "log_schema_version": record.LOG_SCHEMA_VERSION,
        "created_utc": _utc(),
    }
    (out_dir / SESSION_FILE).write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    return Journal(out_dir / JOURNAL_FILE)


def trial_meta(protocol: Protocol, trial: Trial, driver: str) -> dict[str, object]:
    return {
        **trial.meta(),
        "driver": driver,
        "rate_hz": protocol.controller.rate_hz,
        "software_version": __version__,
        "log_schema_version": record.LOG_SCHEMA_VERSION,
        "started_utc": _utc(),
    }


def run_sim_trial(protocol: Protocol, trial: Trial, out_dir: str, realtime: bool = False) -> TrialResult:
    """One trial on the simulated drivers (a process-pool worker in the dry run)."""
    clock = MonotonicClock() if realtime else SimClock()
    devices = build_sim(protocol, trial, clock)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    path = Path(out_dir) / f"{trial.trial_id}.mcap"
    with TrialLog(
        path,
        trial_meta=trial_meta(protocol, trial, "sim"),
        protocol_json=protocol.to_json(),
        protocol_sha256=protocol.sha256(),
    ) as log:
        setup = TrialSetup(
            protocol, trial, devices.arm, devices.sensor, clock, log,
            valve_transform(trial.valve.position_m, trial.valve.rpy_deg), sensor_mount(protocol),
        )  # fmt: skip
        return run_trial(setup)


def run_sim_session(
    protocol: Protocol,
    trials: Iterable[Trial],
    out_dir: Path,
    journal: Journal,
    *,
    jobs: int = 1,
    realtime: bool = False,
    on_result: Callable[[TrialResult], None] = lambda r: None,
) -> list[TrialResult]:
    """Run trials on simulated drivers, `jobs` at a time (each trial is independent and seeded)."""
    trials = list(trials)
    for t in trials:
        journal.append(t.trial_id, "planned")
    results: list[TrialResult] = []

    def record_result(r: TrialResult) -> None:
        journal.append(r.trial_id, r.status, r.reason, path=Path(r.path).name if r.path else "")
        results.append(r)
        on_result(r)

    if jobs <= 1 or realtime or len(trials) <= 1:
        for t in trials:
            journal.append(t.trial_id, "started")
            record_result(run_sim_trial(protocol, t, str(out_dir), realtime))
        return results
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        pending: dict[Future, Trial] = {}
        queue = list(trials)
        while queue or pending:
            while queue and len(pending) < jobs:
                t = queue.pop(0)
                journal.append(t.trial_id, "started")
                pending[pool.submit(run_sim_trial, protocol, t, str(out_dir))] = t
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                t = pending.pop(fut)
                try:
                    record_result(fut.result())
                except Exception as exc:  # the worker's trial code already stopped its arm
                    record_result(TrialResult(t.trial_id, FAILED, f"{type(exc).__name__}: {exc}"))
    order = {t.trial_id: i for i, t in enumerate(trials)}
    return sorted(results, key=lambda r: order[r.trial_id])


def result_row(r: TrialResult) -> dict:
    return asdict(r)
