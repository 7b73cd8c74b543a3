"""`valve replay LOG… [--tolerance RAD_S] [--set key=value]… [--out DIR]`: today's code on each log's recorded inputs.

Without --set, a regression check: per log, the ticks compared and the largest joint-speed difference; exit 1 if a
log differs by more than the tolerance, naming the first differing tick, topic field and both values. With --set, a
what-if (another β, another admittance policy) on the same measurements, open loop, labelled as such; exit 0.
--out DIR writes each log's recomputed messages beside its own (an MCAP) and a figure (runner/replay/files.py).

Exit codes: 0 every log replayed (and, without --set, matched); 1 a log differs; 2 a log could not be replayed
(not a trial log, an unsupported record format, inputs missing: the message says which) or bad arguments.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from runner.cli import ui

EXIT_DIFFERS, EXIT_BAD_INPUT = 1, 2


def replay(
    logs: list[Path] = typer.Argument(..., help="Trial logs (*.mcap, *.mcap.part) or directories of them."),
    tolerance: float = typer.Option(
        1e-9, "--tolerance", metavar="RAD_S",
        help="Largest difference allowed between a logged and a recomputed joint speed, rad/s (the same number "
             "bounds every other compared field, in its own unit).",
    ),
    overrides: list[str] = typer.Option(
        [], "--set", metavar="KEY=VALUE",
        help="A what-if: replay with this protocol value changed (e.g. controller.beta=0.3, "
             "controller.admittance=rate-limited); repeatable. Open loop, on the logged measurements; exit 0.",
    ),
    out: Path | None = typer.Option(
        None, "--out", "-o", metavar="DIR",
        help="Write <log>.replay.mcap (the log with the recomputed messages under /replay/…) and <log>.replay.png.",
    ),
    jobs: int = typer.Option(0, "--jobs", min=0, help="Logs replayed in parallel (0 = one per core, ≤ 2)."),
) -> None:  # fmt: skip
    """Replay trial logs: recompute every tick's joint command with today's code and compare it with the log's."""
    from analysis.load import find_logs
    from runner.log.tape import log_stem
    from runner.replay.compare import Refused, ReplayReport, replay_logs
    from runner.replay.files import output_paths

    console, err = ui.console, ui.err_console
    if not (math.isfinite(tolerance) and tolerance >= 0):
        ui.error(f"--tolerance must be a finite number >= 0 rad/s, got {tolerance}")
        raise typer.Exit(EXIT_BAD_INPUT)
    for given in overrides:
        if "=" not in given or not given.partition("=")[0].strip():
            ui.error(f"--set {given!r} must look like dotted.key=value")
            raise typer.Exit(EXIT_BAD_INPUT)
    files, skipped = find_logs(logs)
    for s in skipped:
        ui.error(f"{s.path}: {s.reason}")
    if out is not None:
        taken = [p for f in files for p in output_paths(out, log_stem(f)) if p.exists()]
        if taken:
            ui.error(f"{taken[0]} already exists; not overwriting it (choose another --out)")
            raise typer.Exit(EXIT_BAD_INPUT)
    what_if = bool(overrides)
    if what_if:
        heading = (f"[bold yellow]WHAT-IF[/] with {escape(', '.join(overrides))}: open loop on each log's "
                   "measurements (the arm did not follow these commands); differences are the answer, not a failure")
    else:
        heading = (
            f"[bold]regression check[/]: today's code on each log's recorded inputs, "
            f"tolerance {tolerance:g} rad/s"
        )
    console.print(f"valve replay: {heading}", highlight=False, soft_wrap=True)
    reports: list[ReplayReport] = []
    refused = len(skipped)
    jobs = jobs or max(1, min(2, os.cpu_count() or 1))
    results = replay_logs(files, tolerance_rad_s=tolerance, overrides=tuple(overrides), out_dir=out, jobs=jobs)
    try:
        for f, got in zip(files, results, strict=True):
            if isinstance(got, Refused):
                ui.error(f"{got.path}: cannot replay: {got.reason}")
                refused += 1
                continue
            reports.append(got)
            err.print(f"[dim]… {escape(str(f))}: {got.ticks_compared} ticks in {got.wall_s:.1f} s"
                      + (f" → {escape(', '.join(str(p) for p in got.written))}" if got.written else "") + "[/]",
                      highlight=False)  # fmt: skip
    except KeyboardInterrupt:
        ui.error(f"interrupted after {len(reports) + refused - len(skipped)} of {len(files)} log(s)")
        raise typer.Exit(130) from None
    if reports:
        console.print(_table(reports, what_if))
        for r in reports:
            _details(r, what_if)
    differs = sum(r.differs for r in reports)
    n = len(reports)
    verdict = (f"{n} log(s) replayed as a what-if" if what_if else
               f"{n} log(s): {n - differs} same, {differs} differ{'s' if differs == 1 else ''}")  # fmt: skip
    console.print(verdict + (f"; {refused} not replayed" if refused else ""), highlight=False)
    if differs:
        raise typer.Exit(EXIT_DIFFERS)
    if refused or not files:
        if not files and not skipped:
            ui.error("no log given")
        raise typer.Exit(EXIT_BAD_INPUT)


def _table(reports, what_if: bool) -> Table:
    t = Table(show_lines=False, title_justify="left")
    for col, justify in (("log", "left"), ("ticks compared", "right"), ("largest |Δq̇|, rad/s", "right"),
                         ("ended", "left"), ("result", "left")):  # fmt: skip
        t.add_column(col, justify=justify, overflow="fold")
    for r in reports:
        of = f"{r.ticks_compared} of {r.ticks_logged}" + (" (truncated)" if r.truncated else "")
        gap = f"{r.max_command_diff_rad_s:.3g}"
        result = ("[yellow]what-if[/]" if what_if else "[red]DIFFERS[/]" if r.differs else "[green]same[/]")
        ended = r.logged_ending.split(":")[0]
        t.add_row(escape(str(r.path)), of, gap, escape(ended), result)
    return t


def _details(r, what_if: bool) -> None:
    console = ui.console
    name = escape(str(r.path))
    d = r.first_difference
    if d is not None:
        label = "first change" if what_if else "[red]first difference[/]"
        console.print(f"{name}: {label} at {escape(d.describe())}", highlight=False, soft_wrap=True)
    if what_if or r.differs:
        console.print(f"{name}: the log's trial ended {escape(r.logged_ending)}; the replay's "
                      f"{escape(r.replay_ending)}", highlight=False, soft_wrap=True)  # fmt: skip
    if what_if:
        rate = r.max_diff.get("/controller/state correction_rate_rad_s")
        if rate is not None:
            console.print(f"{name}: largest change of the correction rate {math.degrees(rate):.3g} °/s over "
                          f"{r.commands_compared} commands", highlight=False)  # fmt: skip
    for note in r.notes:
        console.print(f"[dim]{name}: {escape(note)}[/]", highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    app.command(name="replay")(replay)
