"""`valve robot check|home|clear-faults` (and the old `valve arm …` aliases) against the kortex_api test double
(no network)."""

from __future__ import annotations

import importlib
import json
import os
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

from runner.cli import robot as cli_kortex

FAKES = Path(__file__).parent / "fakes"
USER, PASSWORD = "lab-operator-7", "pw-Zq81-not-admin"


@pytest.fixture
def gen3(monkeypatch):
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
