"""Kinova Gen3 lab commands: `valve robot check|home|clear-faults|recover|teach --host H`.

runner/cli/__init__.py wires them in with `robot.register(app)`, with the old `valve arm status|home|clear-faults
HOST` spellings as hidden aliases. Output goes through runner/cli/ui.py's console. Whatever fails - the arm
unreachable, the wheel not importing, the arm refusing a call - ends in one line naming the host and what
failed and a non-zero exit, never a traceback (`--debug` prints it too).
Credentials come from VALVE_KORTEX_USER / VALVE_KORTEX_PASSWORD or the config file (docs/kortex.md), never from
the command line, so they do not end up in shell history or in `ps`.

`check` and `status` only read: they open the sessions with the driver's `connect()` (no command mode, no
Stop(), no servoing-mode change), so they cannot disturb another client driving the arm. `home` moves the arm
(after a confirmation, unless --yes) and waits a bounded time; `clear-faults` clears faults on request;
`recover` brings back an arm a killed process left in low-level servoing; `teach` records a valve position
by hand guiding (runner/lab/teach.py).
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from runner.cli.ui import DEBUG as _DEBUG
from runner.cli.ui import console, error, error_with_hint, moved, print_traceback

if TYPE_CHECKING:
    from drivers.kortex import KortexArm, KortexStatus

_HOST = typer.Argument(..., metavar="HOST", help="The arm's address (Kinova's default is 192.168.1.10).")
_HOST_OPT = typer.Option(..., "--host", metavar="HOST", help="The arm's address (Kinova's default is 192.168.1.10).")
_YES = typer.Option(False, "--yes", "-y", help="Do not ask for confirmation.")
_TIMEOUT = typer.Option(30.0, "--timeout", min=0.1, max=300.0, help="Longest wait for the move to end (s).")

# Hardware facts (reference/hardware.md) for the plausibility checks of `robot check`.
_TORQUE_LIMIT_NM = (39.0, 39.0, 39.0, 39.0, 9.0, 9.0, 9.0)
_REACH_M = 1.5  # no Gen3 tool point is this far from the base
_TOOL_FROM_FLANGE_M = 0.5  # no tool frame is this far from the flange
_FEEDBACK_AGE_S = 2.0


def _fail(exc: Exception) -> NoReturn:
    error(escape(str(exc)))
    raise typer.Exit(1)


def _say_failure(host: str, exc: BaseException) -> None:
    """One line naming the host and what failed; for an install problem, Kinova's steps after it."""
    from drivers.kortex import KortexApiMissingError, KortexError

    if isinstance(exc, KortexApiMissingError):
        error_with_hint(str(exc))
        return
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, ValueError) and not isinstance(exc, KortexError):
        pass  # bad input (an option, a file): the message names it
    elif not isinstance(exc, KortexError | OSError):
        text = f"the Gen3 at {host}: {type(exc).__name__}: {text} (`--debug` shows where)"
    elif host not in text:
        text = f"the Gen3 at {host}: {text}"
    error(escape(text))


@contextlib.contextmanager
def _reported(host: str, debug: bool = False) -> Iterator[None]:
    """Every failure of a robot command: one line, exit 1 (Ctrl-C: 130); the traceback only with --debug."""
    try:
        yield
    except (typer.Exit, typer.Abort, typer.exceptions.TyperException):
        raise
    except KeyboardInterrupt:
        console.print(f"[yellow]interrupted (Ctrl-C)[/]: the session with the Gen3 at {escape(host)} was closed")
        raise typer.Exit(130) from None
    except Exception as exc:
        if debug:
            print_traceback(exc)
        _say_failure(host, exc)
        raise typer.Exit(1) from None


@contextlib.contextmanager
def _connected(host: str) -> Iterator[KortexArm]:
    """Connect without starting a command mode (a faulted arm can still be inspected); always close."""
    from drivers.kortex import KortexArm

    arm = KortexArm(host)
    arm.connect()
    try:
        yield arm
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


