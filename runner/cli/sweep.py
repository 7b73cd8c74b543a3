"""`valve sweep SPEC --out DIR [--workers N] [--scheduler ADDRESS] [--engine batch|trial] [--resume]`.

Simulation only, so it asks nothing. A bad spec is refused with its file, axis and value before anything
runs (exit 2); an interrupted sweep keeps every finished batch and says how to resume it (exit 1).
docs/sweep.md has the spec format, the engines, the files and the cluster setup.
"""

from __future__ import annotations

import math
import signal
from pathlib import Path

import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from runner.cli.ui import console, error

EXIT_INCOMPLETE, EXIT_BAD_INPUT = 1, 2


def sweep(
    spec_path: Path = typer.Argument(
        ..., metavar="SPEC", help="The sweep spec (TOML; docs/sweep.md), or a shipped one's name (tilt-map)."
    ),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for results.parquet, sweep.json, summary.md."),
    workers: int | None = typer.Option(None, "--workers", min=1, help="Local worker processes (default: the cores)."),
    scheduler: str | None = typer.Option(
        None, "--scheduler", metavar="ADDRESS", help="A Dask scheduler (tcp://HOST:PORT): run the batches there."
    ),
    engine: str = typer.Option("batch", "--engine", help="batch (N conditions as arrays) or trial (the dry run)."),
    resume: bool = typer.Option(False, "--resume", help="Run only the batches DIR lacks (the same spec)."),
    keep_logs: bool = typer.Option(False, "--keep-logs", help="--engine trial: keep each condition's log in DIR/logs."),
) -> None:
    """Run a protocol over many simulated conditions: a grid or a sampled design of its parameters."""
    from runner.studies.sweep.engine import FAST_HINT, EngineError, kernel_available, kernel_name
    from runner.studies.sweep.executor import ClusterError, require_cluster_extra
    from runner.studies.sweep.results import ResultsError
    from runner.studies.sweep.run import ENGINES, SweepObserver, run_sweep
    from runner.studies.sweep.spec import SpecError, load_spec, resolve_spec

    if engine not in ENGINES:
        raise typer.BadParameter(f"must be one of {', '.join(ENGINES)}, got {engine!r}", param_hint="--engine")
    if keep_logs and engine != "trial":
        raise typer.BadParameter("only --engine trial writes logs", param_hint="--keep-logs")
    try:
        if scheduler:
            require_cluster_extra()
            if workers is not None:
                console.print("[yellow]note:[/] --workers is the local pool's; the cluster's workers run the batches")
        spec_path = resolve_spec(spec_path)
        spec = load_spec(spec_path)
    except (SpecError, ClusterError) as exc:
        error(escape(str(exc)))
        raise typer.Exit(EXIT_BAD_INPUT) from None

    progress = Progress(TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
                        TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=True,
                        disable=not console.is_terminal)  # fmt: skip
    task = progress.add_task("batches", total=None)

    def planned(conditions: int, batches: int, todo: int) -> None:
        todo_text = f", {todo} to run" if todo != batches else ""
        ticks = f", {'compiled' if kernel_name() == 'numba' else 'numpy'} ticks" if engine == "batch" else ""
        console.print(f"{spec.name}: {conditions} conditions in {batches} batches of ≤ {spec.batch_size}{todo_text} "
                      f"(engine {engine}{ticks})", highlight=False)  # fmt: skip
        if engine == "batch" and not scheduler and not kernel_available():
            console.print(f"[yellow]note:[/] {escape(FAST_HINT)}", highlight=False)
        progress.update(task, total=batches, completed=batches - todo)

    def batch_done(batch: int, done: int, total: int) -> None:
        progress.update(task, completed=done)

    previous = signal.signal(signal.SIGTERM, _terminate)  # a SIGTERM stops as Ctrl-C does: workers too
    try:
        with progress:
            outcome = run_sweep(spec, out, engine_name=engine, workers=workers, scheduler=scheduler, resume=resume,
                                keep_logs=keep_logs, observer=SweepObserver(planned, batch_done))  # fmt: skip
    except (SpecError, EngineError, ResultsError) as exc:
        error(escape(str(exc)))
        raise typer.Exit(EXIT_BAD_INPUT) from None
    except ClusterError as exc:
        error(escape(str(exc)) + f"; the finished batches are in {escape(str(out))}: `valve sweep ... --resume`")
        raise typer.Exit(EXIT_INCOMPLETE) from None
    except KeyboardInterrupt:
        error(f"interrupted: the finished batches are in {escape(str(out / 'parts'))}; continue with "
              f"`valve sweep {escape(str(spec_path))} --out {escape(str(out))} --resume`")  # fmt: skip
        raise typer.Exit(EXIT_INCOMPLETE) from None
    finally:
        signal.signal(signal.SIGTERM, previous)
    table = Table(title=f"Sweep {escape(spec.name)}", show_lines=False)
    table.add_column("outcome")
    table.add_column("conditions", justify="right")
    for name, k in outcome.counts.items():
        table.add_row(name.replace("_", " "), str(k))
    console.print(table)
    rate = outcome.sim_s / outcome.wall_s if outcome.wall_s > 0 else math.nan
    console.print(f"{outcome.conditions} conditions, {outcome.ran_batches} of {outcome.batches} batches run here; "
                  f"{outcome.wall_s:.1f} s of wall time for {outcome.sim_s:.0f} s of simulated correction "
                  f"({rate:.0f}× real time)", highlight=False)  # fmt: skip
    console.print(f"wrote {escape(str(out / 'results.parquet'))}, sweep.json, summary.md"
                  + (f" and {len(outcome.figures)} figure(s)" if outcome.figures else ""), highlight=False)  # fmt: skip


def _terminate(signum, frame) -> None:
    raise KeyboardInterrupt


def cluster_client(scheduler: str | None, code: int = EXIT_BAD_INPUT):
    """A Dask client of `scheduler` (None without one); without the cluster extra, or when the scheduler does not
    answer, an error line and exit `code` (`valve analyze --scheduler` shares it)."""
    if not scheduler:
        return None
    from runner.studies.sweep.executor import ClusterError, connect

    try:
        return connect(scheduler)
    except ClusterError as exc:
        error(escape(str(exc)))
        raise typer.Exit(code) from None


def register(app: typer.Typer) -> None:
    app.command("sweep")(sweep)
