"""Teaching and recovery against a real Kinova Gen3: opt-in with `pytest --robot-host HOST` (skipped otherwise, so
they never run in CI), and only against an arm the user names that way.

Unlike tests/test_robot_hardware.py these change the arm's modes: they put it in admittance (hand guiding) and
take it out again, and set single-level servoing. Nothing commands a motion, but in admittance the arm yields
to a push: keep the workspace clear, a hand on the emergency stop, and no other client driving the arm.
Credentials and the wheel as for the lab commands (docs/kortex.md).

    pytest tests/test_robot_hardware_teach.py --robot-host 192.168.1.10
"""

from __future__ import annotations

import tomllib

import numpy as np
import pytest
from typer.testing import CliRunner


@pytest.fixture
def arm(robot_host):
    from drivers.kortex import KortexArm

    arm = KortexArm(robot_host)
    arm.connect()
    try:
        yield arm
    finally:
        arm.close()


def test_admittance_is_entered_and_left(arm):
    before = arm.status()
    if not before.ready:
        pytest.skip(f"the arm is not ready ({before.active_state}): `valve robot check` first")
    with arm.admittance("cartesian"):
        during = arm.status()
        assert not during.in_fault, during.faults
    after = arm.status()
    assert after.ready and after.servoing_mode == "SINGLE_LEVEL_SERVOING", after
    assert np.max(np.abs(after.joint_state.q_rad - before.joint_state.q_rad)) < 0.05  # nobody pushed it far


def test_the_serial_number_is_the_arms(arm):
    serial = arm.serial_number()
    assert serial and serial.isprintable()


def test_teach_records_the_pose_the_arm_is_in(robot_host, tmp_path):
    """With nobody guiding, Enter records where the arm stands: the entry reproduces valve's FK of its joints."""
    from drivers.kortex import KortexArm
    from runner.cli import app
    from runner.lab.teach import ToolTransform, valve_pose

    out = tmp_path / "valves.toml"
    done = CliRunner().invoke(app, ["robot", "teach", "HW", "--host", robot_host, "--out", str(out), "--yes"],
                              input="\n")  # fmt: skip
    assert done.exit_code == 0, done.output
    (entry,) = tomllib.loads(out.read_text())["valve_positions"]
    arm = KortexArm(robot_host)
    arm.connect()
    try:
        q = arm.read_state().q_rad
        assert arm.status().ready  # left admittance, ready for the next command
    finally:
        arm.close()
    position_m, _ = valve_pose(q, ToolTransform())
    assert np.allclose(entry["position_m"], position_m, atol=0.005)  # the arm stood still within 5 mm
    assert np.linalg.norm(entry["position_m"]) < 1.5  # metres, not millimetres


def test_recover_leaves_a_ready_arm_ready(robot_host):
    from runner.cli import app

    done = CliRunner().invoke(app, ["robot", "recover", "--host", robot_host, "--yes"])
    assert done.exit_code == 0, done.output
    assert "ready" in done.output
