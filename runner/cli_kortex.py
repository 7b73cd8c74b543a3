"""`valve arm status|home|clear-faults HOST`: lab commands for the Kinova Gen3.

runner/cli.py wires these in with `cli_kortex.register(app)`. Credentials come from VALVE_KORTEX_USER /
VALVE_KORTEX_PASSWORD or the config file (docs/kortex.md), never from the command line, so they do not end
up in shell history or in `ps`.
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator
from typing import TYPE_CHECKING, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

if TYPE_CHECKING:
    from drivers.kortex import KortexArm, KortexStatus

console = Console()

_HOST = typer.Argument(..., metavar="HOST", help="The arm's address (Kinova's default is 192.168.1.10).")
_YES = typer.Option(False, "--yes", "-y", help="Do not ask for confirmation.")


def _fail(exc: Exception) -> NoReturn:
    console.print(f"[red]error:[/] {escape(str(exc))}")
    raise typer.Exit(1)


@contextlib.contextmanager
def _connected(host: str) -> Iterator[KortexArm]:
    """Connect without starting a command mode (a faulted arm can still be inspected); always close."""
    from drivers.kortex import KortexArm, KortexError

    try:
        arm = KortexArm(host)
        arm.connect()
    except KortexError as exc:
        _fail(exc)
    try:
        yield arm
    except KortexError as exc:
        _fail(exc)
    finally:
        arm.close()


def _status_table(host: str, st: KortexStatus) -> Table:
    verdict = "[red]IN FAULT[/]" if st.in_fault else "[green]ready[/]" if st.ready else "[yellow]not ready[/]"
    table = Table(title=f"Gen3 at {escape(host)}: {verdict}", show_header=True)
    table.add_column("joint", justify="right")
    table.add_column("position (°)", justify="right")
    table.add_column("velocity (°/s)", justify="right")
    table.add_column("torque (N·m)", justify="right")
    table.add_column("fault banks a / b")
    js = st.joint_state
    tau = js.tau_nm if js.tau_nm is not None else [math.nan] * len(js.q_rad)
    for j, (q, qd, t, banks) in enumerate(zip(js.q_rad, js.qd_rad_s, tau, st.actuator_fault_banks, strict=True)):
        fault = f"0x{banks[0]:08x} / 0x{banks[1]:08x}" if any(banks) else "—"
        table.add_row(str(j + 1), f"{math.degrees(q):+.2f}", f"{math.degrees(qd):+.2f}", f"{t:+.2f}", fault)
    base = st.base_fault_banks
    table.caption = f"{st.active_state}, {st.servoing_mode}" + (
        f"; base fault banks 0x{base[0]:08x} / 0x{base[1]:08x}" if any(base) else ""
    )
    return table


def _status_json(host: str, st: KortexStatus) -> str:
    js = st.joint_state
    return json.dumps({
        "host": host, "active_state": st.active_state, "servoing_mode": st.servoing_mode,
        "in_fault": st.in_fault, "ready": st.ready, "faults": st.faults,
        "base_fault_banks": list(st.base_fault_banks),
        "actuator_fault_banks": [list(b) for b in st.actuator_fault_banks],
        "q_rad": js.q_rad.tolist(), "qd_rad_s": js.qd_rad_s.tolist(),
        "tau_nm": None if js.tau_nm is None else js.tau_nm.tolist(),
    })  # fmt: skip


def status(
    host: str = _HOST,
    as_json: bool = typer.Option(False, "--json", help="Print the status as one JSON object."),
) -> None:
    """Read the arm's state, servoing mode, fault banks and joints. Exit code 1 when it is in fault."""
    with _connected(host) as arm:
        st = arm.status()
    if as_json:
        typer.echo(_status_json(host, st))
    else:
        console.print(_status_table(host, st))
        if st.faults:
            console.print(f"[red]faults:[/] {escape(st.faults)}")
    raise typer.Exit(1 if st.in_fault else 0)


def home(
    host: str = _HOST,
    yes: bool = _YES,
    timeout_s: float = typer.Option(30.0, "--timeout", min=0.1, help="Longest wait for the move to end (s)."),
) -> None:
    """Move the arm to its stored Home pose (the firmware plans the move) and wait for it to end."""
    with _connected(host) as arm:
        st = arm.status()
        if st.in_fault:
            _fail(RuntimeError(f"the arm is in fault ({st.faults}); inspect it, then `valve arm clear-faults {host}`"))
        if not yes:
            typer.confirm(f"Move the arm at {host} to Home now? Keep a hand on the emergency stop", abort=True)
        console.print(f"moving to Home (at most {timeout_s:g} s; Ctrl-C stops the arm)…")
        arm.move_to_action("Home", timeout_s=timeout_s)
    console.print("[green]at Home[/]")


def clear_faults(host: str = _HOST, yes: bool = _YES) -> None:
    """Clear the arm's faults: the operator's explicit request, once the cause is understood."""
    with _connected(host) as arm:
        st = arm.status()
        if not st.in_fault:
            console.print(f"no faults on the arm at {escape(host)} ({st.active_state})")
            return
        console.print(f"[red]faults:[/] {escape(st.faults or st.active_state)}")
        if not yes:
            typer.confirm("Clear them? Only once the cause is understood and the workspace is clear", abort=True)
        after = arm.clear_faults()
    console.print(f"[green]faults cleared[/]: {after.active_state}")


def register(app: typer.Typer) -> None:
    arm_app = typer.Typer(name="arm", help="Kinova Gen3 lab commands: status, home, clear-faults.",
                          no_args_is_help=True)  # fmt: skip
    arm_app.command(name="status")(status)
    arm_app.command(name="home")(home)
    arm_app.command(name="clear-faults")(clear_faults)
    app.add_typer(arm_app, name="arm")
