"""`valve run` and `valve plan`: a protocol's trial grid, planned and checked, then run into a session.

    valve plan PROTOCOL [--set k=v ...] [--limit N]
    valve run PROTOCOL --sim [--sensor sim|netft-sim] [--realtime] [--jobs N] [--yes] [--out DIR] ...
    valve run PROTOCOL --robot HOST --sensor netft --netft-host HOST [--yes] [--out DIR] ...

Nothing is touched before the protocol, the flags, the plan and the --out directory are all good: a bad
value is reported with its file, key and reason, and no directory, log or device connection is made.
`execute` is shared with `valve resume` (runner/cli/session.py).
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

import typer
from rich.markup import escape
from rich.table import Table

from protocols.schema import Protocol, ProtocolError, Trial, load_protocol
from protocols.shipped import resolve_protocol, shipped_protocols
from runner.cli.live import (
    LIVE,
    LIVE_HOST,
    LIVE_PORT,
    LIVE_RATE,
    PANEL,
    LiveOptions,
    View,
    check_live,
    open_view,
    plan_estimates,
)
from runner.cli.ui import DEBUG, DebugTracebacks, console, error, error_with_hint, set_debug, traceback_if_debug
from runner.lab.devices import RigError, RigSpec, open_rig, preflight
from runner.lab.interrupt import Interrupts
from runner.lab.journal import ANSWER, SESSION_STOPPED
from runner.lab.operator import PLAN, Answer, AutoOperator, TerminalOperator
from runner.lab.plan import SessionPlan, plan_session
from runner.lab.session import (
    SESSION_LOGGER,
    Session,
    SessionError,
    SessionObserver,
    SessionOutcome,
    SessionRunner,
    check_new_dir,
    create_session,
)
from runner.trial.phases import FINISHED, TrialResult

EXIT_INCOMPLETE, EXIT_BAD_INPUT = 1, 2


def _default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))


def fail(message: str, code: int = EXIT_BAD_INPUT) -> NoReturn:
    error(escape(message))
    raise typer.Exit(code)


# Console logging ----------------------------------------------------------------------------------


class _ConsoleLog(logging.Handler):
    """Warnings and errors on the console, one line each, never a traceback (the trial log keeps them)."""

    def emit(self, rec: logging.LogRecord) -> None:
        try:
            style = "red" if rec.levelno >= logging.ERROR else "yellow"
            text = escape(rec.getMessage())
            console.print(f"[{style}]{rec.levelname.lower()}:[/] {text}", soft_wrap=True, highlight=False)
        except Exception:
            self.handleError(rec)


@contextlib.contextmanager
def console_logging(debug: bool = False) -> Iterator[None]:
    """INFO and up reach the trial logs (/events); WARNING and up are also shown. `debug` (--debug): the
    traceback of a trial that failed too, which the session logs at DEBUG (on stderr; never in a log)."""
    set_debug(debug)
    root = logging.getLogger()
    handler = _ConsoleLog(logging.WARNING)
    level = root.level
    root.addHandler(handler)
    root.setLevel(min(level, logging.INFO) if level else logging.INFO)
    session_log = logging.getLogger(SESSION_LOGGER)
    tracebacks = DebugTracebacks(logging.DEBUG)
    session_level = session_log.level
    if debug:
        session_log.addHandler(tracebacks)
        session_log.setLevel(logging.DEBUG)
    try:
        yield
    finally:
        root.removeHandler(handler)
        root.setLevel(level)
        session_log.removeHandler(tracebacks)
        session_log.setLevel(session_level)


# Checks before anything starts --------------------------------------------------------------------


def load_checked(protocol_path: Path, overrides: list[str]) -> Protocol:
    """PROTOCOL as a file, else a shipped protocol by name; every problem in one line, exit 2."""
    try:
        return load_protocol(resolve_protocol(protocol_path), overrides)
    except ProtocolError as exc:
        fail(str(exc))


def rig_spec(
    sim: bool,
    robot: str | None,
    sensor: str | None,
    realtime: bool,
    netft_host: str | None,
    netft_port: int,
    netft_http_port: int,
    physics: str = "spring",
    physics_params: Path | None = None,
    rt_priority: bool = True,
) -> RigSpec:
    if sim == bool(robot):
        fail("choose the devices: --sim for the dry run, or --robot HOST for the hardware" if not sim
             else "--sim and --robot exclude each other: the dry run touches no hardware")  # fmt: skip
    driver = "sim" if sim else "hardware"
    spec = RigSpec(
        driver=driver,
        sensor=sensor or ("sim" if sim else "netft"),
        realtime=realtime,
        robot_host=robot or "",
        physics=physics,
        physics_params=str(physics_params) if physics_params else "",
        netft_host=netft_host or "",
        netft_port=netft_port,
        netft_http_port=netft_http_port,
        rt_priority=rt_priority,
    )
    checked_preflight(spec)
    return spec


def checked_physics(spec: RigSpec, protocol) -> None:
    """--physics drake needs the extra and a valid parameter file: say so before anything starts."""
    if spec.physics == "spring":
        return
    from drivers.sim.drake_contact import DrakeContactParams, require_pydrake

    try:
        require_pydrake()
        DrakeContactParams.from_sim_config(protocol.sim, path=spec.physics_params or None)
    except (ImportError, ValueError, OSError) as exc:
        traceback_if_debug(exc)
        fail(str(exc))


def checked_preflight(spec: RigSpec) -> None:
    """The rig's flags, and for the hardware the Kortex API wheel and credentials, before anything else."""
    try:
        preflight(spec)
    except RigError as exc:
        fail(str(exc))
    except ImportError as exc:  # drivers.kortex.KortexApiMissingError: its message has the install steps
        traceback_if_debug(exc)
        fail(str(exc))
    except Exception as exc:  # e.g. KortexCredentialsError: says where credentials are looked for
        traceback_if_debug(exc)
        fail(f"{type(exc).__name__}: {exc}")


