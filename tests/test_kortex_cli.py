"""`valve arm status|home|clear-faults` against the kortex_api test double (no network)."""

from __future__ import annotations

import importlib
import json
import threading
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from runner import cli_kortex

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
        """The valve command, as runner/cli.py builds it."""

    cli_kortex.register(app)
    runner = CliRunner()
    return lambda *args, **kw: runner.invoke(app, list(args), **kw)


def test_status_shows_state_and_joints(gen3, valve):
    done = valve("arm", "status", "127.0.0.1")
    assert done.exit_code == 0, done.output
    assert "ready" in done.output and "ARMSTATE_SERVOING_READY" in done.output and "+10.00" in done.output
    assert PASSWORD not in done.output and USER not in done.output
    names = gen3.names()  # read only: a status check must not disturb a trial another client runs
    assert not {"Refresh", "SendJointSpeedsCommand", "Stop", "SetServoingMode"} & set(names), names
    assert names[-1] == "disconnect" and not any(gen3.sessions.values())


def test_status_of_a_faulted_arm_exits_1_and_shows_the_banks(gen3, valve):
    gen3.inject_fault(joint=2, bank_a=0x10)
    done = valve("arm", "status", "127.0.0.1", "--json")
    assert done.exit_code == 1
    st = json.loads(done.output)
    assert st["in_fault"] and st["actuator_fault_banks"][2] == [0x10, 0] and "joint 3" in st["faults"]


def test_home_asks_first_and_moves_only_on_yes(gen3, valve):
    refused = valve("arm", "home", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0
    assert "ExecuteActionFromReference" not in gen3.names()
    done = valve("arm", "home", "127.0.0.1", "--yes", "--timeout", "3")
    assert done.exit_code == 0, done.output
    assert "at Home" in done.output
    assert gen3.reported_positions_deg() == pytest.approx([0.0, 15.0, 180.0, 230.0, 0.0, 55.0, 90.0])
    assert not any(gen3.sessions.values())


def test_home_refuses_a_faulted_arm(gen3, valve):
    gen3.inject_fault()
    done = valve("arm", "home", "127.0.0.1", "--yes")
    assert done.exit_code == 1 and "clear-faults" in done.output
    assert "ExecuteActionFromReference" not in gen3.names()


def test_clear_faults_only_on_request(gen3, valve):
    gen3.inject_fault(joint=0)
    refused = valve("arm", "clear-faults", "127.0.0.1", input="n\n")
    assert refused.exit_code != 0 and "ClearFaults" not in gen3.names()
    done = valve("arm", "clear-faults", "127.0.0.1", "--yes")
    assert done.exit_code == 0, done.output
    assert gen3.names().count("ClearFaults") == 1 and "faults cleared" in done.output


def test_missing_credentials_are_explained(gen3, valve, monkeypatch, tmp_path):
    monkeypatch.delenv("VALVE_KORTEX_USER")
    monkeypatch.delenv("VALVE_KORTEX_PASSWORD")
    monkeypatch.setenv("VALVE_KORTEX_CONFIG", str(tmp_path / "none.toml"))
    done = valve("arm", "status", "127.0.0.1")
    assert done.exit_code == 1
    assert "VALVE_KORTEX_USER" in done.output and "[kortex]" in done.output
    assert gen3.names() == []
