"""The session journal: append-only JSON lines, each fsynced before `append` returns.

One line per event, `{"utc", "trial_id", "state", "reason", ...}`. A line with a `trial_id` is a state
change of that trial (`TRIAL_STATES`); the other lines record what happened around the trials (prompts and
their answers, files moved aside, the session starting and stopping) with `trial_id` "" and, where one
trial is concerned, its id in `trial`. A trial's state is its last state line; `valve resume` re-runs
every planned trial whose state is not "finished".

Lines are appended with O_APPEND in one write each, so the pool's worker processes may append too.

Reading never stops at a bad line: a line that cannot be used (not UTF-8, not JSON, not an object, a
known key that is not a string) is skipped and returned as a `Damage` naming its line, so every reader
can say so. The last line cut by a crash mid-write is `torn`. The next append starts on a new line, so it
never damages a second one, after a `torn_line` line naming it: the journal keeps saying that the damaged
line is a crash's (a warning), not something else's (which `valve resume` refuses).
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
TORN_LINE = "torn_line"  # trial_id "": the line `line` before it was cut short by a crash mid-write


def utc_now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


_TEXT_KEYS = ("utc", "trial_id", "state", "reason", "path", "trial", "kind", "answer", "valve", "case")


@dataclass(frozen=True)
class Damage:
    """A journal line that was skipped, and why."""

    line: int  # 1-based
    reason: str
    torn: bool = False  # the file's last line, without its newline: cut short by a crash mid-write

    def describe(self, path: Path) -> str:
        return f"{path} line {self.line}: {self.reason}"


def _parse_line(raw: bytes) -> dict | str:
    """The line's object, or why it cannot be used."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"not UTF-8 text (byte 0x{raw[exc.start]:02x} at column {exc.start + 1})"
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        return f"not JSON ({exc.msg} at column {exc.colno})"
    if not isinstance(value, dict):
        return f"not a JSON object ({json.dumps(value)[:40]})"
    for key in _TEXT_KEYS:
        if key in value and not isinstance(value[key], str):
            return f"{key} is not a string ({json.dumps(value[key])[:40]})"
    return value


class Journal:
    """Append-only JSON lines, each fsynced before the call returns: a crash loses nothing written."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)

    def append(self, trial_id: str, state: str, reason: str = "", **extra: object) -> None:
        line = json.dumps({"utc": utc_now(), "trial_id": trial_id, "state": state, "reason": reason, **extra})
        data = (line + "\n").encode("utf-8")
        fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)  # read: its last byte
        try:
            size = os.fstat(fd).st_size
            if size and os.pread(fd, 1, size - 1) != b"\n":  # a torn last line: do not join it; say so
                n = os.pread(fd, size, 0).count(b"\n") + 1
                torn = {"utc": utc_now(), "trial_id": "", "state": TORN_LINE, "line": n,
                        "reason": f"line {n} was cut short by a crash mid-write"}  # fmt: skip
                data = b"\n" + (json.dumps(torn) + "\n").encode("utf-8") + data
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)

    def read(self) -> tuple[list[dict], list[Damage]]:
        """The usable lines' objects, in order, and the lines that were skipped (OSError if unreadable)."""
        if not self.path.exists():
            return [], []
        data = self.path.read_bytes()
        lines = data.split(b"\n")
        out: list[dict] = []
        damage: list[Damage] = []
        torn_lines = set()
        for n, raw in enumerate(lines, 1):
            if not raw.strip():
                continue
            parsed = _parse_line(raw)
            if isinstance(parsed, dict):
                out.append(parsed)
                if parsed.get("state") == TORN_LINE and isinstance(parsed.get("line"), int):
                    torn_lines.add(parsed["line"])
            else:
                damage.append(Damage(n, parsed))
        last = len(lines)  # after the last newline: a write the crash cut short, if anything
        damage = [Damage(d.line, f"torn: cut short by a crash mid-write ({d.reason})", torn=True)
                  if d.line == last or d.line in torn_lines else d for d in damage]  # fmt: skip
        return out, damage

    def entries(self) -> list[dict]:
        return self.read()[0]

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