def _status_dict(host: str, st: KortexStatus) -> dict[str, Any]:
    js = st.joint_state
    return {
        "host": host, "active_state": st.active_state, "servoing_mode": st.servoing_mode,
        "in_fault": st.in_fault, "ready": st.ready, "faults": st.faults,
        "base_fault_banks": list(st.base_fault_banks),
        "actuator_fault_banks": [list(b) for b in st.actuator_fault_banks],
        "q_rad": js.q_rad.tolist(), "qd_rad_s": js.qd_rad_s.tolist(),
        "tau_nm": None if js.tau_nm is None else js.tau_nm.tolist(),
    }  # fmt: skip


def _status_json(host: str, st: KortexStatus) -> str:
    return json.dumps(_status_dict(host, st))


# ---- the old `valve arm ...` (HOST as an argument), hidden aliases for one release --------------------


def status(
    host: str = _HOST,
    as_json: bool = typer.Option(False, "--json", help="Print the status as one JSON object."),
    debug: bool = _DEBUG,
) -> None:
    """Read the arm's state, servoing mode, fault banks and joints. Exit code 1 when it is in fault."""
    with _reported(host, debug), _connected(host) as arm:
        st = arm.status()
    if as_json:
        typer.echo(_status_json(host, st))
    else:
        console.print(_status_table(host, st))
        if st.faults:
            console.print(f"[red]faults:[/] {escape(st.faults)}")
    raise typer.Exit(1 if st.in_fault else 0)


def _home(host: str, yes: bool, timeout_s: float, clear_command: str, debug: bool) -> None:
    with _reported(host, debug), _connected(host) as arm:
        st = arm.status()
        if st.in_fault:
            _fail(RuntimeError(f"the arm is in fault ({st.faults}); inspect it, then `{clear_command}`"))
        if not yes:
            typer.confirm(f"Move the arm at {host} to Home now? Keep a hand on the emergency stop", abort=True)
        console.print(f"moving to Home (at most {timeout_s:g} s; Ctrl-C stops the arm)…")
        try:
            arm.move_to_action("Home", timeout_s=timeout_s)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted (Ctrl-C)[/]: Stop() sent, the arm is not at Home")
            raise typer.Exit(130) from None
    console.print("[green]at Home[/]")


def home(host: str = _HOST, yes: bool = _YES, timeout_s: float = _TIMEOUT, debug: bool = _DEBUG) -> None:
    """Move the arm to its stored Home pose (the firmware plans the move) and wait for it to end."""
    _home(host, yes, timeout_s, f"valve robot clear-faults --host {host}", debug)


def _clear_faults(host: str, yes: bool, debug: bool) -> None:
    with _reported(host, debug), _connected(host) as arm:
        st = arm.status()
        if not st.in_fault:
            console.print(f"no faults on the arm at {escape(host)} ({st.active_state})")
            return
        console.print(f"[red]faults:[/] {escape(st.faults or st.active_state)}")
        if not yes:
            typer.confirm("Clear them? Only once the cause is understood and the workspace is clear", abort=True)
        after = arm.clear_faults()
    console.print(f"[green]faults cleared[/]: {after.active_state}")


def clear_faults(host: str = _HOST, yes: bool = _YES, debug: bool = _DEBUG) -> None:
    """Clear the arm's faults: the operator's explicit request, once the cause is understood."""
    _clear_faults(host, yes, debug)


# ---- `valve robot ...` (--host) ---------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class ToolCheck:
    """The tool frame the arm reports against the flange computed from its joint angles."""

    pose_m_deg: tuple[float, float, float, float, float, float]  # x y z (m), θx θy θz (°) as reported
    flange_m: tuple[float, float, float]  # FK of the joints, no tool
    offset_m: tuple[float, float, float]  # tool frame origin in the flange frame
    rotation_deg: float  # angle between the tool frame and the flange frame

    @property
    def distance_m(self) -> float:
        return float(np.linalg.norm(self.offset_m))


