"""The `valve` command: the front door for the three jobs (run, analyze, dry run).

One module per command group: run (run, plan), session (resume, status, recover), analysis (analyze, inspect),
robot (the Gen3), netft (the sensor), sim (simulation tools), admittance, bench. Each adds its commands with
`register(app)`; the order here is the order of `valve --help`.
"""

from __future__ import annotations

import typer

app = typer.Typer(
    name="valve",
    help="Robotic valve turning with reaction-torque feedback: run trials, analyse logs, dry-run in simulation.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


@app.callback()
def _root() -> None:
    """Robotic valve turning with reaction-torque feedback."""


from runner.cli import (  # noqa: E402
    admittance,
    analysis,
    bench,
    live,
    netft,
    replay,
    robot,
    run,
    session,
    sim,
    sweep,
)

run.register(app)
session.register(app)
analysis.register(app)
bench.register(app)
replay.register(app)


@app.command()
def version() -> None:
    """Print the software version."""
    from runner import __version__

    typer.echo(__version__)


robot.register(app)
netft.register(app)
sim.register(app)
admittance.register(app)
sweep.register(app)
live.register(app)


def main() -> None:
    app()
