"""The `valve` command: the front door for the three jobs (run, analyze, dry run).

One module per command group: run (run, plan, protocols), session (resume, status, recover), analysis (analyze,
inspect), replay, live (replay-live, and run's --live options with panel.py), sweep, bench; then the groups: robot
(the Gen3), netft (the sensor), sim (simulation tools), admittance. Each adds its commands with `register(app)`;
`COMMANDS` names each command's module, in the order of `valve --help`. A module is imported when one of its
commands is looked up, so that a command does not import the libraries of all the others (half a second of
`valve sweep`'s start).
"""

from __future__ import annotations

import functools
import gc
import importlib
from collections.abc import Iterator, Mapping

import typer
from typer.core import TyperGroup

# Each command's module in runner.cli ("" for the commands of this one), in the order of `valve --help`.
COMMANDS = {
    "run": "run", "plan": "run", "protocols": "run", "resume": "session", "status": "session", "recover": "session",
    "analyze": "analysis", "inspect": "analysis", "replay": "replay", "replay-live": "live", "sweep": "sweep",
    "bench": "bench", "version": "", "sim-netft": "netft", "netft-read": "netft", "robot": "robot", "arm": "robot",
    "netft": "netft", "sim": "sim", "admittance": "admittance",
}  # fmt: skip


@functools.cache
def registered(module: str) -> TyperGroup:
    """The commands of runner.cli.`module` as a click group, as its `register` adds them (imported and built on
    the first call, once however many of its commands are looked up)."""
    commands = typer.Typer()
    importlib.import_module(f"runner.cli.{module}").register(commands)
    return typer.main.get_group(commands)


class _Commands(Mapping):
    """`valve`'s commands by name, in the order of COMMANDS; one of another module is built when looked up."""

    def __init__(self, here: Mapping) -> None:
        self.here = here

    def __iter__(self) -> Iterator[str]:
        return iter(COMMANDS)

    def __len__(self) -> int:
        return len(COMMANDS)

    def __getitem__(self, name: str):
        module = COMMANDS[name]
        return registered(module).commands[name] if module else self.here[name]


class _Group(TyperGroup):
    def __init__(self, *, commands: Mapping | None = None, **kwargs) -> None:
        super().__init__(commands=_Commands(commands or {}), **kwargs)


app = typer.Typer(
    name="valve",
    help="Robotic valve turning with reaction-torque feedback: run trials, analyse logs, dry-run in simulation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
    cls=_Group,
)


@app.callback()
def _root() -> None:
    """Robotic valve turning with reaction-torque feedback."""


@app.command()
def version() -> None:
    """Print the software version."""
    from runner import __version__

    typer.echo(__version__)


def main() -> None:
    try:
        app()
    finally:
        # The process ends here: its last collections need not walk every object of numpy, pandas,
        # matplotlib... (0.3 s of a sweep's exit). What must run at exit is atexit's, which still runs.
        gc.freeze()