def checked_plan(protocol: Protocol, trials: list[Trial], spec: RigSpec) -> SessionPlan:
    plan = plan_session(protocol, trials, hardware=spec.driver == "hardware")
    render_plan(plan, spec)
    if not plan.ok:
        for e in plan.errors():
            error(escape(f"{protocol.source}: {e}"))
        fail("the plan has problems: nothing was started (fix the protocol or its --set overrides)")
    return plan


# Rendering ----------------------------------------------------------------------------------------


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 90 else f"{seconds:.0f} s"


def render_plan(plan: SessionPlan, spec: RigSpec | None = None) -> None:
    p = plan.protocol
    table = Table(title=f"Plan: {escape(p.name)} ({len(plan.trials)} trials)", show_lines=False)
    for col in ("#", "trial", "valve", "tilt x / y (°)", "correction (°)", "est. (s)", "checks"):
        table.add_column(col, justify="right" if col in ("#", "correction (°)", "est. (s)") else "left")
    for i, t in enumerate(plan.trials, 1):
        c = t.trial.case
        checks = "[green]ok[/]" if t.ok and not t.warnings else ""
        checks += "; ".join(f"[red]{escape(e)}[/]" for e in t.errors)
        checks += ("; " if t.errors and t.warnings else "") + "; ".join(f"[yellow]{escape(w)}[/]" for w in t.warnings)
        table.add_row(str(i), t.trial.trial_id, t.trial.valve.name, f"{c.tilt_x0_deg:+g} / {c.tilt_y0_deg:+g}",
                      f"{t.misalignment_deg:.1f}", f"{t.duration_s:.0f}", checks)  # fmt: skip
    console.print(table)
    where = "" if spec is None else f" on {spec.kind}" + (" (simulated clock)" if not spec.wall_clock else "")
    console.print(
        f"≈ {_minutes(plan.duration_s)} of trial time{where}: moves at ≤ "
        f"{min(p.arm.max_joint_speed_rad_s, p.safety.max_joint_speed_rad_s):g} rad/s, ≤ {p.controller.duration_s:g} s "
        f"of correction each; {plan.valve_changes()} valve-position prompt(s); safety.on_trip = {p.safety.on_trip}"
    )


