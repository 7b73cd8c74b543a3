"""Terminal output for the CLI (library code never prints; the commands render through this)."""

from __future__ import annotations

import functools
import shutil
from collections.abc import Callable
from typing import Any

from rich.console import Console

# Wide enough for the trial tables when the output is a pipe or a CI log (rich assumes 80 there).
console = Console(width=max(120, shutil.get_terminal_size((120, 40)).columns))
# Notes that must not mix into a command's stdout (its --json output, say).
err_console = Console(stderr=True, width=console.width)


def error(message: str) -> None:
    """An error line, never wrapped (so it stays greppable and copy-pastable)."""
    console.print(f"[red]error:[/] {message}", soft_wrap=True, highlight=False)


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