def tool_check(q_rad: np.ndarray, pose: tuple[float, float, float, float, float, float]) -> ToolCheck:
    """Where the reported tool frame sits relative to the flange (kinematics' FK with no tool offset).

    Kortex reports tool_pose_theta_x/y/z as extrinsic X-Y-Z angles (R = Rz·Ry·Rx), in degrees."""
    from drivers import kinematics as kin

    flange = kin.forward_kinematics(q_rad, 0.0)
    r_tool = kin.rotation_from_rpy(*(math.radians(a) for a in pose[3:]))
    t_tool = kin.transform(r_tool, pose[:3])
    rel = np.linalg.inv(flange) @ t_tool
    cos = max(-1.0, min(1.0, (float(np.trace(rel[:3, :3])) - 1.0) / 2.0))
    return ToolCheck(
        pose_m_deg=pose,
        flange_m=tuple(float(v) for v in flange[:3, 3]),  # type: ignore[arg-type]
        offset_m=tuple(float(v) for v in rel[:3, 3]),  # type: ignore[arg-type]
        rotation_deg=math.degrees(math.acos(cos)),
    )


def plausibility(st: KortexStatus, tool: ToolCheck | None) -> list[tuple[str, bool, str]]:
    """(what, ok, detail) for each unit and range check on what the arm reported."""
    from drivers import kinematics as kin

    js = st.joint_state
    q, qd = np.asarray(js.q_rad, float), np.asarray(js.qd_rad_s, float)
    checks: list[tuple[str, bool, str]] = []
    checks.append(("7 joints", q.shape == (7,) and qd.shape == (7,), f"{q.size} positions, {qd.size} velocities"))
    finite = bool(np.all(np.isfinite(q)) and np.all(np.isfinite(qd)))
    checks.append(("finite values", finite, "positions and velocities"))
    lim = kin.JOINT_LIMITS_RAD[:, 1]
    bad = [j for j in range(min(7, q.size)) if math.isfinite(lim[j]) and abs(q[j]) > lim[j] + 1e-6]
    checks.append(
        (
            "positions within the hardware limits (rad)",
            not bad,
            "joints 2, 4, 6 within ±128.9°, ±147.8°, ±120.3°"
            if not bad
            else "; ".join(f"joint {j + 1} at {math.degrees(q[j]):.1f}°" for j in bad),
        )
    )
    fast = [j for j in range(min(7, qd.size)) if abs(qd[j]) > kin.JOINT_SPEED_LIMITS_RAD_S[j] + 1e-6]
    checks.append(
        (
            "speeds within the hardware limits (rad/s)",
            not fast,
            f"largest {math.degrees(float(np.max(np.abs(qd)))):.2f}°/s"
            if not fast and qd.size
            else "; ".join(f"joint {j + 1} at {math.degrees(qd[j]):.1f}°/s" for j in fast),
        )
    )
    if js.tau_nm is not None:
        tau = np.asarray(js.tau_nm, float)
        over = [j for j in range(min(7, tau.size)) if not abs(tau[j]) <= 1.5 * _TORQUE_LIMIT_NM[j]]
        checks.append(
            (
                "torques within the actuators' range (N·m)",
                not over,
                f"largest {float(np.max(np.abs(tau))):.2f} N·m"
                if not over
                else "; ".join(f"joint {j + 1} at {tau[j]:.1f} N·m" for j in over),
            )
        )
    age_s = (time.monotonic_ns() - js.t_mono_ns) / 1e9
    checks.append(("feedback stamped on the host just now", 0 <= age_s < _FEEDBACK_AGE_S, f"{1e3 * age_s:.1f} ms ago"))
    if tool is None:
        checks.append(("tool pose reported", False, "the feedback has no tool pose"))
    else:
        reach = float(np.linalg.norm(tool.pose_m_deg[:3]))
        checks.append(("tool position within reach (m)", reach < _REACH_M, f"{reach:.3f} m from the base"))
        checks.append(
            (
                "tool frame near the flange (m, FK of the joints)",
                tool.distance_m < _TOOL_FROM_FLANGE_M,
                f"{1e3 * tool.distance_m:.1f} mm from the flange",
            )
        )
    return checks


