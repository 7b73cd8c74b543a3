"""The session journal: append-only JSON lines, each fsynced before `append` returns.

One line per event, `{"utc", "trial_id", "state", "reason", ...}`. A line with a `trial_id` is a state
change of that trial (`TRIAL_STATES`); the other lines record what happened around the trials (prompts and
their answers, files moved aside, the session starting and stopping) with `trial_id` "" and, where one
trial is concerned, its id in `trial`. A trial's state is its last state line; `valve resume` re-runs
every planned trial whose state is not "finished".

Lines are appended with O_APPEND in one write each, so the pool's worker processes may append too.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

PLANNED, STARTED, FINISHED, ABORTED, FAILED = "planned", "started", "finished", "aborted", "failed"
TRIAL_STATES = (PLANNED, STARTED, FINISHED, ABORTED, FAILED)
PROMPT, ANSWER = "prompt", "answer"  # an operator prompt asked, and its answer
MOVED_ASIDE = "moved_aside"  # a stale log of an earlier attempt renamed before a re-run
SESSION_STARTED, SESSION_STOPPED = "session_started", "session_stopped"  # trial_id ""


def utc_now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


class Journal:
    """Append-only JSON lines, each fsynced before the call returns: a crash loses nothing written."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def append(self, trial_id: str, state: str, reason: str = "", **extra: object) -> None:
        line = json.dumps({"utc": utc_now(), "trial_id": trial_id, "state": state, "reason": reason, **extra})
        data = (line + "\n").encode("utf-8")
        fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)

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

    def trial_states(self) -> dict[str, TrialState]:
        return trial_states(self.entries())


@dataclass
class TrialState:
    """What the journal says about one trial."""

    trial_id: str
    state: str = PLANNED
    reason: str = ""
    attempts: int = 0  # how many times it was started
    path: str = ""  # its log, when it ended
    prompts: list[str] = field(default_factory=list)

    @property
    def done(self) -> bool:
        return self.state == FINISHED


def trial_states(entries: list[dict]) -> dict[str, TrialState]:
    """Each trial's latest state, in the order the trials were planned."""
    states: dict[str, TrialState] = {}
    for e in entries:
        tid, state = e.get("trial_id", ""), e.get("state", "")
        if tid and state in TRIAL_STATES:
            st = states.setdefault(tid, TrialState(tid))
            st.attempts += state == STARTED
            st.state, st.reason = state, e.get("reason", "")
            st.path = e.get("path", "") if state not in (PLANNED, STARTED) else ""
        elif state == PROMPT and e.get("trial"):
            states.setdefault(e["trial"], TrialState(e["trial"])).prompts.append(e.get("reason", ""))
    return states
