"""The `valve` command's table of commands: each built from its own module, and only that one imported."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from runner.cli import COMMANDS, registered

ROOT = Path(__file__).resolve().parents[1]


def test_every_command_is_listed_under_the_module_that_registers_it() -> None:
    for module in set(COMMANDS.values()) - {""}:
        names = set(registered(module).commands)
        assert names == {name for name, m in COMMANDS.items() if m == module}, module


def test_a_command_imports_its_module_and_not_the_others() -> None:
    code = ("import sys\nfrom typer.main import get_command\nfrom runner.cli import app\n"
            "assert get_command(app).get_command(None, 'sweep') is not None\n"
            "loaded = {m for m in sys.modules if m.startswith('runner.cli.')}\n"
            "assert loaded == {'runner.cli.sweep', 'runner.cli.ui'}, sorted(loaded)")  # fmt: skip
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)
