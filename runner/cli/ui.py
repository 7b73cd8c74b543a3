"""Terminal output for the CLI (library code never prints; the commands render through this)."""

from __future__ import annotations

import functools
import logging
import shutil
import traceback
from collections.abc import Callable
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape

# Wide enough for the trial tables when the output is a pipe or a CI log (rich assumes 80 there).
console = Console(width=max(120, shutil.get_terminal_size((120, 40)).columns))
# Notes that must not mix into a command's stdout (its --json output, say).
err_console = Console(stderr=True, width=console.width)


DEBUG = typer.Option(False, "--debug", help="On a failure, print the traceback too (on stderr).")
_debug = False


def set_debug(on: bool) -> None:
    """--debug for this command: tracebacks of the errors it reports in one line, and of a trial that failed."""
    global _debug
    _debug = on


def print_traceback(exc: BaseException) -> None:
    """The traceback of `exc` on stderr (stdout keeps the command's one error line)."""
    err_console.print(escape("".join(traceback.format_exception(exc))), highlight=False, soft_wrap=True)


def traceback_if_debug(exc: BaseException) -> None:
    """With --debug, the traceback of an error the command reports in one line."""
    if _debug:
        print_traceback(exc)


class DebugTracebacks(logging.Handler):
    """--debug's handler: the tracebacks the library logs at DEBUG (a trial that failed: runner.lab.session)."""

    def emit(self, rec: logging.LogRecord) -> None:
        if rec.exc_info and rec.exc_info[1] is not None:
            err_console.print(escape(rec.getMessage()), highlight=False, soft_wrap=True)
            print_traceback(rec.exc_info[1])


def error(message: str) -> None:
    """An error line, never wrapped (so it stays greppable and copy-pastable)."""
    console.print(f"[red]error:[/] {message}", soft_wrap=True, highlight=False)


def error_with_hint(text: str) -> None:
    """`text`'s first line as an error line, the rest (e.g. the install steps of a missing kortex_api) after it;
    plain text, escaped here."""
    first, _, hint = text.partition("\n")
    error(escape(first))
    if hint:
        console.print(escape(hint), soft_wrap=True, highlight=False)


def moved(old: str, new: str, command: Callable[..., Any]) -> Callable[..., Any]:
    """`command` under its old spelling: says where it went (on stderr), then runs it unchanged.

    Old spellings stay for one release as hidden aliases (issue 15); the wrapper keeps the signature, so
    typer builds the same options."""

    @functools.wraps(command)
    def alias(*args: Any, **kwargs: Any) -> Any:
        err_console.print(
            f"[yellow]note:[/] `valve {old}` is now `valve {new}`; the old name goes in the next release",
            soft_wrap=True,
            highlight=False,
        )
        return command(*args, **kwargs)

    return alias