def _fmt(v: float | None, spec: str) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, spec)


def print_summary(results: list[TrialResult]) -> None:
    if not results:
        return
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
            _fmt(r.convergence_time_s, ".1f") if r.convergence_time_s is not None else "no",
            escape(r.reason),
        )
    rules = sorted({r.convergence_rule for r in results if r.convergence_rule})
    if rules:  # the same rule `valve analyze` judges the logs by (analysis.convergence)
        table.caption = "converged: " + "; ".join(rules)
    console.print(table)


def _observer(total: int) -> SessionObserver:
    count = [0]

    def started(trial: Trial, attempt: int) -> None:
        count[0] += 1
        again = f", attempt {attempt}" if attempt > 1 else ""
        console.print(f"[bold]▶ {trial.trial_id}[/] ({count[0]}/{total}{again})", highlight=False)

    def finished(r: TrialResult) -> None:
        style = "green" if r.status == FINISHED else "red"
        note = f": {escape(r.reason)}" if r.reason else ""
        console.print(f"  [{style}]{r.trial_id} {r.status}[/]{note} ({r.duration_s:.1f} s, {r.wall_s:.1f} s wall)",
                      highlight=False, soft_wrap=True)  # fmt: skip

    return SessionObserver(started, finished, lambda text: console.print(f"[yellow]{escape(text)}[/]"))


# Prompts ------------------------------------------------------------------------------------------


def read_line(prompt: str) -> str:
    """One line from the terminal (a plain input(): works over SSH, through tmux, from a pipe)."""
    line = console.input(prompt, markup=False)
    if not sys.stdin.isatty():  # nothing echoed the answer: show it, so the transcript reads right
        console.print(line, markup=False, highlight=False)
    return line


def confirm_plan(text: str, yes: bool) -> Answer:
    """Before the session exists: a "no", the end of input or Ctrl-C leaves nothing behind."""
    if yes:
        return Answer(True, "yes (--yes)")
    try:
        return TerminalOperator(None, read_line).ask("", PLAN, text)
    except KeyboardInterrupt:
        return Answer(False, "interrupted")


# Running ------------------------------------------------------------------------------------------


def execute(
    session: Session,
    protocol: Protocol,
    trials: list[Trial],
    spec: RigSpec,
    irq: Interrupts,
    *,
    yes: bool,
    jobs: int,
    command: str,
    plan_text: str,
    plan_answer: Answer,
    view: View | None = None,
) -> int:
    """Run `trials` of an open session on its rig; returns the exit code. Never raises on an interrupt.
    `view`: the live view (runner/cli/live.py), when there is one."""
    view = view or View()
    journal = session.journal
    journal.append("", ANSWER, plan_text, kind=PLAN, answer=plan_answer.note, yes=True)
    # --yes answers the dry run's prompts; on the hardware a person must answer them (a valve to move, a grasp
    # to look at), so there --yes only skips the plan confirmation.
    auto = yes and spec.driver == "sim"
    operator = AutoOperator(journal) if auto else TerminalOperator(journal, view.read_line(read_line), irq)
    operator = view.operator(operator)
    wall0 = time.perf_counter()
    try:
        with contextlib.ExitStack() as stack:
            try:
                rig = stack.enter_context(open_rig(spec, protocol))
            except Exception as exc:  # nothing ran: the box or the arm did not answer, or refused
                traceback_if_debug(exc)
                journal.append("", SESSION_STOPPED, f"devices: {type(exc).__name__}: {exc}")
                error(escape(f"could not open the devices ({spec.kind}): {exc}"))
                return EXIT_INCOMPLETE
            runner = SessionRunner(
                session, protocol, rig, operator, stop=irq, jobs=jobs, observer=view.observer(_observer(len(trials))),
                on_log=view.on_log,
            )
            outcome = runner.run(trials, command=command)
    except KeyboardInterrupt:  # a second signal, or one while the devices connected or closed
        view.session_ended()
        if journal.entries()[-1].get("state") != SESSION_STOPPED:
            journal.append("", SESSION_STOPPED, irq.reason() or "interrupted", interrupted=True)
        console.print(
            f"[red]stopped at once[/] ({irq.name or 'interrupt'}): the arm was stopped and a trial in progress is "
            f"marked failed. `valve resume {session.directory}` runs what is left.",
            soft_wrap=True,
        )
        return irq.exit_code
    view.session_ended()
    try:
        return _report(session, trials, outcome, irq, time.perf_counter() - wall0)
    except KeyboardInterrupt:  # a second signal while the report printed: the session had ended already
        return irq.exit_code


