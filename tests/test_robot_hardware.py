"""Read-only checks against a real Kinova Gen3: opt-in with `pytest --robot-host HOST` (skipped otherwise,
so they never run in CI). Nothing here moves the arm or changes its mode: only the driver's `connect()`,
`status()` and `read_state()`, and `valve robot check`. Credentials as for the lab commands
(VALVE_KORTEX_USER / VALVE_KORTEX_PASSWORD or the config file, docs/kortex.md); kortex_api must be installed.

    pytest tests/test_robot_hardware.py --robot-host 192.168.1.10
"""

from __future__ import annotations

import json
import math
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from drivers import kinematics as kin

HW_TORQUE_LIMIT_NM = np.array([39.0, 39.0, 39.0, 39.0, 9.0, 9.0, 9.0])


@pytest.fixture
def arm(robot_host):
    from drivers.kortex import KortexArm

    arm = KortexArm(robot_host)
    arm.connect()  # the sessions only: no command mode, no Stop(), no servoing-mode change
    try:
        yield arm
    finally:
        arm.close()
    assert "started" not in repr(arm)


def test_connect_and_read_state_in_si_units(arm):
    before = time.monotonic_ns()
    st = arm.status()
    js = arm.read_state()
    after = time.monotonic_ns()
    assert "started" not in repr(arm)  # still read only
    assert st.active_state.startswith("ARMSTATE_") and st.servoing_mode.endswith("SERVOING")
    for state in (st.joint_state, js):
        q, qd = np.asarray(state.q_rad), np.asarray(state.qd_rad_s)
        assert q.shape == qd.shape == (7,) and np.all(np.isfinite(q)) and np.all(np.isfinite(qd))
        limited = np.isfinite(kin.JOINT_LIMITS_RAD[:, 1])
        assert np.all(np.abs(q[limited]) <= kin.JOINT_LIMITS_RAD[limited, 1] + 1e-3), np.degrees(q)  # rad, not deg
        assert np.all(np.abs(qd) <= kin.JOINT_SPEED_LIMITS_RAD_S + 1e-3), np.degrees(qd)  # rad/s
        if state.tau_nm is not None:
            assert np.all(np.abs(state.tau_nm) <= 1.5 * HW_TORQUE_LIMIT_NM), state.tau_nm  # N·m
        assert before <= state.t_mono_ns <= after  # stamped on the host, on arrival
    # two reads a moment apart describe the same arm (a still arm, or one another client moves slowly)
    assert np.max(np.abs(kin.wrap_limited_joints(js.q_rad) - kin.wrap_limited_joints(st.joint_state.q_rad))) < 0.5


def test_robot_check_command_reads_only(robot_host):
    from runner.cli import app

    done = CliRunner().invoke(app, ["robot", "check", "--host", robot_host, "--json"])
    assert done.exit_code in (0, 1), done.output  # 1: in fault or a check failed, which the output says
    out = json.loads(done.output)
    assert out["host"] == robot_host and len(out["q_rad"]) == 7
    failed = [c for c in out["checks"] if not c["ok"]]
    assert not failed, failed
    assert out["tool"] is not None
    x, y, z = out["tool"]["pose_m_deg"][:3]
    assert math.hypot(x, y, z) < 1.5  # metres, not millimetres
