"""The `valve` command: the front door for the three jobs (run, analyze, dry run).

One module per command group: run (run, plan, protocols), session (resume, status, recover), analysis (analyze,
inspect), replay, live (replay-live, and run's --live options with panel.py), sweep, bench; then the groups: robot
(the Gen3), netft (the sensor), sim (simulation tools), admittance. Each adds its commands with `register(app)`;
the order here is the order of `valve --help`.
"""

from __future__ import annotations

import gc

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

run.register(app)  # run, plan, protocols
session.register(app)  # resume, status, recover
analysis.register(app)  # analyze, inspect
replay.register(app)  # replay
live.register(app)  # replay-live
sweep.register(app)  # sweep
bench.register(app)  # bench


@app.command()
def version() -> None:
    """Print the software version."""
    from runner import __version__

    typer.echo(__version__)


robot.register(app)  # the groups, one per device and per job
netft.register(app)
sim.register(app)
admittance.register(app)


def main() -> None:
    try:
        app()
    finally:
        # The process ends here: its last collections need not walk every object of numpy, pandas,
        # matplotlib... (0.3 s of a sweep's exit). What must run at exit is atexit's, which still runs.
        gc.freeze()
