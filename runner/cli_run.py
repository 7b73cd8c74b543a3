"""`valve run`: run a protocol's trials, on simulated drivers (--sim) or the lab's hardware."""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from protocols.schema import ProtocolError, load_protocol
from runner.session import SessionError, create_session, run_sim_session
from runner.trial import FINISHED, TrialResult
from runner.ui import console, error


def _default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def run(
    protocol_path: Path = typer.Argument(..., metavar="PROTOCOL", help="Protocol file (TOML)."),
    out: Path = typer.Option(Path("runs/latest"), "--out", help="Session directory (new or empty)."),
    sim: bool = typer.Option(False, "--sim", help="Run on the simulated drivers (the dry run)."),
    realtime: bool = typer.Option(False, "--realtime", help="Run the loop on the wall clock, not simulated time."),
    limit: int = typer.Option(0, "--limit", min=0, help="Only the first N trials (0 = all)."),
    overrides: list[str] = typer.Option([], "--set", help="Override a protocol value: dotted.key=value."),
    jobs: int = typer.Option(0, "--jobs", min=0, help="Simulated trials run in parallel (0 = one per core, ≤ 2)."),
    yes: bool = typer.Option(False, "--yes", "-y", help="Answer yes to confirmations and operator prompts."),
) -> None:
    """Run every trial of PROTOCOL, one MCAP log per trial under --out."""
    try:
        protocol = load_protocol(protocol_path, overrides)
    except ProtocolError as exc:
        error(str(exc))
        raise typer.Exit(2) from None
    if not sim:
        error(
            "the hardware run needs the Kortex and Net F/T drivers wired into the session, "
            "which is not available yet; use --sim for the dry run."
        )
        raise typer.Exit(2)
    trials = protocol.trials()
    if limit:
        trials = trials[:limit]
    try:
        journal = create_session(out, protocol, driver="sim")
    except (SessionError, OSError) as exc:
        error(str(exc))
        raise typer.Exit(2) from None
    jobs = jobs or _default_jobs()
    sim_total = len(trials) * protocol.controller.duration_s
    console.print(
        f"[bold]{protocol.name}[/]: {len(trials)} trials, {protocol.controller.rate_hz} Hz, "
        f"≤ {protocol.controller.duration_s:g} s of correction each → {out}"
        + ("" if realtime else f" (simulated clock, {jobs} process{'es' if jobs > 1 else ''})")
    )
    results: list[TrialResult] = []
    wall0 = time.perf_counter()
    with Progress(
        TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
        TimeElapsedColumn(), console=console, transient=False,
    ) as progress:  # fmt: skip
        task = progress.add_task("trials", total=len(trials))

        def on_result(r: TrialResult) -> None:
            results.append(r)
            style = "green" if r.status == FINISHED else "red"
            progress.update(task, advance=1, description=f"[{style}]{r.trial_id}[/] {r.status}")

        try:
            ordered = run_sim_session(protocol, trials, out, journal, jobs=jobs, realtime=realtime, on_result=on_result)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted:[/] the arm is stopped and every finished log is kept.")
            raise typer.Exit(130) from None
    wall = time.perf_counter() - wall0
    _print_summary(ordered)
    simulated = sum(r.duration_s for r in ordered)
    if not realtime and wall > 0:
        console.print(
            f"simulated {simulated:.0f} s in {wall:.1f} s of wall time: "
            f"[bold]{simulated / wall:.0f}×[/] real time ({sim_total:.0f} s of correction budget)"
        )
    bad = [r for r in ordered if r.status != FINISHED]
    if bad:
        console.print(f"[red]{len(bad)} trial(s) did not finish[/]: " + ", ".join(r.trial_id for r in bad))
        raise typer.Exit(1)


def _fmt(v: float | None, spec: str) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def _print_summary(results: list[TrialResult]) -> None:
    table = Table(title="Trials", show_lines=False)
    for col in ("trial", "status", "final ‖n‖", "tilt x (°)", "tilt y (°)", "‖τxy‖ (N·m)", "converged (s)", "note"):
        table.add_column(col, justify="left" if col in ("trial", "status", "note") else "right")
    for r in results:
        table.add_row(
            r.trial_id,
            "[green]finished[/]" if r.status == FINISHED else f"[red]{r.status}[/]",
            _fmt(r.final_n, ".5f"),
            _fmt(r.final_tilt_x_deg, "+.3f"),
            _fmt(r.final_tilt_y_deg, "+.3f"),
            _fmt(r.final_tau_radius_nm, ".2e"),
            _fmt(r.convergence_time_s, ".1f"),
            r.reason,
        )
    console.print(table)


def register(app: typer.Typer) -> None:
    app.command(name="run")(run)
