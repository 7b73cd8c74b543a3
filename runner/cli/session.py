"""`valve resume DIR`, `valve status DIR`, `valve recover FILE`: the session after a crash, a Ctrl-C or a trip.

valve status DIR [--json]          the grid, each trial's state, attempts, reason and log
valve resume DIR [--yes] ...       re-run the trials that did not finish (same protocol, same rig kind)
valve recover FILE [--out PATH]    salvage a killed writer's *.mcap.part (or a damaged log) into a readable MCAP

A damaged session file is named with its line and nothing is changed (exit 2); `valve status` shows
what the rest of a damaged journal says and exits 1.
"""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.markup import escape
from rich.table import Table

from protocols.schema import ProtocolError
from runner.cli import live as view
from runner.cli.run import (
    EXIT_INCOMPLETE,
    _default_jobs,
    checked_plan,
    checked_preflight,
    confirm_plan,
    console_logging,
    execute,
    fail,
    plan_prompt,
)
from runner.cli.ui import DEBUG, console, err_console
from runner.lab.interrupt import Interrupts
from runner.lab.journal import FINISHED, PLANNED, Damage
from runner.lab.session import (
    Session,
    SessionError,
    check_journal,
    holder,
    log_missing,
    open_session,
    pending_trials,
    read_session,
    reconcile,
    resume_spec,
    session_protocol,
)
from runner.log.recover import RecoverError, recover

_DIR = typer.Argument(..., metavar="DIR", help="A session directory (made by `valve run`).")
_STATE_STYLE = {"finished": "green", "planned": "dim", "started": "yellow", "aborted": "red", "failed": "red"}


def resume(
    directory: Path = _DIR,
    yes: bool = typer.Option(
        False, "--yes", "-y", help="Skip the confirmation; answer the dry run's operator prompts."
    ),
    jobs: int = typer.Option(
        0, "--jobs", min=0, help="Unattended dry run: trials in parallel (0 = one per core, ≤ 2)."
    ),
    protocol_path: Path | None = typer.Option(None, "--protocol", help="The protocol file, if it moved (same hash)."),
    sim: bool = typer.Option(False, "--sim", help="Insist on the simulated drivers (the session's must match)."),
    robot: str | None = typer.Option(None, "--robot", metavar="HOST", help="The Gen3's address, if it changed."),
    sensor: str | None = typer.Option(None, "--sensor", help="Insist on this sensor kind (the session's must match)."),
    netft_host: str | None = typer.Option(
        None, "--netft-host", metavar="HOST", help="The box's address, if it changed."
    ),
    netft_port: int | None = typer.Option(None, "--netft-port", help="The box's RDT port, if it changed."),
    netft_http_port: int | None = typer.Option(None, "--netft-http-port", help="The box's HTTP port, if it changed."),
    live: bool = view.LIVE,
    live_port: int = view.LIVE_PORT,
    live_host: str = view.LIVE_HOST,
    live_rate: float = view.LIVE_RATE,
    panel: bool = view.PANEL,
    debug: bool = DEBUG,
) -> None:
    """Run the trials of DIR that did not finish, after checking the protocol hash and the driver kind."""
    view_opts = view.LiveOptions(live, live_host, live_port, live_rate, panel)
    view.check_live(view_opts)
    with console_logging(debug):
        try:
            session = read_session(directory)
            _warn_damage(session, check_journal(session))
            protocol = session_protocol(session, protocol_path)
            given = {
                "driver": "sim" if sim else ("hardware" if robot else None),
                "sensor": sensor,
                "robot_host": robot,
                "netft_host": netft_host,
                "netft_port": netft_port,
                "netft_http_port": netft_http_port,
            }
            spec = resume_spec(session, given)
        except (SessionError, ProtocolError) as exc:
            fail(str(exc))
        checked_preflight(spec)
        try:
            session = open_session(directory)  # locked from here: reconcile and move-aside are ours alone
        except SessionError as exc:
            fail(str(exc))
        if session.lock is not None and session.lock.taken_from:
            console.print(f"[yellow]note:[/] the session lock was held for pid {session.lock.taken_from}, which is not "
                          "running (processes it left behind held it): taken over", soft_wrap=True)  # fmt: skip
        try:
            code = _resume_locked(session, protocol, spec, yes=yes, jobs=jobs or _default_jobs(), view_opts=view_opts)
        finally:
            session.close()
    raise typer.Exit(code)


def _resume_locked(session: Session, protocol, spec, *, yes: bool, jobs: int, view_opts: view.LiveOptions) -> int:
    for tid in reconcile(session):
        console.print(f"{tid}: its log finished before the process died; journaled as finished")
    trials = pending_trials(session, protocol)
    states = session.states()
    for t in trials:
        st = states[t.trial_id]
        if log_missing(session, st):
            console.print(f"{t.trial_id}: journaled finished, but its log {st.path or t.trial_id + '.mcap'} is gone: "
                          "it runs again", soft_wrap=True)  # fmt: skip
    if not trials:
        console.print(f"nothing to resume: every trial of {session.directory} finished")
        return 0
    console.print(f"resuming {session.directory}: {len(trials)} of {len(session.trial_ids)} trial(s) left ("
                  + ", ".join(f"{t.trial_id} {states[t.trial_id].state}" for t in trials) + ")")  # fmt: skip
    plan = checked_plan(protocol, trials, spec)
    text = plan_prompt(len(trials), spec, session.directory)
    answer = confirm_plan(text, yes)
    if not answer.yes:
        console.print(f"not confirmed ({answer.note}): nothing was started")
        return EXIT_INCOMPLETE
    shown = view.open_view(view_opts, protocol, trials, view.plan_estimates(plan), spec=spec, jobs=jobs,
                           unattended=yes and spec.driver == "sim")  # fmt: skip
    with shown as live_view, Interrupts() as irq:
        return execute(session, protocol, trials, spec, irq, yes=yes, jobs=jobs, command="resume",
                       plan_text=text, plan_answer=answer, view=live_view)  # fmt: skip