def _v3(values: tuple[float, ...], spec: str) -> str:
    """A vector with no "-0.0000" (rounding noise around zero shown as zero)."""
    digits = int(spec.rsplit(".", 1)[1].rstrip("f"))
    return "(" + ", ".join(format(round(v, digits) + 0.0, spec) for v in values) + ")"


def _tool_table(tool: ToolCheck | None, tool_offset_m: float) -> Table:
    table = Table(title="tool configuration", show_header=False, title_justify="left")
    table.add_column("")
    table.add_column("")
    if tool is None:
        table.add_row("reported tool pose", "[yellow]not available[/]")
        return table
    table.add_row("tool frame (as the arm reports it)", f"{_v3(tool.pose_m_deg[:3], '+.4f')} m, "
                  f"{_v3(tool.pose_m_deg[3:], '+.1f')}°")  # fmt: skip
    table.add_row("flange (valve's FK of the joints)", f"{_v3(tool.flange_m, '+.4f')} m")
    table.add_row(
        "arm's tool frame in the flange frame", f"{_v3(tool.offset_m, '+.4f')} m, rotated {tool.rotation_deg:.1f}°"
    )
    table.add_row("valve's tool point", f"{tool_offset_m:.3f} m along the flange z (protocol arm.tool_offset_m)")
    mismatch = math.dist(tool.offset_m, (0.0, 0.0, tool_offset_m))
    note = (
        "[green]the arm's tool frame is valve's tool point[/]"
        if mismatch < 0.005 and tool.rotation_deg < 1.0
        else f"[yellow]the arm's tool frame is {1e3 * mismatch:.0f} mm from valve's tool point[/]: valve computes "
        "its tool point from the joint angles, so this only matters to the firmware's own Cartesian moves and "
        "payload settings (check the tool in the arm's Web App)"
    )
    table.add_row("", note)
    return table


