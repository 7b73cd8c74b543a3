"""`valve analyze` (logs → tables, summary, figures) and `valve inspect` (what is in a log).

runner/cli/__init__.py wires these in with `analysis.register(app)`. The library (analysis/) returns
values; this module renders them with rich. Bad input (a missing path, a file that is not MCAP, a
log without "trial" metadata) is reported by file name with a non-zero exit, never a traceback;
the other files are still analysed and the report written.
"""

from __future__ import annotations

import contextlib
import math
from pathlib import Path

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from runner.cli import ui

# `valve analyze`: 0 every input analysed; 1 some input skipped (a bad file, a missing path), the rest
# analysed and written; 2 nothing could be analysed (or --out cannot take the report).
# `valve inspect`: 1 for a file it cannot read as a trial log.
EXIT_BAD_INPUT = 1
EXIT_SKIPPED, EXIT_NOTHING = 1, 2


def _consoles() -> tuple[Console, Console]:
    width = ui.console.width  # wide enough for the tables in a pipe or a CI log, as `valve run`
    return Console(highlight=False, width=width), Console(stderr=True, highlight=False, soft_wrap=True, width=width)


def _table(title: str, header: list[str], rows: list[list[str]]) -> Table:
    t = Table(title=escape(title), title_justify="left", show_lines=False)
    for h in header:
        t.add_column(escape(h), overflow="fold")
    for r in rows:
        t.add_row(*[escape(c) for c in r])
    return t


def analyze(
    paths: list[Path] = typer.Argument(..., help="Trial logs (*.mcap, *.mcap.part) or directories of them."),
    out: Path = typer.Option(..., "--out", "-o", help="Directory for trials.csv, cases.csv, summary.md, PNGs."),
    threshold: float | None = typer.Option(
        None,
        "--threshold",
        help="Torque-plane radius for the convergence time, N·m "
        "(default: the protocol's controller.stop.torque_radius_nm when set, else 1.3e-3).",
    ),
    window: str = typer.Option(
        "settled",
        help="Statistics window: 'settled' (last part of the correction phase) or 'whole' (the whole trial).",
    ),
    settled_fraction: float = typer.Option(
        1 / 3, help="The settled window's share of the correction phase.", show_default="1/3"
    ),
    hold: float | None = typer.Option(
        None,
        "--hold",
        "--min-hold",
        help="Seconds the radius must stay below the threshold to count as converged (default: the protocol's "
        "controller.stop.hold_s when set, else half a revolution of the spin).",
    ),
    filter_hz: float = typer.Option(
        2.0, help="Butterworth low-pass cutoff for the torque-plane radius and plots, Hz (0: off)."
    ),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Write the PNG figures."),
    include_truncated: bool = typer.Option(
        False,
        "--include-truncated",
        help="Count truncated, aborted and failed trials in the cases and the summary (always in trials.csv).",
    ),
    scheduler: str | None = typer.Option(
        None, "--scheduler", metavar="ADDRESS", help="A Dask scheduler (tcp://HOST:PORT): analyse the logs there."
    ),
) -> None:
    """Analyse trial logs: per-trial and per-case statistics, the paper's summary, figures."""
    from analysis import analyze_paths, case_rows, summary_trials, table_one_rows, write_report
    from analysis.report import rule_text

    console, err = _consoles()
    if window not in ("settled", "whole"):
        raise typer.BadParameter(f"must be 'settled' or 'whole', got {window!r}", param_hint="--window")
    if not 0 < settled_fraction <= 1:
        raise typer.BadParameter(f"must be in (0, 1], got {settled_fraction}", param_hint="--settled-fraction")
    if threshold is not None and not (math.isfinite(threshold) and threshold > 0):
        raise typer.BadParameter(f"must be a number > 0 N·m, got {threshold}", param_hint="--threshold")
    if hold is not None and not (math.isfinite(hold) and hold >= 0):
        raise typer.BadParameter(f"must be a number >= 0 s, got {hold}", param_hint="--hold")
    if out.exists() and not out.is_dir():
        err.print(f"[red]error:[/] {escape(str(out))}: --out exists and is not a directory")
        raise typer.Exit(EXIT_NOTHING)

    progress = Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeRemainingColumn(),
        console=err,
        transient=True,
        disable=not err.is_terminal,
    )
    from runner.cli.sweep import cluster_client

    cluster = cluster_client(scheduler, EXIT_BAD_INPUT)  # None without --scheduler
    with progress, cluster or contextlib.nullcontext():
        task = progress.add_task("analysing logs", total=None)

        def advance(done: int, total: int, f: Path) -> None:
            progress.update(task, completed=done, total=total, description=f"analysing {f.name}")

        try:
            analysis = analyze_paths(
                paths,
                threshold_nm=threshold,
                window=window,
                settled_fraction=settled_fraction,
                hold_s=hold,
                figures_dir=(out / "figures") if figures else None,
                filter_hz=filter_hz if filter_hz > 0 else None,
                progress=advance,
                executor=cluster.get_executor() if cluster is not None else None,
            )
            report = write_report(out, analysis, include_truncated=include_truncated, figures=figures)
        except OSError as e:
            err.print(f"[red]error:[/] cannot write the report: {escape(str(e))}")
            raise typer.Exit(EXIT_NOTHING) from None

    for s in analysis.skipped:
        err.print(f"[red]error:[/] {escape(str(s.path))}: {escape(s.reason)} (skipped)")
    summary = report.summary
    kept = summary_trials(report.trials, summary)
    if len(kept):
        console.print(_table("Per trial (Table I)", *table_one_rows(kept, summary)))
    if analysis.results:  # the rule behind every "converged" above (analysis.convergence)
        rules = sorted({rule_text(r.row) for r in analysis.results})
        console.print("converged: " + escape("; ".join(rules)), soft_wrap=True, highlight=False)
    if len(report.cases):
        console.print(_table("Per case: medians over the window", *case_rows(report.cases, quartiles=False)))
        console.print(summary.sentence)
    for r in analysis.results:  # truncation, not converged, fallbacks: what a reader of the numbers must know
        if r.row["notes"]:
            console.print(f"[yellow]{escape(r.trial_id)}:[/] {escape(str(r.row['notes']))}")
    if summary.not_converged:
        console.print(f"[yellow]not converged:[/] {escape(', '.join(summary.not_converged))}")
    console.print(
        f"{len(analysis.results)} trial(s) analysed, {len(analysis.skipped)} skipped; "
        f"wrote {escape(str(report.trials_csv))}, cases.csv, summary.md, summary.json"
        + (f" and {len(report.figures)} figure(s)" if report.figures else "")
    )
    if not analysis.results:
        err.print("[red]error:[/] no trial log could be analysed")
        raise typer.Exit(EXIT_NOTHING)
    if analysis.skipped:  # named above; the report holds the rest
        raise typer.Exit(EXIT_SKIPPED)