def _status_rows(session: Session) -> list[dict]:
    planned = {e["trial_id"]: e for e in session.journal.entries() if e.get("state") == PLANNED and e.get("trial_id")}
    rows = []
    for i, (tid, st) in enumerate(session.states().items(), 1):
        d = session.directory
        part = (d / f"{tid}.mcap.part").exists()
        rows.append({
            "index": i, "trial_id": tid, "valve": planned.get(tid, {}).get("valve", ""),
            "case": planned.get(tid, {}).get("case", ""), "state": st.state, "attempts": st.attempts,
            "reason": st.reason, "log": st.path, "part": f"{tid}.mcap.part" if part else "",
            "log_missing": log_missing(session, st),
        })  # fmt: skip
    return rows


def status(
    directory: Path = _DIR,
    as_json: bool = typer.Option(False, "--json", help="Print the session and its trials as one JSON object."),
) -> None:
    """Show the session's grid with each trial's state (exit 1 when a damaged journal line was skipped)."""
    try:
        session = read_session(directory)
    except SessionError as exc:
        fail(str(exc))
    _warn_damage(session, session.damage, stream=err_console if as_json else console)
    code = 1 if any(not d.torn for d in session.damage) else 0
    rows = _status_rows(session)
    pid = holder(session.directory)
    m = session.meta
    counts: dict[str, int] = {}
    for r in rows:
        counts[r["state"]] = counts.get(r["state"], 0) + 1
    if as_json:
        keys = (
            "protocol",
            "protocol_sha256",
            "overrides",
            "driver",
            "sensor",
            "created_utc",
            "git_revision",
            "hostname",
        )
        problems = [{"line": d.line, "reason": d.reason, "torn": d.torn} for d in session.damage]
        typer.echo(json.dumps({**{k: m.get(k) for k in keys}, "running_pid": pid, "counts": counts, "trials": rows,
                               "journal_problems": problems}))  # fmt: skip
        raise typer.Exit(code)
    rig = f"{m.get('driver')}/{m.get('sensor', 'sim')}"
    sha = m.get("protocol_sha256", "")[:12]
    console.print(
        f"[bold]{escape(m.get('protocol', '?'))}[/] in {escape(str(session.directory))}: {rig}, sha256 {sha}…, "
        f"overrides {escape(str(m.get('overrides', [])))}, created {m.get('created_utc')}",
        highlight=False,
    )
    if pid:
        console.print(f"[yellow]running now[/] (pid {pid})")
    table = Table(show_lines=False)
    for col in ("#", "trial", "valve", "case", "state", "attempts", "log", "reason"):
        table.add_column(col, justify="right" if col in ("#", "attempts") else "left")
    for r in rows:
        style = _STATE_STYLE.get(r["state"], "")
        log = r["log"] + (" [red](missing)[/]" if r["log_missing"] else "")
        if r["part"]:
            log += f" [yellow]{r['part']}[/] (killed: `valve recover`)"
        table.add_row(str(r["index"]), r["trial_id"], r["valve"], r["case"], f"[{style}]{r['state']}[/]",
                      str(r["attempts"]), log, escape(r["reason"]))  # fmt: skip
    console.print(table)
    console.print(", ".join(f"{n} {s}" for s, n in counts.items()))
    left = len(rows) - counts.get(FINISHED, 0)
    if left and not pid:
        console.print(f"{left} trial(s) left: `valve resume {session.directory}`")
    raise typer.Exit(code)


def _warn_damage(session: Session, damage: list[Damage], stream=console) -> None:
    for d in damage:
        stream.print(f"[yellow]warning:[/] {escape(d.describe(session.journal.path))}; skipped",
                     soft_wrap=True, highlight=False)  # fmt: skip


def recover_cmd(
    file: Path = typer.Argument(..., metavar="FILE", help="A *.mcap.part left by a killed writer."),
    out: Path | None = typer.Option(None, "--out", help="Where to write (default: beside FILE, as ID.recovered.mcap)."),
) -> None:
    """Salvage FILE's complete chunks and metadata into a readable MCAP (FILE itself is left as it is)."""
    try:
        rec = recover(file, out)
    except RecoverError as exc:
        fail(str(exc))
    except OSError as exc:  # reading FILE (writing is RecoverError)
        fail(f"{file}: {exc.strerror or exc}")
    if rec.complete:
        console.print(f"nothing to recover: {file} is a complete MCAP (it has its footer); nothing written")
        return
    topics = ", ".join(f"{n} {t}" for t, n in sorted(rec.messages.items()))
    console.print(f"[green]recovered[/] {rec.total} message(s) of trial {rec.trial_id} → {rec.output}")
    console.print(f"  {topics or 'no messages'}; metadata: {', '.join(rec.metadata)}")
    console.print(f"  {'reading stopped at' if rec.data_lost else 'what was wrong'}: {escape(rec.stopped_at)}",
                  soft_wrap=True)  # fmt: skip


def register(app: typer.Typer) -> None:
    app.command(name="resume")(resume)
    app.command(name="status")(status)
    app.command(name="recover")(recover_cmd)