def robot_check(
    host: str = _HOST_OPT,
    tool_offset_m: float = typer.Option(
        0.12, "--tool-offset", min=0.0, max=0.5, help="valve's tool point along the flange z (m), for comparison."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the check as one JSON object."),
    debug: bool = _DEBUG,
) -> None:
    """Connect read-only and check the arm: state, faults, tool configuration, joint angles, units. No motion.

    Exit code 0 when the arm is ready and every check passes, 1 otherwise."""
    with _reported(host, debug), _connected(host) as arm:
        st = arm.status()
    pose = st.tool_pose_m_deg
    tool = None if pose is None else tool_check(st.joint_state.q_rad, pose)
    checks = plausibility(st, tool)
    passed = all(ok for _, ok, _ in checks)
    if as_json:
        out = _status_dict(host, st)
        out["tool"] = None if tool is None else {
            "pose_m_deg": list(tool.pose_m_deg), "flange_m": list(tool.flange_m),
            "offset_in_flange_m": list(tool.offset_m), "rotation_deg": tool.rotation_deg,
        }  # fmt: skip
        out["checks"] = [{"check": what, "ok": ok, "detail": detail} for what, ok, detail in checks]
        out["passed"] = passed
        typer.echo(json.dumps(out))
    else:
        console.print(_status_table(host, st))
        if st.faults:
            console.print(f"[red]faults:[/] {escape(st.faults)}", soft_wrap=True)
        console.print(_tool_table(tool, tool_offset_m))
        table = Table(title="checks (read only: nothing was sent that moves the arm)", title_justify="left")
        table.add_column("check")
        table.add_column("")
        table.add_column("detail")
        for what, ok, detail in checks:
            table.add_row(what, "[green]ok[/]" if ok else "[red]FAIL[/]", escape(detail))
        console.print(table)
        verdict = (
            "[green]ready[/]" if st.ready and passed else "[red]in fault[/]" if st.in_fault else "[red]not ready[/]"
        )
        console.print(f"Gen3 at {escape(host)}: {verdict}")
        if st.servoing_mode == "LOW_LEVEL_SERVOING":
            console.print(
                "the arm is in low-level servoing: another client streams to it, or one that did was killed; "
                f"if none is running, `valve robot recover --host {escape(host)}`",
                soft_wrap=True,
            )
    raise typer.Exit(0 if st.ready and passed else 1)


def robot_home(host: str = _HOST_OPT, yes: bool = _YES, timeout_s: float = _TIMEOUT, debug: bool = _DEBUG) -> None:
    """Move the arm to its stored Home pose (asks first unless --yes) and wait at most --timeout for it to end."""
    _home(host, yes, timeout_s, f"valve robot clear-faults --host {host}", debug)


def robot_clear_faults(host: str = _HOST_OPT, yes: bool = _YES, debug: bool = _DEBUG) -> None:
    """Clear the arm's faults: single-level servoing, emergency stop, ClearFaults, then the state once settled.

    The operator's explicit request, once the cause is understood."""
    _clear_faults(host, yes, debug)


def robot_recover(host: str = _HOST_OPT, yes: bool = _YES, debug: bool = _DEBUG) -> None:
    """Bring back an arm a killed process left in low-level servoing or in fault, and show the state it is left in.

    Sets single-level servoing (the base holds the arm), sends Stop(), clears the faults if there are any.
    Asks first unless --yes: only when no other client is driving the arm. Exit 0 when the arm ends ready."""
    with _reported(host, debug), _connected(host) as arm:
        before = arm.status()
        console.print(_status_table(host, before))
        if before.ready and before.servoing_mode == "SINGLE_LEVEL_SERVOING":
            console.print(f"nothing to recover: the Gen3 at {escape(host)} is ready, in single-level servoing")
            return
        if not yes:
            typer.confirm(
                f"Take the arm at {host} out of {before.servoing_mode} and clear its faults? Only if no other "
                "client is driving it; keep a hand on the emergency stop",
                abort=True,
            )
        report = arm.recover()
    console.print("done: " + escape(", ".join(report.steps)), soft_wrap=True)
    console.print(_status_table(host, report.after))
    after = report.after
    if after.faults:
        console.print(f"[red]faults:[/] {escape(after.faults)}", soft_wrap=True)
    verdict = "[green]ready[/]" if after.ready else "[red]in fault[/]" if after.in_fault else "[red]not ready[/]"
    console.print(f"Gen3 at {escape(host)}: {verdict} ({after.active_state}, {after.servoing_mode})")
    raise typer.Exit(0 if after.ready else 1)


_NAME = typer.Argument(..., metavar="NAME", help="The valve position's name, as a protocol uses it.")
_OUT = typer.Option(..., "--out", metavar="FILE.toml",
                    help="The valve positions file: the entry is added, or replaces the one of the same name.")
_PROTOCOL = typer.Option(None, "--protocol", help="Take the tool transform (arm.tool_offset_m, arm.gripper_yaw_deg) "
                         "from this protocol.")
_TOOL_OFFSET = typer.Option(None, "--tool-offset", min=0.0, max=0.5,
                            help="The tool point along the flange z (m); default 0.12, or the protocol's.")
_GRIPPER_YAW = typer.Option(None, "--gripper-yaw", min=-360.0, max=360.0,
                            help="The gripper's yaw on the flange (°); default 0, or the protocol's.")
_ADMITTANCE = typer.Option("cartesian", "--admittance", help="Hand guiding: cartesian, joint or null-space.")


def robot_teach(
    name: str = _NAME,
    host: str = _HOST_OPT,
    out: Path = _OUT,
    protocol: Path | None = _PROTOCOL,
    tool_offset_m: float | None = _TOOL_OFFSET,
    gripper_yaw_deg: float | None = _GRIPPER_YAW,
    admittance: str = _ADMITTANCE,
    yes: bool = _YES,
    debug: bool = _DEBUG,
) -> None:
    """Teach a valve position by hand: admittance mode, guide the gripper onto the valve, press Enter.

    The operator puts the gripper on the valve with its axis along the valve's axis; the valve frame (the tool
    pose through the protocol's tool transform) is written as a [[valve_positions]] entry of FILE, which a
    protocol then names with valve_positions_file. The arm leaves admittance mode on every way out."""
    from drivers.kortex import ADMITTANCE_MODES
    from runner.lab import teach

    with _reported(host, debug):
        # Everything that can be wrong with the input stops here, before the arm is touched.
        if admittance not in ADMITTANCE_MODES:
            raise ValueError(f"--admittance {admittance!r}: expected one of {', '.join(ADMITTANCE_MODES)}")
        if not out.parent.is_dir():
            raise ValueError(f"--out {out}: the folder {out.parent} does not exist")
        tool = _teach_tool(protocol, tool_offset_m, gripper_yaw_deg)
        entries = teach.read_entries(out)
        teach.check_entries(out, teach.with_entry(entries, teach.placeholder(name, tool))[0], tool)
        with _connected(host) as arm:
            serial = arm.serial_number()
            st = arm.status()
            console.print(f"Gen3 at {escape(host)} (serial {escape(serial or 'unknown')}): {st.active_state}, "
                          f"{st.servoing_mode}; tool point {tool.offset_m:g} m along the flange z, gripper yaw "
                          f"{tool.yaw_deg:g}°", soft_wrap=True)  # fmt: skip
            if not yes:
                typer.confirm(f"Put the arm in {admittance} admittance (hand guiding)? It will yield to a push",
                              abort=True)  # fmt: skip
            with arm.admittance(admittance):
                console.print(
                    f"Guide the gripper onto valve {escape(name)}, its axis along the valve's axis, then press "
                    "Enter to record (Ctrl-C or the end of input records nothing).", soft_wrap=True
                )  # fmt: skip
                try:
                    console.input("", markup=False)
                except EOFError:
                    raise ValueError(f"end of input before Enter: nothing recorded; the Gen3 at {host} left "
                                     "admittance mode") from None  # fmt: skip
                q = arm.read_state().q_rad
        entry = teach.taught_entry(name, q, tool, serial)
        entries, replaced = teach.with_entry(entries, entry)
        teach.write_entries(out, entries)
    console.print(
        f"[green]{'replaced' if replaced else 'added'}[/] {escape(name)} in {escape(str(out))}: position "
        f"{entry['position_m']} m, rpy {entry['rpy_deg']}°; the arm left admittance mode", soft_wrap=True
    )  # fmt: skip


def _teach_tool(protocol: Path | None, offset_m: float | None, yaw_deg: float | None) -> Any:
    """The tool transform: the protocol's [arm] table, or the options, or the schema's defaults."""
    from protocols.schema import load_arm_config
    from runner.lab.teach import ToolTransform

    if protocol is not None:
        if offset_m is not None or yaw_deg is not None:
            raise ValueError("--protocol gives the tool transform: leave out --tool-offset and --gripper-yaw")
        return ToolTransform.of(load_arm_config(protocol))
    default = ToolTransform()
    return ToolTransform(default.offset_m if offset_m is None else offset_m,
                         default.yaw_deg if yaw_deg is None else yaw_deg)  # fmt: skip


def register(app: typer.Typer) -> None:
    """Add the `robot` group (--host) and the old `arm` group (HOST) as a hidden alias."""
    robot_app = typer.Typer(name="robot", help="Kinova Gen3: check, home, clear-faults, recover, teach.",
                            no_args_is_help=True)  # fmt: skip
    robot_app.command(name="check")(robot_check)
    robot_app.command(name="home")(robot_home)
    robot_app.command(name="clear-faults")(robot_clear_faults)
    robot_app.command(name="recover")(robot_recover)
    robot_app.command(name="teach")(robot_teach)
    app.add_typer(robot_app, name="robot")
    arm_app = typer.Typer(name="arm", help="Old spelling of `valve robot`.", no_args_is_help=True)
    arm_app.command(name="status")(moved("arm status HOST", "robot check --host HOST", status))
    arm_app.command(name="home")(moved("arm home HOST", "robot home --host HOST", home))
    arm_app.command(name="clear-faults")(moved("arm clear-faults HOST", "robot clear-faults --host HOST", clear_faults))
    app.add_typer(arm_app, name="arm", hidden=True)
