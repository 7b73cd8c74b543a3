"""The `valve` command: the front door for the three jobs (run, analyze, dry run)."""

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


@app.command()
def version() -> None:
    """Print the software version."""
    from runner import __version__

    typer.echo(__version__)


from runner import (  # noqa: E402
    cli_admittance,
    cli_analysis,
    cli_bench,
    cli_kortex,
    cli_netft,
    cli_physics,
    cli_run,
    cli_session,
)

cli_run.register(app)
cli_session.register(app)
cli_analysis.register(app)
cli_netft.register(app)
cli_kortex.register(app)
cli_admittance.register(app)
cli_physics.register(app)
cli_bench.register(app)


def main() -> None:
    app()