def _report(session: Session, trials: list[Trial], outcome: SessionOutcome, irq: Interrupts, wall_s: float) -> int:
    print_summary(outcome.results)
    done = sum(r.status == FINISHED for r in outcome.results)
    console.print(f"{done} of {len(trials)} trial(s) finished in {wall_s:.1f} s → {session.directory}")
    resume = f"`valve resume {session.directory}`"
    if outcome.interrupted:
        console.print(
            f"[yellow]interrupted ({irq.name}):[/] the trial in progress was ended safely (arm stopped, log finished); "
            f"{resume} runs what is left.",
            soft_wrap=True,
        )
        return irq.exit_code
    if outcome.stopped:
        console.print(f"[yellow]stopped:[/] {escape(outcome.stopped)}. {resume} continues.", soft_wrap=True)
    bad = [r for r in outcome.results if r.status != FINISHED]
    if bad:
        console.print(f"[red]{len(bad)} trial(s) did not finish[/]: " + ", ".join(r.trial_id for r in bad))
    return EXIT_INCOMPLETE if bad or outcome.stopped else 0


def plan_prompt(n: int, spec: RigSpec, out: Path) -> str:
    what = (
        "the simulated rig" if spec.driver == "sim" else f"the Gen3 at {spec.robot_host}, Net F/T at {spec.netft_host}"
    )
    return f"Run {n} trial(s) on {what} into {out}?"


# Commands -----------------------------------------------------------------------------------------

_PROTOCOL = typer.Argument(
    ..., metavar="PROTOCOL", help="A protocol file (TOML), or the name of a shipped one (`valve protocols`)."
)
_SET = typer.Option([], "--set", help="Override a protocol value: dotted.key=value (recorded in the session).")
_LIMIT = typer.Option(0, "--limit", min=0, help="Only the first N trials (0 = all).")


