"""`valve robot check|home|clear-faults` (and the old `valve arm …` aliases) against the kortex_api test double
(no network)."""

from __future__ import annotations

import importlib
import json
import os
import re
import signal
import subprocess
import sys
import threading
import tomllib
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from runner.cli import robot as cli_kortex
from tests.loopback import closed_port, unanswered_port

FAKES = Path(__file__).parent / "fakes"
REPO = Path(__file__).resolve().parents[1]
HARDWARE = REPO / "protocols" / "paper-hardware.toml"
VALVE = Path(sys.executable).parent / "valve"
USER, PASSWORD = "lab-operator-7", "pw-Zq81-not-admin"


@pytest.fixture
def gen3(monkeypatch, loopback_only):
    monkeypatch.syspath_prepend(str(FAKES))
    monkeypatch.setenv("VALVE_KORTEX_USER", USER)
    monkeypatch.setenv("VALVE_KORTEX_PASSWORD", PASSWORD)
    sim = importlib.import_module("kortex_api._sim")
    robot = sim.register(sim.FakeGen3(username=USER, password=PASSWORD, q_deg=(0, 10, 180, 250, 0, 40, 90)))
    yield robot
    sim.unregister(robot.host)
    assert not [t.name for t in threading.enumerate() if t.name.startswith(("kortex", "fake-gen3"))]


@pytest.fixture
def valve():
    app = typer.Typer()

    @app.callback()
    def _root() -> None:
        """The valve command, as runner/cli/__init__.py builds it."""

    cli_kortex.register(app)
    runner = CliRunner()
    return lambda *args, **kw: runner.invoke(app, list(args), **kw)


def test_status_shows_state_and_joints(gen3, valve):
    done = valve("robot", "check", "--host", "127.0.0.1")
    assert done.exit_code == 0, done.output
    assert "ready" in done.output and "ARMSTATE_SERVOING_READY" in done.output and "+10.00" in done.output
    assert PASSWORD not in done.output and USER not in done.output
    names = gen3.names()  # read only: a status check must not disturb a trial another client runs
    assert not {"Refresh", "SendJointSpeedsCommand", "Stop", "SetServoingMode"} & set(names), names
    assert names[-1] == "disconnect" and not any(gen3.sessions.values())


def test_status_of_a_faulted_arm_exits_1_and_shows_the_banks(gen3, valve):
    gen3.inject_fault(joint=2, bank_a=0x10)
    done = valve("robot", "check", "--host", "127.0.0.1", "--json")
    assert done.exit_code == 1
    st = json.loads(done.output)
    assert st["in_fault"] and st["actuator_fault_banks"][2] == [0x10, 0] and "joint 3" in st["faults"]


