"""Terminal output for the CLI (library code never prints; the commands render through this)."""

from __future__ import annotations

import shutil

from rich.console import Console

# Wide enough for the trial tables when the output is a pipe or a CI log (rich assumes 80 there).
console = Console(width=max(120, shutil.get_terminal_size((120, 40)).columns))


def error(message: str) -> None:
    """An error line, never wrapped (so it stays greppable and copy-pastable)."""
    console.print(f"[red]error:[/] {message}", soft_wrap=True, highlight=False)
