"""Operator prompts: where the hardware needs a person (set the valve at a position, confirm the grasp, look
at the rig after a safety trip).

Every prompt is recorded in the session journal twice, when asked and when answered, so a crash while a
prompt waits shows in the journal; the trial writes it to its log's /events as well. `TerminalOperator`
reads a plain line from stdin (works over SSH, in tmux, through a pipe); the end of input or an interrupt
counts as "no", and a "no" always stops safely. `AutoOperator` answers yes without asking (`--yes` on the
dry run) and says so in the record. No printing here: the CLI hands the terminal operator its line reader.
"""

from __future__ import annotations

from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Protocol

from runner.lab.interrupt import NoInterrupts, PromptInterrupted
from runner.lab.journal import ANSWER, PROMPT, Journal

# Prompt kinds.
PLAN, VALVE_POSITION, GRASP, SAFETY_PAUSE = "plan", "valve_position", "grasp", "safety_pause"


@dataclass(frozen=True, slots=True)
class Answer:
    yes: bool
    note: str  # how it was answered: "yes", "no", "yes (--yes)", "no answer (end of input)", ...


class Operator(Protocol):
    def ask(self, trial_id: str, kind: str, text: str) -> Answer: ...


class _Stop(Protocol):
    def immediate(self) -> AbstractContextManager[None]: ...  # runner.lab.interrupt.Interrupts

    def reason(self) -> str: ...


class AutoOperator:
    """Answers yes to everything (unattended dry runs); picklable, so pool workers can use it."""

    def __init__(self, journal: Journal | None = None, note: str = "yes (--yes)") -> None:
        self.journal = journal
        self.note = note

    def ask(self, trial_id: str, kind: str, text: str) -> Answer:
        _journal(self.journal, trial_id, PROMPT, kind, text)
        answer = Answer(True, self.note)
        _journal(self.journal, trial_id, ANSWER, kind, text, answer)
        return answer


class TerminalOperator:
    """Asks on the terminal: `y`/`yes` is yes; anything else, an empty line, EOF or Ctrl-C is no."""

    def __init__(self, journal: Journal | None, read_line: Callable[[str], str], stop: _Stop | None = None) -> None:
        self.journal = journal
        self.read_line = read_line  # shows the prompt, returns the line typed; EOFError at the end of input
        self.stop = stop if stop is not None else NoInterrupts()

    def ask(self, trial_id: str, kind: str, text: str) -> Answer:
        _journal(self.journal, trial_id, PROMPT, kind, text)
        try:
            with self.stop.immediate():
                line = self.read_line(f"{text} [y/N] ").strip().lower()
            yes = line in ("y", "yes")
            answer = Answer(yes, "yes" if yes else "no" if line in ("n", "no", "") else f"no ({line!r})")
        except EOFError:
            answer = Answer(False, "no answer (end of input)")
        except PromptInterrupted:
            answer = Answer(False, self.stop.reason() or "interrupted")
        _journal(self.journal, trial_id, ANSWER, kind, text, answer)
        return answer


def _journal(
    journal: Journal | None, trial_id: str, state: str, kind: str, text: str, answer: Answer | None = None
) -> None:
    if journal is None:
        return
    # An event, not a state change of the trial: the trial goes in "trial", "trial_id" stays "".
    if answer is None:
        journal.append("", state, text, trial=trial_id, kind=kind)
    else:
        journal.append("", state, text, trial=trial_id, kind=kind, answer=answer.note, yes=answer.yes)