def test_home_asks_first_and_moves_only_on_yes(gen3, valve):
    refused = valve("robot", "home", "--host", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0
    assert "ExecuteActionFromReference" not in gen3.names()
    done = valve("robot", "home", "--host", "127.0.0.1", "--yes", "--timeout", "3")
    assert done.exit_code == 0, done.output
    assert "at Home" in done.output
    assert gen3.reported_positions_deg() == pytest.approx([0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0])
    assert not any(gen3.sessions.values())


def test_home_refuses_a_faulted_arm(gen3, valve):
    gen3.inject_fault()
    done = valve("robot", "home", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 1 and "clear-faults" in done.output
    assert "ExecuteActionFromReference" not in gen3.names()


def test_clear_faults_only_on_request(gen3, valve):
    gen3.inject_fault(joint=0)
    refused = valve("robot", "clear-faults", "--host", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0 and "ClearFaults" not in gen3.names()
    done = valve("robot", "clear-faults", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert gen3.names().count("ClearFaults") == 1 and "faults cleared" in done.output


def test_missing_credentials_are_explained(gen3, valve, monkeypatch, tmp_path):
    monkeypatch.delenv("VALVE_KORTEX_USER")
    monkeypatch.delenv("VALVE_KORTEX_PASSWORD")
    monkeypatch.setenv("VALVE_KORTEX_CONFIG", str(tmp_path / "none.toml"))
    done = valve("robot", "check", "--host", "127.0.0.1")
    assert done.exit_code == 1
    assert "VALVE_KORTEX_USER" in done.output and "[kortex]" in done.output
    assert gen3.names() == []


# `valve robot check|home|clear-faults --host H` ------------------------------------------------------------
MOTION = {"SendJointSpeedsCommand", "Refresh", "Stop", "SetServoingMode", "ExecuteActionFromReference",
          "ExecuteAction", "ClearFaults", "SendGripperCommand", "ApplyEmergencyStop"}  # fmt: skip


@pytest.fixture
def gen3_at_home(gen3):
    """The double reports the tool pose of Home (with no tool configured): put its joints there too."""
    gen3.q_deg = list(HOME_DEG)
    return gen3


HOME_DEG = (0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0)


def test_robot_app_has_the_three_commands_and_the_old_arm_spelling_says_where_it_went(gen3, valve):
    help_text = valve("robot", "--help").output
    for name in ("check", "home", "clear-faults"):
        assert name in help_text
    assert "--host" in valve("robot", "check", "--help").output
    assert valve("robot", "check", "127.0.0.1").exit_code != 0  # the robot commands take --host, not an argument
    assert "arm" not in valve("--help").output.split("Commands")[-1]  # hidden
    old = valve("arm", "status", "127.0.0.1", "--json")  # the alias still works, and says where it went (on stderr)
    assert old.exit_code == 0, old.output
    assert json.loads(old.stdout)["ready"] is True
    assert "`valve robot check --host HOST`" in old.stderr


def test_robot_check_reads_only_and_shows_state_tool_and_joints(gen3_at_home, valve):
    done = valve("robot", "check", "--host", "127.0.0.1")
    assert done.exit_code == 0, done.output
    out = done.output
    assert "ARMSTATE_SERVOING_READY" in out and "SINGLE_LEVEL_SERVOING" in out
    assert "+15.00" in out and "-130.00" in out  # joint angles in degrees, joint 4 wrapped to (−180, 180]
    assert "(+0.4566, +0.0010, +0.4338) m" in out  # the tool pose as reported
    assert "(+0.0000, +0.0000, +0.0000) m, rotated 0.0°" in out  # the double has no tool: tool frame = flange
    assert "120 mm from valve's tool point" in out
    assert "FAIL" not in out and "ready" in out
    assert PASSWORD not in out and USER not in out
    names = gen3_at_home.names()
    assert not MOTION & set(names), names
    assert names[-1] == "disconnect" and not any(gen3_at_home.sessions.values())


def test_robot_check_json_and_a_matching_tool_offset(gen3_at_home, valve):
    done = valve("robot", "check", "--host", "127.0.0.1", "--json", "--tool-offset", "0")
    assert done.exit_code == 0, done.output
    out = json.loads(done.output)
    assert out["passed"] and out["ready"] and not out["in_fault"]
    assert out["tool"]["offset_in_flange_m"] == pytest.approx([0.0, 0.0, 0.0], abs=5e-4)
    assert out["tool"]["rotation_deg"] == pytest.approx(0.0, abs=0.1)
    wrapped = np.remainder(np.array(out["q_rad"]) - np.radians(HOME_DEG) + np.pi, 2 * np.pi) - np.pi
    assert wrapped == pytest.approx(np.zeros(7), abs=1e-5)  # the joint angles, in rad
    assert {c["check"] for c in out["checks"]} >= {"7 joints", "positions within the hardware limits (rad)"}


def test_robot_check_of_a_faulted_arm_fails_without_clearing(gen3, valve):
    gen3.inject_fault(joint=3, bank_a=0x20)
    done = valve("robot", "check", "--host", "127.0.0.1")
    assert done.exit_code == 1
    assert "IN FAULT" in done.output and "joint 4" in done.output
    assert not MOTION & set(gen3.names())


def test_robot_check_flags_implausible_units(gen3, valve):
    gen3.torque_nm = [0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 900.0]  # e.g. N·mm reported as N·m
    done = valve("robot", "check", "--host", "127.0.0.1", "--json")
    assert done.exit_code == 1
    checks = {c["check"]: c for c in json.loads(done.output)["checks"]}
    bad = checks["torques within the actuators' range (N·m)"]
    assert not bad["ok"] and "joint 7" in bad["detail"]
    assert all(c["ok"] for name, c in checks.items() if name != bad["check"])


def test_robot_home_asks_first_moves_on_yes_and_points_to_robot_clear_faults(gen3, valve):
    refused = valve("robot", "home", "--host", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0 and "ExecuteActionFromReference" not in gen3.names()
    done = valve("robot", "home", "--host", "127.0.0.1", "--yes", "--timeout", "3")
    assert done.exit_code == 0, done.output
    assert gen3.reported_positions_deg() == pytest.approx(list(HOME_DEG))
    gen3.inject_fault()
    faulted = valve("robot", "home", "--host", "127.0.0.1", "--yes")
    assert faulted.exit_code == 1 and "valve robot clear-faults --host 127.0.0.1" in faulted.output


def test_robot_home_wait_is_bounded(gen3, valve):
    assert valve("robot", "home", "--host", "127.0.0.1", "--yes", "--timeout", "1000").exit_code == 2
    gen3.action_behavior = "hang"
    done = valve("robot", "home", "--host", "127.0.0.1", "--yes", "--timeout", "0.3")
    assert done.exit_code == 1 and "did not end within 0.3 s" in done.output
    names = gen3.names()
    assert names.index("ExecuteActionFromReference") < names.index("Stop")
    assert not any(gen3.sessions.values())


def test_robot_home_ctrl_c_stops_the_arm_and_exits_cleanly(gen3, valve):
    gen3.action_behavior = "hang"

    def interrupt_once_moving() -> None:
        if gen3.wait_for("ExecuteActionFromReference", timeout=5.0):
            os.kill(os.getpid(), signal.SIGINT)  # delivered to the main thread, inside the bounded wait

    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
    helper = threading.Thread(target=interrupt_once_moving, name="test-ctrl-c")
    helper.start()
    try:
        done = valve("robot", "home", "--host", "127.0.0.1", "--yes", "--timeout", "10")
    finally:
        helper.join()
    assert done.exit_code == 130, done.output
    assert "interrupted" in done.output and "Traceback" not in done.output
    names = gen3.names()
    assert names.index("ExecuteActionFromReference") < names.index("Stop")
    assert names[-1] == "disconnect" and not any(gen3.sessions.values())


def test_robot_clear_faults_only_on_request(gen3, valve):
    nothing = valve("robot", "clear-faults", "--host", "127.0.0.1")
    assert nothing.exit_code == 0 and "no faults" in nothing.output
    gen3.inject_fault(joint=0)
    refused = valve("robot", "clear-faults", "--host", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0 and "ClearFaults" not in gen3.names()
    done = valve("robot", "clear-faults", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert gen3.names().count("ClearFaults") == 1 and "faults cleared" in done.output


# ---- failures of a real arm on a real network: one line, the host, non-zero, no traceback (issue 18) ----------

ROBOT_COMMANDS = [
    ("check",),
    ("home", "--yes"),
    ("clear-faults", "--yes"),
    ("recover", "--yes"),
    ("teach", "A", "--out", "{tmp}/valves.toml", "--yes"),
]


def _one_error_line(output: str) -> str:
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1, output
    assert "Traceback" not in output
    return lines[0]


@pytest.mark.parametrize("command", ROBOT_COMMANDS, ids=lambda c: c[0])
def test_an_arm_that_refuses_the_connection_is_one_line(gen3, valve, tmp_path, command):
    port = closed_port()
    args = [a.replace("{tmp}", str(tmp_path)) for a in command]
    done = valve("robot", args[0], "--host", f"127.0.0.1:{port}", *args[1:])
    assert done.exit_code == 1, done.output
    line = _one_error_line(done.output)
    assert line == (
        f"error: cannot reach the Gen3 at 127.0.0.1:{port}: connection refused on the TCP port (is this the "
        "arm's address, and has the arm finished booting?)"
    )
    assert not (tmp_path / "valves.toml").exists()


def test_an_arm_that_does_not_answer_is_one_line_within_the_connect_timeout(gen3, valve):
    with unanswered_port() as port:
        done = valve("robot", "check", "--host", f"127.0.0.1:{port}")
    assert done.exit_code == 1
    assert _one_error_line(done.output) == (
        f"error: cannot reach the Gen3 at 127.0.0.1:{port}: no answer within 3 s (is the arm switched on and "
        "cabled to this computer?)"
    )


def test_debug_shows_the_traceback_too(gen3, valve):
    done = valve("robot", "check", "--host", f"127.0.0.1:{closed_port()}", "--debug")
    assert done.exit_code == 1
    assert "Traceback" in done.stderr and "ConnectionRefusedError" in done.stderr
    assert done.stdout.strip().startswith("error: cannot reach the Gen3")


def test_an_error_the_arm_answers_with_is_named_with_its_codes(gen3, valve):
    sim = importlib.import_module("kortex_api._sim")
    gen3.fail_next["GetServoingMode"] = sim.server_error(sim.E.ROBOT_IN_FAULT, "arm in fault")
    done = valve("robot", "check", "--host", "127.0.0.1")
    assert done.exit_code == 1
    assert _one_error_line(done.output) == (
        "error: the Gen3 at 127.0.0.1: GetServoingMode failed: ERROR_DEVICE/ROBOT_IN_FAULT (3/22): arm in fault"
    )
    assert not any(gen3.sessions.values())  # and the sessions were closed


def _wheel_env(tmp_path: Path) -> dict[str, str]:
    """A kortex_api that fails at import as the 2.6 wheel does beside protobuf 4."""
    pkg = tmp_path / "wheel" / "kortex_api"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "RouterClient.py").write_text(
        "raise TypeError('Descriptors cannot be created directly.\\nIf this call came from a _pb2.py file, your "
        "generated code is out of date and must be regenerated with protoc >= 3.19.0.')\n"
    )
    info = tmp_path / "wheel" / "protobuf-4.25.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: protobuf\nVersion: 4.25.3\n")
    path = os.pathsep.join([str(tmp_path / "wheel"), str(REPO)])  # this checkout's code, whatever is installed
    return {**os.environ, "PYTHONPATH": path, "VALVE_KORTEX_USER": USER, "VALVE_KORTEX_PASSWORD": PASSWORD}


PROTOBUF4_LINE = (
    "`kortex_api` does not import with protobuf 4.25.3: its generated code needs protobuf 3.x (Kinova's pin: "
    "protobuf==3.20.3) (TypeError: Descriptors cannot be created directly.)"
)


@pytest.mark.parametrize(
    "args",
    [
        ["robot", "check", "--host", "127.0.0.1"],
        ["run", str(HARDWARE), "--robot", "127.0.0.1", "--sensor", "netft", "--netft-host", "127.0.0.1", "--yes"],
        ["plan", str(HARDWARE), "--hardware"],
    ],
    ids=["robot", "run", "plan"],
)
def test_protobuf_4_gives_the_cause_and_kinovas_pins(tmp_path, args):
    proc = subprocess.run([str(VALVE), *args], capture_output=True, text=True, timeout=120, env=_wheel_env(tmp_path),
                          cwd=tmp_path)  # fmt: skip
    text = proc.stdout + proc.stderr
    assert proc.returncode in (1, 2), text
    assert "Traceback" not in text
    errors = [line for line in text.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0].endswith(PROTOBUF4_LINE), text
    assert "pip install protobuf==3.20.3 deprecated==1.2.7" in text
    assert "pip install --no-deps kortex_api-2.6.0.post3-py3-none-any.whl" in text


@pytest.mark.parametrize("debug", [False, True], ids=["plain", "debug"])
def test_run_on_an_arm_that_refuses_the_connection_is_one_clear_line(gen3, tmp_path, debug):
    """One error line on stdout, no traceback; `--debug` adds the traceback on stderr."""
    from drivers.sim.netft_server import SimNetFTServer
    from runner.cli import app

    port = closed_port()
    with SimNetFTServer("127.0.0.1", 0, http_port=0, rate_hz=1000) as box:
        done = CliRunner().invoke(app, [
            "run", str(HARDWARE), "--robot", f"127.0.0.1:{port}", "--sensor", "netft", "--netft-host", "127.0.0.1",
            "--netft-port", str(box.port), "--netft-http-port", str(box.http_port), "--out", str(tmp_path / "s"),
            "--yes", "--limit", "1", *(["--debug"] if debug else []),
        ])  # fmt: skip
    assert done.exit_code == 1, done.output
    if debug:
        assert "Traceback" in done.stderr and "ConnectionRefusedError" in done.stderr
        assert "Traceback" not in done.stdout
    else:
        assert "Traceback" not in done.output
    errors = [line for line in done.stdout.splitlines() if line.startswith("error:")]
    assert errors == [
        f"error: could not open the devices (hardware/netft): cannot reach the Gen3 at 127.0.0.1:{port}: connection "
        "refused on the TCP port (is this the arm's address, and has the arm finished booting?)"
    ]


def test_plan_hardware_checks_what_the_hardware_run_needs(gen3, monkeypatch, tmp_path):
    from runner.cli import app

    ok = CliRunner().invoke(app, ["plan", str(HARDWARE), "--hardware"])
    assert ok.exit_code == 0, ok.output
    assert gen3.names() == []  # planning touches no arm
    monkeypatch.delenv("VALVE_KORTEX_USER")
    monkeypatch.delenv("VALVE_KORTEX_PASSWORD")
    monkeypatch.setenv("VALVE_KORTEX_CONFIG", str(tmp_path / "none.toml"))
    refused = CliRunner().invoke(app, ["plan", str(HARDWARE), "--hardware"])
    assert refused.exit_code == 2 and "Traceback" not in refused.output
    assert "error: the hardware run cannot start: no Kortex credentials" in refused.output


# ---- recover, clear-faults -------------------------------------------------------------------------------


def test_robot_recover_brings_back_an_arm_left_in_low_level_servoing(gen3, valve):
    sim = importlib.import_module("kortex_api._sim")
    gen3.servoing_mode, gen3.arm_state = 3, sim.Common_pb2.ARMSTATE_SERVOING_LOW_LEVEL  # a killed client's arm
    checked = valve("robot", "check", "--host", "127.0.0.1")
    assert checked.exit_code == 1 and "`valve robot recover --host 127.0.0.1`" in checked.output
    refused = valve("robot", "recover", "--host", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0 and "SetServoingMode" not in gen3.names()
    done = valve("robot", "recover", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert "LOW_LEVEL_SERVOING" in done.output  # the state it found
    assert "Gen3 at 127.0.0.1: ready (ARMSTATE_SERVOING_READY, SINGLE_LEVEL_SERVOING)" in done.output  # and left
    assert gen3.servoing_mode == 2 and gen3.names()[-1] == "disconnect"
    again = valve("robot", "recover", "--host", "127.0.0.1")
    assert again.exit_code == 0 and "nothing to recover" in again.output


def test_robot_recover_of_a_faulted_arm_clears_the_faults(gen3, valve):
    gen3.servoing_mode = 3
    gen3.inject_fault(joint=4)
    gen3.settle_reads = 3
    done = valve("robot", "recover", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert "ClearFaults()" in done.output and "ready" in done.output
    names = gen3.names()
    assert names.index("SetServoingMode") < names.index("ApplyEmergencyStop") < names.index("ClearFaults")


def test_robot_clear_faults_waits_for_the_base_to_settle(gen3, valve):
    gen3.inject_fault(joint=0)
    gen3.settle_reads = 3  # ClearFaults returns before the base leaves ARMSTATE_IN_FAULT
    done = valve("robot", "clear-faults", "--host", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert "faults cleared" in done.output and "ARMSTATE_SERVOING_READY" in done.output


# ---- teach -----------------------------------------------------------------------------------------------

GUIDED_DEG = (5.0, 30.0, 170.0, 250.0, 10.0, 70.0, 80.0)


def _entries(path: Path) -> list[dict]:
    return tomllib.loads(path.read_text())["valve_positions"]


def _admittance_modes(robot) -> list[int]:
    return [c.msg.admittance_mode for c in robot.calls_named("SetAdmittance")]


def test_teach_records_the_valve_under_the_gripper_and_leaves_admittance(gen3, valve, tmp_path):
    from drivers import kinematics as kin
    from protocols.schema import load_protocol
    from runner.trial.phases import valve_transform

    gen3.guided_q_deg = GUIDED_DEG  # where the operator's hand takes the arm
    out = tmp_path / "valves.toml"
    refused = valve("robot", "teach", "A", "--host", "127.0.0.1", "--out", str(out), input="n\n")
    assert refused.exit_code != 0 and "SetAdmittance" not in gen3.names() and not out.exists()
    done = valve("robot", "teach", "A", "--host", "127.0.0.1", "--out", str(out), "--yes", input="\n")
    assert done.exit_code == 0, done.output
    assert "added A" in done.output
    (entry,) = _entries(out)
    assert entry["name"] == "A" and entry["serial"] == gen3.serial
    assert entry["tool_offset_m"] == 0.12 and entry["gripper_yaw_deg"] == 0.0
    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ", entry["taught_utc"])
    assert _admittance_modes(gen3) == [1, 4]  # CARTESIAN, then DISABLED
    assert gen3.admittance_mode == 4
    # A protocol that names the file puts the aligned gripper exactly where the operator held it.
    protocol = tmp_path / "p.toml"
    text = (REPO / "protocols" / "paper-hardware.toml").read_text()
    without = re.sub(r"(?ms)^\[\[valve_positions\]\].*?(?=^\[(?!\[valve))", "", text)
    protocol.write_text('valve_positions_file = "valves.toml"\n' + without)  # a top-level key: before the tables
    p = load_protocol(protocol)
    assert [v.name for v in p.valve_positions] == ["A"]
    held = kin.forward_kinematics(np.radians(GUIDED_DEG), p.arm.tool_offset_m)
    aligned = valve_transform(p.valve_positions[0].position_m, p.valve_positions[0].rpy_deg)
    assert aligned[:3, 3] == pytest.approx(held[:3, 3], abs=2e-6)  # the file rounds to 1 µm
    assert aligned[:3, :3] == pytest.approx(held[:3, :3], abs=1e-6)


def test_teach_adds_or_replaces_by_name(gen3, valve, tmp_path):
    out = tmp_path / "valves.toml"
    for name, q in (("A", GUIDED_DEG), ("B", (0.0, 20.0, 180.0, 240.0, 0.0, 60.0, 90.0)), ("A", (0.0,) * 7)):
        gen3.guided_q_deg = q
        done = valve("robot", "teach", name, "--host", "127.0.0.1", "--out", str(out), "--yes", input="\n")
        assert done.exit_code == 0, done.output
    assert "replaced A" in done.output
    entries = _entries(out)
    assert [e["name"] for e in entries] == ["A", "B"]
    from runner.lab.teach import ToolTransform, valve_pose

    assert entries[0]["position_m"] == pytest.approx(list(valve_pose(np.zeros(7), ToolTransform())[0]), abs=1e-6)


def test_teach_takes_the_tool_transform_from_the_protocol(gen3, valve, tmp_path):
    protocol = tmp_path / "p.toml"
    protocol.write_text((REPO / "protocols" / "paper-hardware.toml").read_text()
                        .replace("[arm]", "[arm]\ngripper_yaw_deg = 30.0", 1))  # fmt: skip
    gen3.guided_q_deg = GUIDED_DEG
    out = tmp_path / "valves.toml"
    done = valve("robot", "teach", "A", "--host", "127.0.0.1", "--out", str(out), "--protocol", str(protocol),
                 "--yes", input="\n")  # fmt: skip
    assert done.exit_code == 0, done.output
    assert _entries(out)[0]["gripper_yaw_deg"] == 30.0
    both = valve("robot", "teach", "A", "--host", "127.0.0.1", "--out", str(out), "--protocol", str(protocol),
                 "--tool-offset", "0.1")  # fmt: skip
    assert both.exit_code == 1 and "leave out --tool-offset" in both.output
    other = valve("robot", "teach", "B", "--host", "127.0.0.1", "--out", str(out), "--yes", input="\n")
    assert other.exit_code == 1  # the file's other entry was taught with a yaw of 30°
    assert "valve_positions[0].gripper_yaw_deg = 30.0: taught with another tool" in other.output


@pytest.mark.parametrize("how", ["eof", "ctrl-c", "error"])
def test_teach_leaves_admittance_and_records_nothing_on_every_other_way_out(gen3, valve, tmp_path, how):
    out = tmp_path / "valves.toml"
    if how != "eof":  # the reads before admittance (status, the readiness check) go through; the pose read fails
        gen3.fail_after("RefreshFeedback", 2, KeyboardInterrupt() if how == "ctrl-c" else TimeoutError())
    done = valve("robot", "teach", "A", "--host", "127.0.0.1", "--out", str(out), "--yes",
                 input="" if how == "eof" else "\n")  # fmt: skip
    assert done.exit_code == (130 if how == "ctrl-c" else 1), done.output
    assert "Traceback" not in done.output
    assert _admittance_modes(gen3) == [1, 4] and gen3.admittance_mode == 4
    assert not out.exists()
    if how == "eof":
        assert "end of input before Enter: nothing recorded" in done.output
    if how == "error":
        assert "RefreshFeedback failed: no answer within 0.05 s" in done.output


@pytest.mark.parametrize(
    ("name", "file_text", "expected"),
    [
        ("bad name", None, "valve_positions[0].name = \"bad name\": must be a filesystem-safe name"),
        ("A", "[[valve_positions]]\nname = 'A'\nposition_m = [0.5, 0.0]\nrpy_deg = [180.0, 0.0, 0.0]\n",
         "valve_positions[0].position_m = [0.5, 0.0]: must be a list of 3 numbers"),
        ("A", "[[valve_positions]]\nname = 'A'\nposition_m = [0.5, 0.0, 0.1]\nrpy_deg = [180.0, 0.0, 0.0]\n"
              "colour = 'red'\n", "valve_positions[0].colour: unknown key"),
    ],
)  # fmt: skip
def test_teach_checks_the_name_and_the_file_before_touching_the_arm(gen3, valve, tmp_path, name, file_text, expected):
    out = tmp_path / "valves.toml"
    if file_text is not None:
        out.write_text(file_text)
    done = valve("robot", "teach", name, "--host", "127.0.0.1", "--out", str(out), "--yes", input="\n")
    assert done.exit_code == 1
    line = _one_error_line(done.output)
    assert line.startswith(f"error: {out}: ") and expected in line
    assert gen3.names() == []
    assert out.read_text() == file_text if file_text is not None else not out.exists()