def inspect(
    logs: list[Path] = typer.Argument(..., help="One or more trial logs."),
    show_protocol: bool = typer.Option(False, "--protocol", help="Print the resolved protocol JSON."),
) -> None:
    """Print a log's topics, message counts, duration and metadata."""
    import orjson

    from analysis import LogError, load_log
    from protocols import record

    console, err = _consoles()
    failed = False
    for path in logs:
        try:
            log = load_log(path, topics=(), require_trial=False)
        except LogError as e:
            err.print(f"[red]error:[/] {escape(str(e.path))}: {escape(e.reason)}")
            failed = True
            continue
        if log.truncated:
            state = "[yellow]truncated[/]: " + escape(log.truncation_reason)
        elif log.summary_problem:
            state = (f"data whole, [yellow]summary damaged[/]: {escape(log.summary_problem)} "
                     f"(`valve recover {escape(str(path))}` writes a whole copy)")  # fmt: skip
        else:
            state = "complete"
        console.print(f"[bold]{escape(str(log.path))}[/]  {log.bytes_read:,} bytes, {state}", soft_wrap=True)
        console.print(f"duration {log.duration_s:.3f} s (log times), {log.n_messages:,} messages")
        t = Table(title_justify="left")
        for h in ("topic", "schema", "messages", "rate (Hz)"):
            t.add_column(h, justify="right" if h in ("messages", "rate (Hz)") else "left")
        for topic, n in sorted(log.message_counts.items()):
            hz = log.rate_hz(topic)
            rate = f"{hz:.1f}" if math.isfinite(hz) else "—"
            t.add_row(escape(topic), escape(log.schemas.get(topic, "")), f"{n:,}", rate)
        console.print(t)
        for name, values in log.metadata.items():
            m = Table(title=f'metadata "{name}"', title_justify="left", show_header=False)
            m.add_column("key")
            m.add_column("value", overflow="fold")
            for k, v in values.items():
                if name == record.META_PROTOCOL and k == "json" and not show_protocol:
                    v = _protocol_digest(log.protocol) + "  (--protocol prints it)"
                m.add_row(escape(k), escape(v))
            console.print(m)
        if show_protocol and log.protocol is not None:
            console.print_json(orjson.dumps(log.protocol).decode())
        for note in log.notes:
            console.print(f"[yellow]note:[/] {escape(note)}")
        if log.outcome is None:
            console.print('[yellow]no "outcome" metadata:[/] the trial did not finish')
        if log.trial is None:
            err.print(f'[red]error:[/] {escape(str(path))}: no "trial" metadata record: not a trial log')
            failed = True
    if failed:
        raise typer.Exit(EXIT_BAD_INPUT)


def _protocol_digest(protocol: dict | None) -> str:
    if protocol is None:
        return "(unreadable)"
    c = protocol.get("controller") or {}
    stop = c.get("stop") or {}
    parts = [f"name={protocol.get('name', '?')}"]
    for key in ("beta", "spin_rate_rad_s", "rate_hz", "duration_s"):
        if key in c:
            parts.append(f"{key}={c[key]}")
    if "torque_radius_nm" in stop:
        parts.append(f"stop.torque_radius_nm={stop['torque_radius_nm']}")
    return ", ".join(parts)


def register(app: typer.Typer) -> None:
    """Add `analyze` and `inspect` to the `valve` app."""
    app.command("analyze")(analyze)
    app.command("inspect")(inspect)