def run(
    protocol_path: Path = _PROTOCOL,
    out: Path | None = typer.Option(None, "--out", help="Session directory, new or empty (default: runs/NAME-UTC)."),
    sim: bool = typer.Option(False, "--sim", help="Run on the simulated drivers (the dry run)."),
    robot: str | None = typer.Option(None, "--robot", metavar="HOST", help="Run on the Kinova Gen3 at HOST."),
    sensor: str | None = typer.Option(None, "--sensor", help="sim | netft-sim (simulated box, real reader) | netft."),
    netft_host: str | None = typer.Option(None, "--netft-host", metavar="HOST", help="The Net F/T box's address."),
    netft_port: int = typer.Option(49152, "--netft-port", help="The box's RDT (UDP) port."),
    netft_http_port: int = typer.Option(80, "--netft-http-port", help="The box's HTTP port (netftapi2.xml)."),
    realtime: bool = typer.Option(False, "--realtime", help="Run the dry run on the wall clock, not simulated time."),
    physics: str = typer.Option(
        "spring",
        "--physics",
        help=escape("The valve's contact model: spring (the paper's) or drake (pip install -e '.[drake]')."),
    ),
    physics_params: Path | None = typer.Option(None, "--physics-params", help="A Drake parameter file (TOML)."),
    rt_priority: bool = typer.Option(
        True,
        "--rt-priority/--no-rt-priority",
        help="On the wall clock: the loop, sensor and arm threads under SCHED_FIFO when the host permits it.",
    ),
    limit: int = _LIMIT,
    overrides: list[str] = _SET,
    jobs: int = typer.Option(
        0, "--jobs", min=0, help="Unattended dry run: trials in parallel (0 = one per core, ≤ 2)."
    ),
    yes: bool = typer.Option(
        False, "--yes", "-y", help="Skip the confirmation; answer the dry run's operator prompts."
    ),
    live: bool = LIVE,
    live_port: int = LIVE_PORT,
    live_host: str = LIVE_HOST,
    live_rate: float = LIVE_RATE,
    panel: bool = PANEL,
    debug: bool = DEBUG,
) -> None:
    """Run every trial of PROTOCOL into a session directory: one MCAP log per trial and a journal."""
    with console_logging(debug):
        protocol = load_checked(protocol_path, overrides)
        view_opts = LiveOptions(live, live_host, live_port, live_rate, panel)
        check_live(view_opts)
        spec = rig_spec(sim, robot, sensor, realtime, netft_host, netft_port, netft_http_port, physics, physics_params,
                        rt_priority)  # fmt: skip
        checked_physics(spec, protocol)
        trials = protocol.trials()[:limit] if limit else protocol.trials()
        out = out or Path("runs") / f"{protocol.name}-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"
        try:
            check_new_dir(out)
        except SessionError as exc:
            fail(str(exc))
        plan = checked_plan(protocol, trials, spec)
        text = plan_prompt(len(trials), spec, out)
        answer = confirm_plan(text, yes)
        if not answer.yes:
            fail(f"not confirmed ({answer.note}): nothing was started", EXIT_INCOMPLETE)
        jobs = jobs or _default_jobs()
        shown = open_view(view_opts, protocol, trials, plan_estimates(plan), spec=spec, jobs=jobs,
                          unattended=yes and spec.driver == "sim")  # fmt: skip
        with shown as view, Interrupts() as irq:
            try:
                session = create_session(out, protocol, trials, spec, limit=limit)
            except (SessionError, OSError) as exc:
                fail(str(exc))
            try:
                code = execute(session, protocol, trials, spec, irq, yes=yes, jobs=jobs, command="run",
                               plan_text=text, plan_answer=answer, view=view)  # fmt: skip
            finally:
                session.close()
    raise typer.Exit(code)


def plan(
    protocol_path: Path = _PROTOCOL,
    overrides: list[str] = _SET,
    limit: int = _LIMIT,
    hardware: bool = typer.Option(False, "--hardware", help="Plan as the real arm runs: each trial from the last."),
    debug: bool = DEBUG,
) -> None:
    """Expand PROTOCOL's grid, check every trial's poses (reach, joint limits, safety envelope), estimate the time."""
    set_debug(debug)
    protocol = load_checked(protocol_path, overrides)
    trials = protocol.trials()[:limit] if limit else protocol.trials()
    spec = RigSpec(driver="hardware", sensor="netft") if hardware else None
    sp = plan_session(protocol, trials, hardware=hardware)
    render_plan(sp, spec)
    if not sp.ok:
        for e in sp.errors():
            error(escape(f"{protocol.source}: {e}"))
        raise typer.Exit(EXIT_BAD_INPUT)
    if hardware:  # what the hardware run would refuse before touching anything: say it now
        checked_kortex_install()


def checked_kortex_install() -> None:
    from runner.lab.devices import preflight_kortex

    try:
        preflight_kortex()
    except Exception as exc:  # KortexApiMissingError (why, then the install steps) or KortexCredentialsError
        traceback_if_debug(exc)
        error_with_hint(f"the hardware run cannot start: {exc}")
        raise typer.Exit(EXIT_BAD_INPUT) from None


def protocols() -> None:
    """List the protocols shipped with valve: PROTOCOL may name one instead of a file (`valve run paper-table1`)."""
    table = Table(title="Shipped protocols (PROTOCOL may be the name)", title_justify="left")
    table.add_column("name", no_wrap=True)
    table.add_column("description")
    shipped = shipped_protocols()
    for p in shipped:
        table.add_row(escape(p.name), escape(p.description))
    console.print(table)
    if shipped:
        console.print(f"in {escape(str(shipped[0].path.parent))}", highlight=False, soft_wrap=True)


def register(app: typer.Typer) -> None:
    app.command(name="run")(run)
    app.command(name="plan")(plan)
    app.command(name="protocols")(protocols)
